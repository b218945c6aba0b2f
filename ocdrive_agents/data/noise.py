"""Noise injection during demonstration driving, as in conditional imitation learning
(Codevilla et al. 2018) and the paper's section IV-A.

Every ``every_s`` seconds of driving the *executed* steering gets a triangular impulse: it ramps
linearly from 0 to a peak of random sign and size and back to 0 over a random duration. The car
drifts and the expert, still in control, steers it back; the dataset keeps the expert's clean
label, so those recovery frames teach a policy how to come back to the lane. The frames under
noise (their label was not what was executed) and the ``after_frames`` frames that follow (the
car is still off its line) are flagged, and training drops them by default.

The paper's schedule (one impulse every 30 s) shows a policy few states off the expert's line.
Recovery data in the way of CIL and Roach perturbs far more often: ``every_s`` of a few seconds,
``throttle`` pulses beside the steering ones, and ``share`` of the episodes perturbed (Roach:
about 25 lateral spikes a minute on a fifth of its episodes); train with ``--keep-flagged`` to
learn from the perturbed frames, whose labels are the expert's clean ones.

``every_s``, ``throttle`` and ``share`` are settings of ``python -m ocdrive_agents.collect``
(``--noise-every``, ``--noise-throttle``, ``--noise-share``): each field's metadata holds its flag
(:func:`~ocdrive_agents.cli.flag`), from which the command makes its argument.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ocdrive_env.errors import OCDriveError, check_range

from ocdrive_agents.cli import flag, number, seconds

DURATION_MAX_S = 1.25
"""The default longest impulse (``duration_max_s``), and so the shortest ``--noise-every`` period."""


@dataclass(frozen=True)
class NoiseConfig:
    """Noise schedule and shape.

    Attributes:
        every_s: seconds between the onsets of two impulses; the first starts ``every_s`` after
            the episode starts. 0 disables noise.
        steer_min, steer_max: peak steering offset, in steering units ([-1, 1] is full lock).
        duration_min_s, duration_max_s: length of one impulse.
        throttle: also perturb the longitudinal command (a triangular throttle-or-brake pulse).
        throttle_max: peak of that pulse (positive = extra throttle, negative = brake).
        after_frames: frames after an impulse flagged as ``after_noise``.
        share: the fraction of episodes that are perturbed (each episode's own coin, from its
            seed); the others are driven clean. 1: every episode (the paper).
    """

    every_s: float = field(default=30.0, metadata=flag(
        "--noise-every", dest="noise_every", type=seconds(DURATION_MAX_S, 3600.0, allow_zero=True), metavar="S",
        shown_default="30 s; recovery data in the way of CIL and Roach: a few seconds",
        help=f"seconds of driving between two injected steering impulses, {DURATION_MAX_S:g}..3600, or 0 to "
             "disable noise"))
    steer_min: float = 0.15
    steer_max: float = 0.45
    duration_min_s: float = 0.5
    duration_max_s: float = DURATION_MAX_S
    throttle: bool = field(default=False, metadata=flag(
        "--noise-throttle", dest="noise_throttle", action="store_true", shown_default="",
        help="also inject longitudinal impulses (a throttle or brake pulse with each steering one)"))
    throttle_max: float = 0.5
    after_frames: int = 7
    share: float = field(default=1.0, metadata=flag(
        "--noise-share", dest="noise_share", type=number(0.0, 1.0, "a fraction"), metavar="P",
        shown_default="1, every episode",
        help="fraction of the episodes that are perturbed, each by its own seeded coin; the others are driven clean"))

    def __post_init__(self) -> None:
        check_range("noise every_s", self.every_s, 0.0, 3600.0)
        check_range("noise steer_max", self.steer_max, 0.0, 1.0)
        check_range("noise steer_min", self.steer_min, 0.0, self.steer_max)
        check_range("noise duration_max_s", self.duration_max_s, 0.0, 10.0, low_open=True)
        check_range("noise duration_min_s", self.duration_min_s, 0.0, self.duration_max_s, low_open=True)
        if not isinstance(self.after_frames, int) or self.after_frames < 0:
            raise OCDriveError(f"after_frames={self.after_frames!r} must be a non-negative integer")
        check_range("noise share", self.share, 0.0, 1.0)
        if self.every_s and self.every_s < self.duration_max_s:
            raise OCDriveError(f"noise every_s={self.every_s} is shorter than an impulse "
                               f"(duration_max_s={self.duration_max_s}); give a longer period or 0 to disable")


    def record(self) -> dict:
        """The settings as a dataset's manifest stores them. ``share`` came later: at its default
        it is left out, so that a dataset collected before it keeps its settings digest."""
        d = asdict(self)
        if d["share"] == 1.0:
            d.pop("share")
        return d


class NoiseInjector:
    """Applies the schedule frame by frame.

    ``apply(command)`` is called once per frame with the clean ``(throttle, steer, brake)`` and
    returns ``(executed, under_noise, after_noise)``.
    """

    def __init__(self, config: NoiseConfig, dt: float, seed: int) -> None:
        self.cfg = config
        self.dt = float(dt)
        self.rng = np.random.default_rng(seed)
        self.frame = 0
        # an episode outside the perturbed share is clean; its coin is a generator of its own, so
        # that share=1 draws the impulses exactly as before
        perturbed = config.share >= 1.0 or np.random.default_rng([int(seed), 0x5A4E]).random() < config.share
        self.period = int(round(config.every_s / dt)) if config.every_s > 0 and perturbed else 0
        self._impulse: tuple[int, int, float, float] | None = None   # start, length, steer peak, throttle peak
        self._since_end = config.after_frames + 1

    def _start(self) -> None:
        c, rng = self.cfg, self.rng
        n = max(2, int(round(rng.uniform(c.duration_min_s, c.duration_max_s) / self.dt)))
        peak = float(rng.choice([-1.0, 1.0]) * rng.uniform(c.steer_min, c.steer_max))
        tpeak = float(rng.uniform(-c.throttle_max, c.throttle_max)) if c.throttle else 0.0
        self._impulse = (self.frame, n, peak, tpeak)

    def apply(self, command) -> tuple[np.ndarray, bool, bool]:
        cmd = np.asarray(command, dtype=np.float64).copy()
        if self.period and self.frame > 0 and self.frame % self.period == 0:
            self._start()
        noisy = False
        if self._impulse is not None:
            start, n, peak, tpeak = self._impulse
            k = self.frame - start
            # triangle over frames 0..n-1: 0 at both ends' outside, peak in the middle
            tri = 1.0 - abs((k + 1) - (n + 1) / 2) / ((n + 1) / 2)
            cmd[1] = float(np.clip(cmd[1] + peak * tri, -1.0, 1.0))
            if tpeak > 0:
                cmd[0] = float(np.clip(cmd[0] + tpeak * tri, 0.0, 1.0))
            elif tpeak < 0:
                cmd[2] = float(np.clip(cmd[2] - tpeak * tri, 0.0, 1.0))
            noisy = True
            if k + 1 >= n:
                self._impulse = None
                self._since_end = 0
        else:
            self._since_end += 1
        after = (not noisy) and self._since_end <= self.cfg.after_frames
        self.frame += 1
        return cmd, noisy, after
