"""What decides a training run (:class:`TrainConfig`, stored in ``train.json`` and checked on
``--resume``) and the error of a run that cannot start or go on."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from ocdrive_env.control import LATERAL_MODES
from ocdrive_env.errors import OCDriveError

from ocdrive_agents.cli import SEED_MAX, bounded_int, check_number, check_whole, number
from ocdrive_env.spec import BOX_STREAMS
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import ModelConfig, ModelError
from ocdrive_agents.policies.config import COMMAND_MODES, RENAMED, accepts_renamed, renamed_keys
from ocdrive_agents.policies.pretrained import BACKBONE_INITS
from ocdrive_agents.training.speedbins import N_BINS, SpeedBins

TARGETS = ("action", "future")
"""What a run learns: the expert's action (9 classes) or its future speeds (900 joint bins)."""


class TrainError(OCDriveError):
    """A training run that cannot start or go on; the message says what to do."""


@accepts_renamed
@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (stored in ``train.json`` and checked on ``--resume``).
    ``TrainConfig(command=...)``, the old name of ``command_mode``, still works (deprecated)."""

    model: str = "sparse"
    boxes: str = "gt"
    epochs: int = 3
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 128
    data_fraction: float = 1.0
    val_fraction: float = 0.1
    seed: int = 0                          # the weights' initialisation and the batch order
    split_seed: int | None = 0             # which episodes are held out for validation and which a data_fraction
                                           # keeps: fixed across training seeds, so seeds differ only in `seed`'s
                                           # part; None: the run's seed (every run before this field)
    keep_flagged: bool = False
    k: int = 5
    use_speed: bool = False
    target: str = "action"                 # "action" (9 classes) or "future" (900 joint speed bins)
    bins: tuple[float, float] | None = None   # future target: (v_max, w_max) of the speed bins
    # the levers of a policy that drives (all off: the paper's recipe; see RECIPES)
    command_mode: str = "none"             # how the route command enters: none, branch or input (was `command`)
    speed_loss: float = 0.0                # > 0: a speed-prediction head, its squared error weighted so
    soft_lateral: bool = False             # soft lateral labels from the expert's steering (objective.soft_labels)
    lateral: str = "argmax"                # how the trained model is executed: argmax, expected or hybrid
    corner_accel: float = 0.0              # m/s^2: a full turn is min(1/5.5 m, corner_accel / v^2); 0: 1/5.5 m
    layout: tuple[int, int] = (0, 0)       # (rows, columns) of the layout grid appended to G; (0, 0) none
    wait_weight: float = 1.0               # loss weight of waiting frames (standing, labelled stop)
    turn_weight: float = 1.0               # loss weight of frames labelled left or right
    keyframe_repeat: int = 1               # times each key frame (around a change between the expert's stop and
                                           # go labels: setting off, stopping) is seen per epoch (frames.key_frames)
    backbone_init: str = "scratch"         # how the backbone starts: scratch, or pretrained (the shipped weights
                                           # of ocdrive_agents.policies.pretrained; the heads start as usual)

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise TrainError(f"target={self.target!r} is not valid; choose {' or '.join(TARGETS)}")
        if self.target == "future" and self.bins is None:
            raise TrainError("the future target needs its speed bins (v_max, w_max); see ocdrive_agents.training.speedbins")
        if self.model not in MODEL_NAMES:
            raise TrainError(f"unknown model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if self.boxes not in BOX_STREAMS:
            raise TrainError(f"boxes={self.boxes!r} is not valid; choose {' or '.join(BOX_STREAMS)}")
        check_whole("epochs", self.epochs, 1, 10_000, error=TrainError)
        check_whole("batch_size", self.batch_size, 1, 65536, error=TrainError)
        check_number("data_fraction", self.data_fraction, 0.0, 1.0, low_open=True, error=TrainError)
        check_number("val_fraction", self.val_fraction, 0.0, 1.0, error=TrainError)
        if self.val_fraction == 1.0:
            raise TrainError("val_fraction=1 leaves no episodes to train on; give a fraction in [0, 1)")
        check_number("lr", self.lr, 0.0, math.inf, low_open=True, error=TrainError)
        check_number("weight_decay", self.weight_decay, 0.0, math.inf, error=TrainError)
        check_number("speed_loss", self.speed_loss, 0.0, 1e6, error=TrainError)
        check_number("wait_weight", self.wait_weight, 0.0, 1e6, error=TrainError)
        check_number("turn_weight", self.turn_weight, 0.0, 1e6, error=TrainError)
        check_whole("keyframe_repeat", self.keyframe_repeat, 1, 1000, error=TrainError)
        if self.split_seed is not None:
            check_whole("split_seed", self.split_seed, 0, SEED_MAX, error=TrainError)
        if self.speed_loss > 0 and self.target != "action":
            raise TrainError("speed_loss is for the action target; the future target has no speed head")
        if not isinstance(self.soft_lateral, bool):
            raise TrainError(f"soft_lateral={self.soft_lateral!r} must be true or false")
        if self.lateral not in LATERAL_MODES:
            raise TrainError(f"lateral={self.lateral!r} is not valid; choose one of {', '.join(LATERAL_MODES)}")
        if self.backbone_init not in BACKBONE_INITS:
            raise TrainError(f"backbone_init={self.backbone_init!r} is not valid; choose {' or '.join(BACKBONE_INITS)}")
        object.__setattr__(self, "layout", tuple(self.layout))
        try:  # the model's own options (k, command_mode, layout), checked here, before a run writes anything
            self.model_config()
        except ModelError as exc:
            raise TrainError(str(exc)) from None

    def model_config(self, image_size: tuple[int, int] | None = None) -> ModelConfig:
        """The policy this run trains, for images of ``image_size`` (default: the model's default)."""
        size = {} if image_size is None else {"image_size": tuple(image_size)}
        return ModelConfig(name=self.model, k=self.k, use_speed=self.use_speed,
                           offline_bins=N_BINS if self.target == "future" else 0, command_mode=self.command_mode,
                           speed_head=self.speed_loss > 0, layout=self.layout,
                           lateral=self.lateral, corner_accel=self.corner_accel, **size)

    @property
    def data_seed(self) -> int:
        """The seed of the validation split and the data_fraction subset: ``split_seed``, or the
        run's ``seed`` where that is None."""
        return self.seed if self.split_seed is None else self.split_seed

    def extra_fields(self) -> tuple[str, ...]:
        """The dataset fields this run reads besides images, boxes, speed and the target."""
        return (("command",) if self.command_mode != "none" else ()) + (("expert_command",) if self.soft_lateral else ())

    def speed_bins(self) -> SpeedBins | None:
        """The future target's bins, or None for the action target."""
        return SpeedBins(*self.bins) if self.target == "future" else None


LEGACY: dict[str, object] = {"backbone_init": "scratch", "split_seed": None}
"""What a run recorded before a :class:`TrainConfig` field existed was trained with: a ``train.json``
or checkpoint without the field compares (``--resume``) as if it held this value."""


def with_legacy(config: dict) -> dict:
    """A recorded :class:`TrainConfig` dict under today's field names (``command`` reads as
    ``command_mode``: :data:`~ocdrive_agents.policies.config.RENAMED`) with the fields it predates
    filled in (:data:`LEGACY`)."""
    if not RENAMED.keys().isdisjoint(config):
        try:
            config = renamed_keys(config)
        except ModelError as exc:
            raise TrainError(f"a recorded training config: {exc}") from None
    return {**LEGACY, **config}


_DRIVE = {"command_mode": "branch", "use_speed": True, "speed_loss": 0.5, "soft_lateral": True, "lateral": "argmax",
          "layout": (3, 5)}
RECIPES: dict[str, dict] = {
    "paper": {},
    "drive": dict(_DRIVE),
    "drive-pretrained": {**_DRIVE, "backbone_init": "pretrained"},
}
"""Named sets of :class:`TrainConfig` levers (``--recipe``): ``paper`` is the paper's recipe (no
route command, no speed, hard labels, ``G`` alone); ``drive`` turns on the levers of a policy that
drives: route-command branches, the speed input with its auxiliary speed loss, soft lateral labels
and the layout grid, executed by the argmax (the expected curvature steered worse in town and on
the highway: ``experiments/results/ablation`` measures each lever); ``drive-pretrained`` is
``drive`` with the backbone started from the shipped pretrained weights (``--backbone-init
pretrained``; ``experiments/results/pretraining`` measures it). Every recipe not naming
``backbone_init`` starts from scratch."""


def recipe(name: str) -> dict:
    """The levers of recipe ``name`` (:data:`RECIPES`)."""
    if name not in RECIPES:
        raise TrainError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    return dict(RECIPES[name])


def add_lever_arguments(ap: argparse.ArgumentParser) -> None:
    """``--recipe`` and the flags of each lever (a flag given overrides the recipe's value)."""
    g = ap.add_argument_group("recipe", "what the policy reads and how it is trained (default: the paper's)")
    g.add_argument("--recipe", choices=tuple(RECIPES), default="paper",
                   help="paper: the paper's recipe; drive: every lever below on (but the backbone's start); "
                        "drive-pretrained: drive from the pretrained backbone (default: paper)")
    g.add_argument("--command-mode", "--command", dest="command_mode", choices=COMMAND_MODES, default=None,
                   action=_RenamedFlag,
                   help="how the route command enters: none, branch (one action head per command) or input "
                        "(a one-hot into the final layer); --command is its old name (deprecated)")
    g.add_argument("--use-speed", action=argparse.BooleanOptionalAction, default=None,
                   help="feed the ego speed to the final layer")
    g.add_argument("--speed-loss", type=number(0.0, 1e6, "a loss weight"), default=None,
                   help="weight of the auxiliary speed-prediction loss (0: no speed head)")
    g.add_argument("--soft-lateral", action=argparse.BooleanOptionalAction, default=None,
                   help="soft lateral labels: the distribution whose expected curvature is the expert's steering")
    g.add_argument("--lateral", choices=LATERAL_MODES, default=None,
                   help="how the model is executed: argmax (the paper), expected (steer the expected curvature) or "
                        "hybrid (a most probable turn steers its corner, else the expected curvature)")
    g.add_argument("--corner-accel", type=number(0.0, 100.0, "m/s^2"), default=None,
                   help="a full turn is the curvature min(1/5.5 m, A / speed^2) (soft labels and execution); "
                        "0: the PID's fixed 5.5 m corner")
    g.add_argument("--layout", type=_grid, default=None, metavar="RxC",
                   help="grid of F's cells appended to G (e.g. 3x5), 0x0 for none")
    g.add_argument("--wait-weight", type=number(0.0, 1e6, "a loss weight"), default=None,
                   help="loss weight of waiting frames (the ego standing, labelled stop; 1: as any frame)")
    g.add_argument("--turn-weight", type=number(0.0, 1e6, "a loss weight"), default=None,
                   help="loss weight of frames labelled left or right (1: as any frame)")
    g.add_argument("--keyframe-repeat", type=bounded_int(1, 1000), default=None, metavar="N",
                   help="each key frame (within half a second of a change between the expert's stop and go labels: "
                        "setting off from a stop line, stopping) is seen N times per epoch (1: as any frame)")
    g.add_argument("--backbone-init", choices=BACKBONE_INITS, default=None,
                   help="how the backbone starts: scratch (a fresh initialisation) or pretrained (the package's "
                        "backbone pretrained on the world's per-pixel classes, the same weights for every model; "
                        "docs/pretraining.md) (default: the recipe's, scratch)")


class _RenamedFlag(argparse.Action):
    """A flag that also answers to its old name (the option strings after the first), which
    still works but warns: a :class:`DeprecationWarning` and a ``warning:`` line on stderr (the
    flags are parsed before the console's logging is set up)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if option_string is not None and option_string != self.option_strings[0]:
            import sys
            import warnings

            message = f"{option_string} is deprecated: it is {self.option_strings[0]} now"
            warnings.warn(message, DeprecationWarning, stacklevel=2)
            print(f"warning: {message}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def _grid(text: str) -> tuple[int, int]:
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not RxC (e.g. 3x5, or 0x0 for none)") from None
    return rows, cols


def levers_of(args: argparse.Namespace) -> dict:
    """The :class:`TrainConfig` levers of parsed arguments: the recipe's, with each flag given on top."""
    levers = recipe(args.recipe)
    for name in ("command_mode", "use_speed", "speed_loss", "soft_lateral", "lateral", "corner_accel", "layout",
                 "wait_weight", "turn_weight", "keyframe_repeat", "backbone_init"):
        if getattr(args, name) is not None:
            levers[name] = getattr(args, name)
    return levers


__all__ = ["TARGETS", "TrainError", "TrainConfig", "RECIPES", "LEGACY", "with_legacy", "recipe", "add_lever_arguments", "levers_of"]
