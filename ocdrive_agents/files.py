"""Files that are never half-written, and directories that have one writer at a time.

Every output a later run reads back (manifests, checkpoints, resume state, rollout records,
metrics, tables) is written with :func:`atomic_write`: into a temporary file beside the target,
flushed to disk, then renamed over it, so a kill at any moment leaves either the old file or the
new one, never a torn one. A directory built whole elsewhere replaces an old one with
:func:`replace_directory` (the old one is renamed aside, never deleted before the new one is in
place). :func:`lock_directory` gives a directory one writer (``flock``).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable

TMP_SUFFIX = ".tmp"
"""Suffix of a file being written; a stray one is a write that a kill interrupted."""


def fsync_path(path: str | os.PathLike) -> None:
    """Flush ``path`` (a file or, on POSIX, a directory) to disk; errors are ignored."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory entry (a rename inside it) to disk, where the OS allows it."""
    if os.name == "posix":
        fsync_path(path)


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` to write a temporary file beside ``path``, flush it and rename it over
    ``path``. On any error the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        write(tmp)
        fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path: str | os.PathLike, doc: Any, indent: int | None = 2) -> Path:
    """Write ``doc`` as JSON (with a final newline) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(doc, indent=indent) + "\n")


def replace_directory(new: str | os.PathLike, final: str | os.PathLike, aside: str | os.PathLike) -> Path:
    """Move the finished directory ``new`` to ``final``, replacing a directory there, so that a
    kill at any moment leaves a whole directory: the old ``final`` is renamed to ``aside``, ``new``
    renamed to ``final``, then ``aside`` deleted. Nothing is deleted before the new one is in
    place; a kill between the two renames leaves the old one whole at ``aside``, which
    :func:`recover_directory` (called first here, and by whoever next writes ``final``) puts
    back. ``new``, ``final`` and ``aside`` must be on one file system (renames, not copies);
    ``aside`` is best in the writer's own temporary folder, where no reader lists it. When
    ``new`` cannot be moved in, the old directory is put back and the error raised."""
    new, final, aside = Path(new), Path(final), Path(aside)
    recover_directory(final, aside)
    final.parent.mkdir(parents=True, exist_ok=True)
    moved = final.exists() or final.is_symlink()
    if moved:
        aside.parent.mkdir(parents=True, exist_ok=True)
        os.replace(final, aside)
        fsync_dir(aside.parent)
    try:
        os.replace(new, final)
    except BaseException:
        if moved:
            os.replace(aside, final)       # the new one could not go in: the old one stays
        raise
    fsync_dir(final.parent)
    _remove(aside)
    return final


def _remove(path: Path) -> None:
    """Delete a directory tree, a file or a symbolic link (not what it points to), if there."""
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


def recover_directory(final: str | os.PathLike, aside: str | os.PathLike) -> str | None:
    """Finish a :func:`replace_directory` that a kill cut short; returns what was done
    (``"restored"``: the old directory put back at ``final``, ``"removed"``: the leftover old one
    deleted, the new one being in place) or None when there was nothing to do."""
    final, aside = Path(final), Path(aside)
    if not (aside.exists() or aside.is_symlink()):
        return None
    if final.exists() or final.is_symlink():
        _remove(aside)             # cut while deleting the old one: the new one is in place
        return "removed"
    os.replace(aside, final)       # cut between the two renames: the old one goes back
    fsync_dir(final.parent)
    return "restored"


def lock_directory(lock_path: Path, busy: str, error: type[Exception]):
    """Hold an exclusive ``flock`` on ``lock_path`` (created) so that two writers never share a
    directory; returns the file descriptor (``None`` off POSIX) for :func:`unlock_directory`.
    Raises ``error(busy)`` when another process holds it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return None
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise error(busy) from None
    return fd


def unlock_directory(lock_path: Path, fd) -> None:
    """Release a lock from :func:`lock_directory` and remove its file."""
    if fd is None:
        return
    try:
        lock_path.unlink()
    except OSError:
        pass
    os.close(fd)
