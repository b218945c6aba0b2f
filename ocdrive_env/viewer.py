"""A pygame window that shows RGB frames at a fixed rate: the env's ``render_mode="human"`` and
``python -m ocdrive_agents.rollout --watch``.

Modelled on highway-env's own viewer (``highway_env.envs.common.graphics.EnvViewer``), with
pygame (highway-env's own dependency; ``pygame-ce`` provides the same ``pygame`` module). Unlike
highway-env's, it draws nothing itself: it is handed whole frames (the env's
:meth:`~ocdrive_env.envs.OCDriveEnv.debug_view`, the camera with its boxes beside the top-down
map, or a driving policy's view) and blits them, one per call of :meth:`Viewer.show`, no faster
than ``fps`` frames per second (real time for the env's frame rate).

A machine without a display gets one :class:`~ocdrive_env.errors.OCDriveError` line when the
viewer is made (on Linux: no ``DISPLAY`` or ``WAYLAND_DISPLAY``; anywhere: pygame cannot open a
window), not a traceback. Setting ``SDL_VIDEODRIVER`` (e.g. ``dummy``) skips the ``DISPLAY``
check and leaves the choice of video driver to SDL.
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

from .errors import OCDriveError

HEADLESS_HINT = "run it on a machine with a screen, or under a virtual one (xvfb-run -a python ...)"


def display_problem() -> str | None:
    """Why no window can open here (a sentence), or ``None`` when one may: on Linux and the BSDs
    a window needs ``DISPLAY`` (X11) or ``WAYLAND_DISPLAY``, unless ``SDL_VIDEODRIVER`` names
    SDL's video driver explicitly."""
    if os.environ.get("SDL_VIDEODRIVER"):
        return None
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "neither DISPLAY nor WAYLAND_DISPLAY is set"
    return None


WINDOWLESS_DRIVERS = ("offscreen", "dummy", "evdev")
"""SDL video drivers that show no window (SDL falls back on them where none opens)."""


def _native_driver() -> str | None:
    """``"x11"`` where only ``DISPLAY`` is set on Linux (so that SDL neither tries Wayland first,
    with a stray error line, nor falls back on a windowless driver); else None (SDL's choice)."""
    if sys.platform.startswith("linux") and os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        return "x11"
    return None


@contextlib.contextmanager
def _video_driver(name: str | None):
    """``SDL_VIDEODRIVER=name`` while SDL's video starts (it reads it then), as it was after."""
    if name is None:
        yield
        return
    os.environ["SDL_VIDEODRIVER"] = name
    try:
        yield
    finally:
        os.environ.pop("SDL_VIDEODRIVER", None)


def _pygame():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        raise OCDriveError("a window needs pygame (highway-env's dependency): pip install pygame-ce") from None
    return pygame


class Viewer:
    """One pygame window, sized to the frames it is shown.

    Args:
        title: the window's caption.
        fps: the most frames a second :meth:`show` displays (it waits to keep to it); 0 or None:
            as fast as frames come.
        what: what asked for the window, for the error message (``"render_mode='human'"``).
        instead: what to do instead on a machine without a display, for the error message.

    Raises:
        OCDriveError: no display, or pygame cannot open one (one line, with what to do instead).
    """

    def __init__(self, title: str = "OCDrive", fps: float | None = None, what: str = "a window",
                 instead: str = "") -> None:
        hint = HEADLESS_HINT + (f"; or {instead}" if instead else "")
        problem = display_problem()
        if problem is not None:
            raise OCDriveError(f"{what} needs a display; {problem}; {hint}")
        pg = self.pg = _pygame()
        asked = os.environ.get("SDL_VIDEODRIVER")
        try:
            with _video_driver(None if asked else _native_driver()):
                pg.display.init()
        except pg.error as exc:
            raise OCDriveError(f"{what} needs a display; pygame cannot open one ({exc}); {hint}") from None
        driver = pg.display.get_driver()
        if driver in WINDOWLESS_DRIVERS and driver != asked:      # SDL's silent fallback: no window anyone sees
            pg.display.quit()
            raise OCDriveError(f"{what} needs a display; pygame cannot open one (SDL fell back to its {driver} "
                               f"video driver); {hint}")
        pg.display.set_caption(title)
        self.hint = hint
        self.fps = float(fps or 0.0)
        self.clock = pg.time.Clock()
        self.screen = None
        self.size: tuple[int, int] | None = None
        self.closed = False
        """True once the window is closed (by :meth:`close`, or by its close button)."""
        self.frames = 0
        """How many frames the window has shown."""

    def show(self, frame: np.ndarray, wait: bool = True) -> bool:
        """Show ``frame`` (``uint8 [H, W, 3]`` RGB) in the window (made, or resized, to its size)
        and handle the window's events; with ``wait``, first wait until ``1 / fps`` seconds have
        passed since the last frame. Returns False (and shows nothing) once the window is closed."""
        if self.closed:
            return False
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise OCDriveError(f"a frame to show must be uint8 [H, W, 3] RGB, got shape {frame.shape}")
        pg = self.pg
        h, w = frame.shape[:2]
        if self.screen is None or self.size != (w, h):
            try:
                self.screen = pg.display.set_mode((w, h))
            except pg.error as exc:
                self.close()
                raise OCDriveError(f"cannot open a {w}x{h} window ({exc}); {self.hint}") from None
            self.size = (w, h)
        if not self.pump():
            return False
        self.screen.blit(pg.image.frombuffer(frame.tobytes(), (w, h), "RGB"), (0, 0))
        if wait and self.fps > 0:
            self.clock.tick(self.fps)
        pg.display.flip()
        self.frames += 1
        return True

    def pump(self) -> bool:
        """Handle the window's events (its close button closes it); False once it is closed."""
        if self.closed:
            return False
        for event in self.pg.event.get():
            if event.type == self.pg.QUIT:
                self.close()
                return False
        return True

    def pixels(self) -> np.ndarray:
        """What the window's surface holds now, ``uint8 [H, W, 3]`` RGB (for tests and screenshots)."""
        if self.screen is None or self.closed:
            raise OCDriveError("the window is not open")
        return np.ascontiguousarray(np.moveaxis(self.pg.surfarray.array3d(self.screen), 0, 1))

    def close(self) -> None:
        """Close the window (again: nothing)."""
        if not self.closed:
            self.closed = True
            self.screen = None
            self.pg.display.quit()


__all__ = ["Viewer", "display_problem", "HEADLESS_HINT"]
