"""The settings of a DAgger run (:class:`DaggerConfig`) and the command line that rebuilds them."""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import BOX_STREAMS, ENV_SCENES, IMAGE_SIZE, frames_for

from ocdrive_agents.cli import (SEED_MAX, check_image_size, check_number, check_whole, command_line, flag, flag_names,
                                nonneg_int, number, positive_int, seconds)
from ocdrive_agents.cli import image_size as image_size_type
from ocdrive_agents.cli import seed as seed_type
from ocdrive_agents.dagger.mixture import DaggerError
from ocdrive_agents.dagger.schedule import BETA_KINDS, DEFAULT_EXPONENTIAL_P, beta_schedule
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import ModelConfig, ModelError
from ocdrive_agents.training.config import RECIPES

PROG = "ocdrive_agents.dagger"
"""The command, as ``python -m`` runs it."""

RETRAIN: tuple[str, ...] = ("continue", "scratch")
"""How each round's model is trained: on from the last round's weights, or a fresh one."""

MANY = 10 ** 12
"""Upper bound of the frame counts (a bound that no run reaches)."""


def default_workers() -> int:
    """Worker processes when none are asked for: one per CPU core."""
    return os.cpu_count() or 1


@dataclass(frozen=True)
class DaggerConfig:
    """Everything that decides a DAgger run (all but ``workers`` must match on resume).

    Each field is a setting defined once: its metadata (:func:`~ocdrive_agents.cli.flag`) holds
    its doc, which is the help of its flag (see ``python -m ocdrive_agents.dagger --help``), and
    the flag, from which the command makes its argument (:data:`CONFIG_FLAGS`); ``workers`` is a
    flag but no setting. The fields are in the order ``--help`` lists their flags. Raises
    :class:`DaggerError` for a value out of range.
    """

    model: str = field(default="sparse", metadata=flag("--model", choices=MODEL_NAMES, help="policy to train"))
    env_id: str = field(default="OCDrive-Urban-v0", metadata=flag("--env", choices=sorted(ENV_SCENES), help="environment"))
    rounds: int = field(default=3, metadata=flag(
        "--rounds", type=positive_int, metavar="N", help="DAgger rounds after round 0, >= 1"))
    frames_per_round: int = field(default=3000, metadata=flag(
        "--frames-per-round", type=positive_int, metavar="N", help="frames collected per round"))
    beta: str = field(default="linear", metadata=flag("--beta", choices=BETA_KINDS, help="beta schedule"))
    beta_param: float | None = field(default=None, metadata=flag(
        "--beta-param", type=number(-math.inf, math.inf, "a finite number"), metavar="X", shown_default="",
        help="linear: N, the round where beta reaches 0 (> 0, default --rounds); exponential: p in [0, 1] "
             f"(default {DEFAULT_EXPONENTIAL_P:g})"))
    max_frames: int | None = field(default=None, metadata=flag(
        "--max-frames", type=positive_int, metavar="N", shown_default="no bound",
        help="bound on the aggregate dataset; the oldest rounds are subsampled first"))
    seed: int = field(default=0, metadata=flag("--seed", type=seed_type, metavar="N", help="seed of everything"))
    boxes: str = field(default="gt", metadata=flag(
        "--boxes", choices=BOX_STREAMS,
        help="box stream the learner sees and is trained on. Every round records gt "
             "and noisy boxes; with detector (the learned detector's, the shipped weights) it also records "
             "the detector's boxes the learner drove on, and --data must be labelled first (python -m "
             "ocdrive_agents.perception.label --data DIR; round 0 collected here is labelled here)"))
    retrain: str = field(default="continue", metadata=flag(
        "--retrain", choices=RETRAIN,
        help="continue: from the last round's weights for --round-epochs; scratch: a fresh model for --epochs"))
    epochs: int = field(default=3, metadata=flag(
        "--epochs", type=positive_int, help="round-0 epochs (and per round with --retrain scratch)"))
    round_epochs: int = field(default=1, metadata=flag(
        "--round-epochs", type=positive_int, help="epochs per round with --retrain continue"))
    round0_frames: int = field(default=20000, metadata=flag(
        "--round0-frames", type=positive_int, metavar="N", help="expert frames collected for round 0 without --data"))
    episode_s: float = field(default=60.0, metadata=flag(
        "--episode-s", type=seconds(1.0, 3600.0), metavar="S", help="seconds per episode, 1..3600"))
    image_size: tuple[int, int] = field(default=IMAGE_SIZE, metadata=flag(
        "--image-size", type=image_size_type, metavar="HxW", help="camera image size"))
    eval_rollouts: int = field(default=1, metadata=flag(
        "--eval-rollouts", type=nonneg_int, metavar="N",
        help="closed-loop rollouts per held-out location per round, 0 = none"))
    eval_minutes: float = field(default=2.0, metadata=flag(
        "--eval-minutes", type=number(0.0, 24 * 60.0, "minutes", low_open=True), metavar="M",
        help="minutes per evaluation rollout"))
    takeover_s: float = field(default=5.0, metadata=flag(
        "--takeover-s", type=seconds(0.0, 3600.0, allow_zero=True), metavar="S",
        help="the expert takes over where the closed-loop protocol would (a collision, leaving the road, "
             "stuck) for at least S seconds and until recovered, then the learner drives again; 0: never "
             "(the learner drives on after any incident)"))
    eval_locations: str = field(default="test", metadata=flag(
        "--eval-locations", metavar="LOCS",
        help="where each round is evaluated: test (the held-out locations), names like urban/test-2, or "
             "fresh seeds >= 10000, comma-separated"))
    recipe: str = field(default="paper", metadata=flag(
        "--recipe", choices=tuple(RECIPES),
        help="training recipe of every round (see python -m ocdrive_agents.train --help)"))
    workers: int = field(default_factory=default_workers, metadata=flag(
        "--workers", type=positive_int, metavar="N", setting=False,
        shown_default=f"the number of CPU cores, {default_workers()} here", help="worker processes"))

    def __post_init__(self) -> None:
        self._check_names()
        self._whole("rounds", 1, 1000)
        self._whole("frames_per_round", 1, MANY)
        beta_schedule(self.beta, self.beta_param, 1, self.rounds)        # kind and parameter
        if self.max_frames is not None:
            self._whole("max_frames", 1, MANY)
            if self.max_frames < self.frames_per_round:
                raise DaggerError(f"max_frames={self.max_frames} is below frames_per_round={self.frames_per_round}: "
                                  "a round's own frames would not fit; raise --max-frames or lower --frames-per-round")
        self._whole("seed", 0, SEED_MAX)
        for name in ("epochs", "round_epochs"):
            self._whole(name, 1, 10_000)
        self._whole("round0_frames", 1, MANY)
        check_number("episode_s", self.episode_s, 1.0, 3600.0, error=DaggerError)
        self._check_image_size()
        self._whole("eval_rollouts", 0, 1000)
        check_number("eval_minutes", self.eval_minutes, 0.0, 24 * 60.0, low_open=True, error=DaggerError)
        check_number("takeover_s", self.takeover_s, 0.0, 3600.0, error=DaggerError)
        object.__setattr__(self, "takeover_s", float(self.takeover_s))
        self._check_eval_locations()
        self._whole("workers", 1, 4096)

    def _whole(self, name: str, low: int, high: int) -> None:
        object.__setattr__(self, name, check_whole(name, getattr(self, name), low, high, DaggerError))

    def _check_names(self) -> None:
        for name, value, choices in (("model", self.model, MODEL_NAMES), ("env_id", self.env_id, sorted(ENV_SCENES)),
                                     ("boxes", self.boxes, BOX_STREAMS), ("retrain", self.retrain, RETRAIN),
                                     ("recipe", self.recipe, tuple(RECIPES))):
            if value not in choices:
                raise DaggerError(f"{name}={value!r} is not valid; choose one of {', '.join(choices)}")

    def _check_eval_locations(self) -> None:
        from ocdrive_agents.evaluation.rollout import resolve_locations

        if not isinstance(self.eval_locations, str):
            raise DaggerError(f"eval_locations={self.eval_locations!r} must be a string such as test or 10001,10002")
        try:
            resolve_locations(self.eval_locations, self.env_id)
        except OCDriveError as exc:
            raise DaggerError(f"eval_locations: {exc}") from None

    def _check_image_size(self) -> None:
        """The env's range of sides (:data:`~ocdrive_env.spec.IMAGE_SIDE_PX`), then the models'
        own (:class:`~ocdrive_agents.policies.ModelConfig`): every round trains one."""
        size = check_image_size("image_size", self.image_size, DaggerError)
        try:
            ModelConfig(name=self.model, image_size=size)
        except ModelError as exc:
            raise DaggerError(f"{exc}: every round trains a {self.model} model on these images") from None
        object.__setattr__(self, "image_size", size)

    @property
    def episode_frames(self) -> int:
        """Frames of one episode (``episode_s`` at the env's frame rate, at least 1)."""
        return max(1, frames_for(self.episode_s))

    def betas(self) -> list[float]:
        """``beta_0 .. beta_rounds``."""
        return [beta_schedule(self.beta, self.beta_param, i, self.rounds) for i in range(self.rounds + 1)]

    def record(self) -> dict:
        """The settings as stored in (and compared against) ``dagger.json``; ``workers`` left out."""
        d = asdict(self)
        d.pop("workers")
        d["image_size"] = list(self.image_size)
        return json.loads(json.dumps(d))

    def command_line(self, out: Path, data: Path | None = None, round0_checkpoint: Path | None = None) -> str:
        """The command line that runs these settings into ``out`` (with round 0's inputs): the
        ``command_line`` of ``dagger.json`` and of the aggregate's manifest."""
        return command_line(PROG, self, CONFIG_FLAGS,
                            {"--out": out, "--data": data, "--round0-checkpoint": round0_checkpoint})

    def command(self, out: Path, data: Path | None = None, round0_checkpoint: Path | None = None) -> str:
        """Deprecated: the old name of :meth:`command_line`."""
        import warnings

        warnings.warn("DaggerConfig.command() is deprecated: it is DaggerConfig.command_line() now",
                      DeprecationWarning, stacklevel=2)
        return self.command_line(out, data, round0_checkpoint)


CONFIG_FLAGS: dict[str, str] = flag_names(DaggerConfig)
"""The command-line flag of each setting of :class:`DaggerConfig` (``workers`` is no setting),
from its fields (:func:`~ocdrive_agents.cli.flag_names`)."""

FLAGS: dict[str, str] = {**CONFIG_FLAGS, "data": "--data", "round0_checkpoint": "--round0-checkpoint",
                         "detector_weights_sha256": "the learned detector's weights (SHA-256)"}
"""The flag of every setting recorded in ``dagger.json`` (the config's and round 0's inputs; with
``--boxes detector`` also the env's detector weights, which no flag sets: the shipped ones)."""

LEGACY: dict[str, object] = {"takeover_s": 0.0, "eval_locations": "test", "detector_weights_sha256": None}
"""What a setting that a run's ``dagger.json`` does not record was when that run was made (the
settings added since): ``--resume`` of an older run compares against these."""


__all__ = ["DaggerConfig", "CONFIG_FLAGS", "FLAGS", "LEGACY", "RETRAIN", "PROG", "default_workers"]
