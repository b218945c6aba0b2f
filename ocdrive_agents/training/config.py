"""What decides a training run (:class:`TrainConfig`, stored in ``train.json`` and checked on
``--resume``) and the error of a run that cannot start or go on."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

from ocdrive_env.control import LATERAL_MODES
from ocdrive_env.errors import OCDriveError

from ocdrive_agents.cli import (SEED_MAX, add_flag, bounded_int, check_number, check_whole, flag, flags_of, fraction,
                                no_flag, number, positive_int, settings_of)
from ocdrive_agents.cli import seed as seed_type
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


def _split_seed(text: str) -> int | None:
    """``--split-seed``: a seed, or ``seed`` (None: the run's --seed)."""
    if text.strip() == "seed":
        return None
    try:
        return seed_type(text)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{exc}, or 'seed' (split with --seed)") from None


@accepts_renamed
@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (stored in ``train.json`` and checked on ``--resume``).
    ``TrainConfig(command=...)``, the old name of ``command_mode``, still works (deprecated).

    Each field is a setting defined once: its metadata (:func:`~ocdrive_agents.cli.flag`) holds
    its doc, which is the help of its flag, and the flag itself, from which ``python -m
    ocdrive_agents.train`` makes its argument (:func:`add_config_arguments`); a lever's flag
    defaults to the recipe's value (:func:`levers_of`). ``target`` and ``bins`` have no flag
    (the offline study sets them). The fields are in the order ``--help`` lists their flags."""

    model: str = field(default="sparse", metadata=flag(
        "--model", required=True, help=f"policy to train: one of {', '.join(MODEL_NAMES)}"))
    boxes: str = field(default="gt", metadata=flag(
        "--boxes", choices=BOX_STREAMS, help="box stream the object models see"))
    epochs: int = field(default=3, metadata=flag("--epochs", type=positive_int, help="passes over the training frames"))
    lr: float = field(default=1e-3, metadata=flag(
        "--lr", type=number(0.0, math.inf, "a learning rate", low_open=True), help="Adam learning rate"))
    weight_decay: float = field(default=1e-4, metadata=flag(
        "--weight-decay", type=number(0.0, math.inf, "a weight decay"), help="Adam weight decay"))
    batch_size: int = field(default=128, metadata=flag("--batch-size", type=positive_int, help="frames per step"))
    data_fraction: float = field(default=1.0, metadata=flag(
        "--data-fraction", type=fraction, help="fraction of the training episodes to use, in (0, 1]"))
    val_fraction: float = field(default=0.1, metadata=flag(
        "--val-fraction", type=number(0.0, 1.0, "a fraction"),
        help="fraction of the episodes held out for validation, in [0, 1)"))
    k: int = field(default=5, metadata=flag("--k", type=positive_int, help="objects kept by the sparse heads"))
    target: str = field(default="action", metadata=no_flag(
        "what the run learns: action (the expert's action, 9 classes) or future (its future speeds, 900 joint bins)"))
    bins: tuple[float, float] | None = field(default=None, metadata=no_flag(
        "the future target's speed bins (v_max, w_max); None for the action target"))
    # the levers of a policy that drives (all off: the paper's recipe; see RECIPES)
    command_mode: str = field(default="none", metadata=flag(
        "--command-mode", "--command", lever=True, choices=COMMAND_MODES, action=_RenamedFlag,
        help="how the route command enters: none, branch (one action head per command) or input "
             "(a one-hot into the final layer); --command is its old name (deprecated)"))
    use_speed: bool = field(default=False, metadata=flag(
        "--use-speed", lever=True, action=argparse.BooleanOptionalAction, help="feed the ego speed to the final layer"))
    speed_loss: float = field(default=0.0, metadata=flag(
        "--speed-loss", lever=True, type=number(0.0, 1e6, "a loss weight"),
        help="weight of the auxiliary speed-prediction loss (0: no speed head)"))
    soft_lateral: bool = field(default=False, metadata=flag(
        "--soft-lateral", lever=True, action=argparse.BooleanOptionalAction,
        help="soft lateral labels: the distribution whose expected curvature is the expert's steering"))
    lateral: str = field(default="argmax", metadata=flag(
        "--lateral", lever=True, choices=LATERAL_MODES,
        help="how the model is executed: argmax (the paper), expected (steer the expected curvature) or "
             "hybrid (a most probable turn steers its corner, else the expected curvature)"))
    corner_accel: float = field(default=0.0, metadata=flag(
        "--corner-accel", lever=True, type=number(0.0, 100.0, "m/s^2"),
        help="a full turn is the curvature min(1/5.5 m, A / speed^2) (soft labels and execution); "
             "0: the PID's fixed 5.5 m corner"))
    layout: tuple[int, int] = field(default=(0, 0), metadata=flag(
        "--layout", lever=True, type=_grid, metavar="RxC",
        help="grid of F's cells appended to G (e.g. 3x5), 0x0 for none"))
    wait_weight: float = field(default=1.0, metadata=flag(
        "--wait-weight", lever=True, type=number(0.0, 1e6, "a loss weight"),
        help="loss weight of waiting frames (the ego standing, labelled stop; 1: as any frame)"))
    turn_weight: float = field(default=1.0, metadata=flag(
        "--turn-weight", lever=True, type=number(0.0, 1e6, "a loss weight"),
        help="loss weight of frames labelled left or right (1: as any frame)"))
    keyframe_repeat: int = field(default=1, metadata=flag(
        "--keyframe-repeat", lever=True, type=bounded_int(1, 1000), metavar="N",
        help="each key frame (within half a second of a change between the expert's stop and go labels: "
             "setting off from a stop line, stopping) is seen N times per epoch (1: as any frame)"))
    backbone_init: str = field(default="scratch", metadata=flag(
        "--backbone-init", lever=True, choices=BACKBONE_INITS, shown_default="the recipe's, scratch",
        help="how the backbone starts: scratch (a fresh initialisation) or pretrained (the package's "
             "backbone pretrained on the world's per-pixel classes, the same weights for every model; "
             "docs/pretraining.md)"))
    keep_flagged: bool = field(default=False, metadata=flag(
        "--keep-flagged", action="store_true", shown_default="dropped",
        help="train on the frames under injected noise and the 7 after it too"))
    seed: int = field(default=0, metadata=flag("--seed", type=seed_type, help="seed of the weights and the batch order"))
    split_seed: int | None = field(default=0, metadata=flag(
        "--split-seed", type=_split_seed, metavar="N|seed", none="seed",
        help="seed of the validation split and the --data-fraction subset, the same for every --seed so "
             "that training seeds differ only in the weights and the batches; 'seed': the --seed "
             "(how runs before this flag split)"))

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


LEVERS: tuple[str, ...] = tuple(name for name, spec in flags_of(TrainConfig).items() if spec.lever)
"""The :class:`TrainConfig` fields that are levers (a recipe sets them; a flag given overrides it)."""


def add_recipe_arguments(ap: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """The ``recipe`` group with ``--recipe`` (its levers' flags are added by :func:`add_config_arguments`)."""
    g = ap.add_argument_group("recipe", "what the policy reads and how it is trained (default: the paper's)")
    g.add_argument("--recipe", choices=tuple(RECIPES), default="paper",
                   help="paper: the paper's recipe; drive: every lever below on (but the backbone's start); "
                        "drive-pretrained: drive from the pretrained backbone (default: paper)")
    return g


def add_config_arguments(ap: argparse.ArgumentParser, exclude: tuple[str, ...] = ()) -> None:
    """The flag of every :class:`TrainConfig` setting but those of ``exclude``, made from its
    field, in field order: the plain settings in ``ap`` with the field's default, ``--recipe``
    and each lever (default None: the recipe's value) in the ``recipe`` group."""
    group = None
    for name, spec in flags_of(TrainConfig).items():
        if name in exclude:
            continue
        if spec.lever and group is None:
            group = add_recipe_arguments(ap)
        add_flag(group if spec.lever else ap, spec)


def add_lever_arguments(ap: argparse.ArgumentParser) -> None:
    """``--recipe`` and the flag of each lever (a flag given overrides the recipe's value), for a
    command that trains by a recipe but takes no other :class:`TrainConfig` flag."""
    group = add_recipe_arguments(ap)
    for name, spec in flags_of(TrainConfig).items():
        if spec.lever:
            add_flag(group, spec)


def levers_of(args: argparse.Namespace) -> dict:
    """The :class:`TrainConfig` levers of parsed arguments: the recipe's, with each flag given on top."""
    levers = recipe(args.recipe)
    for name in LEVERS:
        if getattr(args, name) is not None:
            levers[name] = getattr(args, name)
    return levers


def config_of(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed arguments (:func:`add_config_arguments`): each plain
    setting's flag, and the levers of :func:`levers_of`; :class:`TrainError` for a bad value."""
    return TrainConfig(**settings_of(args, TrainConfig), **levers_of(args))


__all__ = ["TARGETS", "TrainError", "TrainConfig", "RECIPES", "LEGACY", "LEVERS", "with_legacy", "recipe",
           "add_config_arguments", "add_recipe_arguments", "add_lever_arguments", "levers_of", "config_of"]
