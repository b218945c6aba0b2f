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
