"""Fixtures shared by the whole test suite."""

from __future__ import annotations

import pytest


@pytest.fixture
def one_thread():
    """Run torch on one thread for the test: the tests use small batches, where one thread is as
    fast and does not fight the other processes of a 2-core machine. Use it in a test module with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def collect_urban(tmp_path_factory):
    """``collect_urban(name, frames, seed, episode_s, workers=2, image_size=(48, 80))``: a small
    expert dataset of the town, collected for real into a fresh temporary folder ``<name>/urban``
    (what a test module's dataset fixture returns)."""
    from ocdrive_agents.data.collect import Settings, collect

    def make(name: str, frames: int, seed: int, episode_s: float, workers: int = 2, image_size=(48, 80)):
        out = tmp_path_factory.mktemp(name) / "urban"
        collect(Settings(env_id="OCDrive-Urban-v0", frames=frames, seed=seed, episode_s=episode_s,
                         image_size=image_size), out, n_workers=workers, quiet=True)
        return out

    return make


@pytest.fixture(autouse=True, scope="session")
def _compiled_kernels():
    """Compile the world's and the camera's numba kernels once, in this process, before any test
    starts worker processes: on a fresh checkout each process would otherwise compile them at
    the same time (about 15 s of CPU each); afterwards every process loads them from the cache."""
    from ocdrive_env.envs import OCDriveEnv

    for scene in ("urban", "highway"):
        env = OCDriveEnv(scene=scene, boxes="noisy")
        env.reset(seed=0)
        for a in range(9):
            env.step(a)
        env.close()


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_under_pytests_temporary_folder(tmp_path_factory):
    """Stable-Baselines3 makes a log folder even for a silent model (``$SB3_LOGDIR``, else
    ``/tmp/SB3-<date>``); keep the tests' ones in pytest's own temporary folder."""
    import os

    before = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3-logs"))
    yield
    if before is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = before


@pytest.fixture(autouse=True, scope="session")
def _sigint_not_ignored():
    """The Ctrl-C tests send SIGINT to the commands they start. A test run started in the
    background of a non-interactive shell (``cmd &``, or under ``nohup``) has SIGINT *ignored*,
    and every process it starts inherits that, so those commands could never see a Ctrl-C.
    Handle SIGINT as Python normally does for the whole run; the commands started from here then
    begin with the default disposition, as from a terminal."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


class VirtualDisplay:
    """An Xvfb server for the window tests: ``name`` (``":N"``) and :meth:`grab`, the pixels of
    its whole screen as the X server holds them (its ``-fbdir`` framebuffer, an XWD file)."""

    def __init__(self, name: str, framebuffer) -> None:
        self.name, self.framebuffer = name, framebuffer

    def grab(self):
        """The screen now, ``uint8 [H, W, 3]`` RGB."""
        import struct

        import numpy as np

        data = self.framebuffer.read_bytes()
        header = struct.unpack(">25I", data[:100])        # XWD: header size, ..., width, height, ..., bytes a line
        size, width, height, per_line, bpp, colours = header[0], header[4], header[5], header[12], header[11], header[19]
        assert bpp == 32 and header[7] == 0, "the display is made 24-bit TrueColor, stored little-endian BGRX"
        rows = np.frombuffer(data, np.uint8, count=per_line * height, offset=size + 12 * colours)
        return rows.reshape(height, per_line)[:, :width * 4].reshape(height, width, 4)[:, :, 2::-1].copy()

    def find(self, frame, timeout_s: float = 5.0):
        """``(x, y)`` of the screen's top-left pixel where ``frame`` (``uint8 [h, w, 3]``) is shown
        pixel for pixel, waiting up to ``timeout_s`` for the X server to draw it; None if nowhere."""
        import time

        import cv2
        import numpy as np

        end = time.monotonic() + timeout_s
        while True:
            screen = self.grab()
            fit = cv2.matchTemplate(screen, np.ascontiguousarray(frame), cv2.TM_SQDIFF)
            _, _, (x, y), _ = cv2.minMaxLoc(fit)
            if np.array_equal(screen[y:y + frame.shape[0], x:x + frame.shape[1]], frame):
                return x, y
            if time.monotonic() > end:
                return None
            time.sleep(0.05)


@pytest.fixture(scope="session")
def _xvfb(tmp_path_factory):
    import os
    import select
    import shutil
    import subprocess
    import sys

    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb): the window tests need a virtual X display")
    fbdir = tmp_path_factory.mktemp("xvfb")
    read, write = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(write), "-screen", "0", "1280x800x24", "-fbdir", str(fbdir),
                             "-nolisten", "tcp"], pass_fds=(write,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    os.close(write)
    try:
        number = b""
        while not number.endswith(b"\n") and select.select([read], [], [], 20.0)[0]:
            chunk = os.read(read, 16)
            if not chunk:
                break
            number += chunk
        if not number.strip().isdigit():
            pytest.skip(f"Xvfb did not start (exit code {proc.poll()}): the window tests need a virtual X display")
        yield VirtualDisplay(f":{int(number)}", fbdir / "Xvfb_screen0")
    finally:
        os.close(read)
        pygame = sys.modules.get("pygame")
        if pygame is not None:              # a window a failed test left open: closed before its server goes
            pygame.display.quit()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def x_display(_xvfb, monkeypatch):
    """A virtual X display (Xvfb, one for the session) as this test's ``DISPLAY``, with no Wayland
    display and SDL choosing its video driver itself; skips the test, saying why, without Xvfb."""
    monkeypatch.setenv("DISPLAY", _xvfb.name)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    return _xvfb


@pytest.fixture
def no_display(monkeypatch):
    """A machine without a display, as far as this test can tell."""
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(name, raising=False)
