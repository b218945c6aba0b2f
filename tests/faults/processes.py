"""Finding and waiting for processes in the fault tests (Linux ``/proc``)."""

from __future__ import annotations

import os
import signal
import time
from contextlib import contextmanager
from pathlib import Path


def children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (from ``/proc/*/stat``; zombies left out)."""
    kids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                kids.append(int(p.name))
    return kids


def alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped by its new parent, is not)."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


ORPHAN_S = 30.0
"""How long the children of a killed command may take to go. A pool worker learns of its parent's
death only once its interpreter has started (its imports, torch among them, come before
``workers.watch_parent``); a worker spawned just before the kill can take several seconds for that
on a loaded 2-core machine (the suite beside a study), and then exits."""


def wait_gone(pids: list[int], seconds: float = ORPHAN_S) -> list[int]:
    """Wait up to ``seconds`` for ``pids`` to end; returns those still running."""
    t0 = time.monotonic()
    while any(alive(p) for p in pids) and time.monotonic() - t0 < seconds:
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def descendants(pid: int) -> list[int]:
    """The live processes below ``pid``: its children, theirs, and so on."""
    found, todo = [], [pid]
    while todo:
        kids = children(todo.pop())
        found += kids
        todo += kids
    return found


def cmdline(pid: int) -> bytes:
    """``pid``'s command line (NUL-separated; empty once it is gone)."""
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return b""


def environ(pid: int) -> dict[str, str]:
    """``pid``'s environment as it started (empty once it is gone)."""
    try:
        items = (Path("/proc") / str(pid) / "environ").read_bytes().split(b"\0")
    except OSError:
        return {}
    return dict(item.decode(errors="replace").split("=", 1) for item in items if b"=" in item)


def wait_for(find, seconds: float, proc=None):
    """Call ``find()`` until it returns something truthy (or ``seconds`` pass, or ``proc`` ends); its last value."""
    t0 = time.monotonic()
    while not (found := find()) and time.monotonic() - t0 < seconds and (proc is None or proc.poll() is None):
        time.sleep(0.05)
    return found


@contextmanager
def reaped(proc):
    """Around a test's work on the command ``proc`` (started with ``start_new_session=True``): on
    leaving while it still runs (a failed assertion, a hang guard's timeout), its whole session
    is killed and reaped, so that no test leaves a command behind."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
