"""Finding and waiting for processes in the fault tests (Linux ``/proc``)."""

from __future__ import annotations

import time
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


def wait_gone(pids: list[int], seconds: float) -> list[int]:
    """Wait up to ``seconds`` for ``pids`` to end; returns those still running."""
    t0 = time.monotonic()
    while any(alive(p) for p in pids) and time.monotonic() - t0 < seconds:
        time.sleep(0.05)
    return [p for p in pids if alive(p)]
