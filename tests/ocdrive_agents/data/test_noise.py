"""The noise injector (ocdrive_agents.data.noise): impulses on schedule, flagged with the frames after."""

import numpy as np
import pytest

from ocdrive_agents.data.noise import NoiseConfig, NoiseInjector
from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import FRAME_HZ, frames_for

DT = 1 / FRAME_HZ


def test_noise_comes_on_schedule_and_is_flagged_with_the_7_frames_after():
    cfg = NoiseConfig(every_s=2.0, duration_min_s=0.5, duration_max_s=1.0)
    inj = NoiseInjector(cfg, dt=DT, seed=3)
    clean = np.array([0.3, 0.1, 0.0])
    flags, after, steer = [], [], []
    for _ in range(frames_for(10)):
        cmd, n, a = inj.apply(clean)
        flags.append(n)
        after.append(a)
        steer.append(cmd[1])
        assert n or np.array_equal(cmd, clean)           # outside noise the command is untouched
        assert not (n and a)
    flags, after, steer = np.array(flags), np.array(after), np.array(steer)
    onsets = np.nonzero(flags & ~np.concatenate([[False], flags[:-1]]))[0]
    assert list(onsets) == [24, 48, 72, 96]
    for o in onsets:
        end = o + np.argmin(flags[o:])                   # first clean frame
        n = end - o
        assert frames_for(cfg.duration_min_s) <= n <= frames_for(cfg.duration_max_s)
        assert after[end:end + 7].all() and not after[end + 7]
        off = steer[o:end] - clean[1]
        peak = int(np.argmax(np.abs(off)))
        assert np.sign(off).min() == np.sign(off).max()  # one sign per impulse
        assert cfg.steer_min * 0.5 <= abs(off[peak]) <= cfg.steer_max
        # triangular: rises to the peak, then falls
        assert np.all(np.diff(np.abs(off[:peak + 1])) >= -1e-12) and np.all(np.diff(np.abs(off[peak:])) <= 1e-12)
    assert not flags[:24].any() and not after[:24].any()


def test_noise_config_rejects_nonsense():
    with pytest.raises(OCDriveError):
        NoiseConfig(every_s=-1)
    with pytest.raises(OCDriveError):
        NoiseConfig(every_s=0.5, duration_max_s=1.0)
    assert NoiseInjector(NoiseConfig(every_s=0), DT, 0).apply([0.1, 0.0, 0.0])[1] is False


# --------------------------------------------------------------------------- recorded episodes


def test_share_perturbs_that_fraction_of_episodes_and_leaves_the_rest_clean():
    from ocdrive_agents.data.noise import NoiseConfig, NoiseInjector

    def impulses(cfg, seed):
        inj = NoiseInjector(cfg, dt=1 / 12, seed=seed)
        return [inj.apply((0.5, 0.0, 0.0))[1] for _ in range(12 * 20)]

    dense = NoiseConfig(every_s=2.0, throttle=True)
    for seed in range(5):      # share 1 draws exactly what the config without the field drew
        assert impulses(dense, seed) == impulses(NoiseConfig(every_s=2.0, throttle=True, share=1.0), seed)
        assert any(impulses(dense, seed))
    assert not any(any(impulses(NoiseConfig(every_s=2.0, share=0.0), s)) for s in range(20))
    perturbed = [any(impulses(NoiseConfig(every_s=2.0, share=0.3), s)) for s in range(200)]
    assert 0.2 < np.mean(perturbed) < 0.4
    assert "share" not in NoiseConfig().record() and NoiseConfig(share=0.3).record()["share"] == 0.3
