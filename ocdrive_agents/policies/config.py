"""What builds one policy (:class:`ModelConfig`, saved as JSON beside its weights) and the
errors of the policy family."""

from __future__ import annotations

import dataclasses
import functools
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from ocdrive_env.control import LATERAL_MODES
from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import COMMANDS, IMAGE_SIZE

from ocdrive_agents.cli import check_image_size, check_whole
from ocdrive_agents.names import MODEL_NAMES, OBJECT_MODELS

SPEED_SCALE_MPS = 10.0
"""The ego speed (m/s) is divided by this before it enters the final layer (``use_speed=True``)."""


COMMAND_MODES: tuple[str, ...] = ("none", "branch", "input")
"""How a model takes the route command (``ModelConfig.command_mode``): ``none`` (the paper: it does not),
``branch`` (one action head per command, the command picks one: conditional imitation learning's
branched network, Codevilla et al. 2018) or ``input`` (a one-hot of the command appended to the
final layer's input)."""
N_COMMANDS = len(COMMANDS)


class ModelError(OCDriveError):
    """A bad model configuration or input: the message names the value and what is accepted."""


class ExportError(ModelError):
    """An export that cannot be written: a format this install cannot make, or a file that does
    not reproduce the policy."""


class CheckpointError(ModelError):
    """A checkpoint directory that cannot be loaded: missing, corrupt, or holding another model."""


RENAMED: dict[str, str] = {"command": "command_mode"}
"""Config fields renamed since: old name -> new name. A recorded dict (a checkpoint's ``config.json``,
a ``train.json``, an exported file's metadata) with the old key reads as the new one
(:func:`renamed_keys`); the old Python keyword still works, with a :class:`DeprecationWarning`
(:func:`accepts_renamed`). ``command`` meant the command *mode*, which the route command (the
observation's ``command``) and the shell command line recorded in manifests did not."""


def renamed_keys(data: Mapping[str, Any], warn: bool = False, stacklevel: int = 3) -> dict[str, Any]:
    """``data`` with each old key of :data:`RENAMED` under its new name (a dict given both is an
    error: :class:`ModelError`); ``warn``: a :class:`DeprecationWarning` per old key (a caller's
    keyword, not a file read)."""
    out = dict(data)
    for old, new in RENAMED.items():
        if old not in out:
            continue
        if new in out:
            raise ModelError(f"{old!r} is the old name of {new!r}; give {new!r} alone")
        if warn:
            warnings.warn(f"{old}= is deprecated: it is {new}= now", DeprecationWarning, stacklevel=stacklevel)
        out[new] = out.pop(old)
    return out


def accepts_renamed(cls: type) -> type:
    """A dataclass whose ``__init__`` also takes the old keywords of :data:`RENAMED`, and whose
    old attribute names still read (both deprecated, with a :class:`DeprecationWarning`); the
    fields and the generated ``__init__`` are untouched."""
    init: Callable[..., None] = cls.__init__

    @functools.wraps(init)
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if not RENAMED.keys().isdisjoint(kwargs):
            try:
                kwargs = renamed_keys(kwargs, warn=True)
            except ModelError as exc:
                raise TypeError(f"{cls.__name__}(): {exc}") from None
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    for old, new in RENAMED.items():
        setattr(cls, old, property(_old_attribute(old, new), doc=f"deprecated: the old name of ``{new}``"))
    return cls


def _old_attribute(old: str, new: str) -> Callable[[Any], Any]:
    def get(self: Any) -> Any:
        warnings.warn(f".{old} is deprecated: it is .{new} now", DeprecationWarning, stacklevel=2)
        return getattr(self, new)

    return get


@accepts_renamed
@dataclass(frozen=True)
class ModelConfig:
    """Everything that builds one policy; saved as JSON next to its weights.

    The defaults are the paper's head sizes (k = 5, 9 actions) on the small CPU backbone.
    """

    name: str
    """which head: one of :data:`~ocdrive_agents.names.MODEL_NAMES`"""
    k: int = 5
    """objects kept by the sparse heads (``sparse``, ``sparse_concat``, ``heuristic``)"""
    image_size: tuple[int, int] = IMAGE_SIZE
    """(height, width) of the images the model is trained on, in pixels (recorded for users and
    the benchmark; the network is fully convolutional and runs on other sizes too)"""
    backbone: str = "small"
    """``"small"`` (a CNN trained from scratch) or ``"timm:<model name>"``"""
    backbone_weights: str | None = None
    """timm backbones only: a local ``.safetensors`` / ``.pth`` file of pretrained weights"""
    channels: tuple[int, ...] = (16, 32, 48)
    """small backbone: output channels of its convolutions (stride 4, stride 8, then stride-8 layers)"""
    roi_size: int = 4
    """RoIAlign output grid side r: each box is sampled at r x r points of the feature map"""
    roi_sampling_ratio: int = 1
    """RoIAlign sample points per bin side (fixed, so the cost does not grow with box size; a bin
    of a typical box is under one feature-map cell, so 1 loses little)"""
    feature_dim: int = 64
    """D, the size of an object's feature vector f_i"""
    n_actions: int = 9
    """action logits (the env's Discrete(9))"""
    offline_bins: int = 0
    """if > 0, a second head of ``offline_bins ** 2`` classes (30 -> 900 joint speed bins)"""
    use_speed: bool = False
    """append the ego speed (m/s, divided by :data:`SPEED_SCALE_MPS`) to the final layer's input"""
    dropout: float = 0.0
    """dropout probability on the final layer's input (training only)"""
    topk_renormalize: bool = False
    """``sparse`` only: renormalise the softmax over the kept k (the paper does not; see
    :mod:`ocdrive_agents.policies.heads`)"""
    selector_hidden: int = 0
    """0: the selector (and the pixel attention scorer) is linear, as in the paper; > 0: an MLP with this many hidden units"""
    command_mode: str = "none"
    """how the route command enters (:data:`COMMAND_MODES`): ``none``, ``branch`` or ``input``
    (was ``command``: a recorded config with that key reads as this, :data:`RENAMED`)"""
    speed_head: bool = False
    """a second output predicting the ego speed from the image features alone (the speed input is
    not part of them): an auxiliary task against the inertia trap (Codevilla et al. 2019)"""
    layout: tuple[int, int] = (0, 0)
    """(rows, columns) of a grid of average-pooled cells of F, flattened and projected to
    ``layout_dim`` features appended to the final layer's input: where things are, which ``G``
    averages away; (0, 0): none (the paper)"""
    layout_dim: int = 64
    """size of the layout features (with ``layout``)"""
    corner_accel: float = 0.0
    """m/s^2: > 0 makes a full left or right the curvature ``min(1 / 5.5 m, corner_accel / v^2)``
    at the ego speed v (:func:`~ocdrive_env.control.corner_curvature`; what the soft labels were
    made with); 0: the PID's fixed 5.5 m corner (the paper)"""
    lateral: str = "argmax"
    """how a driver executes the output (:data:`~ocdrive_env.control.LATERAL_MODES`); recorded with the model because it is
    what its training labels were made for"""
    drop_top: int = 0
    """object models only, execution only (it changes neither training nor the network): > 0 makes
    a driver run the model once, mask out the ``drop_top`` real boxes of highest weight and act on
    a second run over the rest (:class:`~ocdrive_agents.drivers.PolicyDriver`): the closed-loop
    test of what the selector selects; 0: the model as trained"""

    def __post_init__(self) -> None:
        if self.name not in MODEL_NAMES:
            raise ModelError(f"unknown model {self.name!r}; choose one of {', '.join(MODEL_NAMES)}")
        self._whole("k", 1, 32)
        self._set("image_size", _image_size(self.image_size))
        self._check_backbone()
        self._set("channels", _channels(self.channels))
        for name, low, high in (("roi_size", 1, 16), ("roi_sampling_ratio", 1, 8), ("feature_dim", 1, 4096),
                                ("n_actions", 1, 4096), ("offline_bins", 0, 256), ("selector_hidden", 0, 4096)):
            self._whole(name, low, high)
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise ModelError(f"dropout={self.dropout!r} must be a probability in [0, 1)")
        self._check_levers()
        for flag in ("use_speed", "topk_renormalize", "speed_head"):
            if not isinstance(getattr(self, flag), bool):
                raise ModelError(f"{flag}={getattr(self, flag)!r} must be true or false")

    def _check_levers(self) -> None:
        if self.command_mode not in COMMAND_MODES:
            raise ModelError(f"command_mode={self.command_mode!r} is not valid; choose one of {', '.join(COMMAND_MODES)}")
        if self.lateral not in LATERAL_MODES:
            raise ModelError(f"lateral={self.lateral!r} is not valid; choose one of {', '.join(LATERAL_MODES)}")
        try:
            rows, cols = (int(v) for v in self.layout)
        except (TypeError, ValueError):
            rows = cols = -1
        if not (rows == cols == 0 or (1 <= rows <= 16 and 1 <= cols <= 16)):
            raise ModelError(f"layout={self.layout!r} must be (rows, columns), each 1..16, or (0, 0) for none")
        self._set("layout", (rows, cols))
        self._whole("layout_dim", 1, 4096)
        self._whole("drop_top", 0, 32)
        if self.drop_top and self.name not in OBJECT_MODELS:
            raise ModelError(f"drop_top={self.drop_top} drops boxes, which model {self.name!r} does not read; it "
                             f"takes an object model ({', '.join(OBJECT_MODELS)}) or drop_top=0")
        if not (isinstance(self.corner_accel, (int, float)) and 0.0 <= self.corner_accel <= 100.0):
            raise ModelError(f"corner_accel={self.corner_accel!r} must be a number of m/s^2 in [0, 100]")
        self._set("corner_accel", float(self.corner_accel))

    @property
    def reads_boxes(self) -> bool:
        """Whether the model reads the boxes (the object models); the others see only pixels, so
        what they do does not depend on the box stream."""
        return self.name in OBJECT_MODELS

    @property
    def uses_command(self) -> bool:
        """Whether the model reads the route command."""
        return self.command_mode != "none"

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # a frozen dataclass: the validated form of a field

    def _whole(self, name: str, low: int, high: int) -> None:
        self._set(name, check_whole(name, getattr(self, name), low, high, error=ModelError))

    def _check_backbone(self) -> None:
        if not isinstance(self.backbone, str) or not (self.backbone == "small" or
                                                      (self.backbone.startswith("timm:") and len(self.backbone) > 5)):
            raise ModelError(f"backbone={self.backbone!r} must be 'small' or 'timm:<model name>'")
        if self.backbone_weights is not None:
            if self.backbone == "small":
                raise ModelError("backbone_weights is for timm backbones only; the small backbone is trained from scratch")
            self._set("backbone_weights", str(self.backbone_weights))

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with ``changes`` applied (validated like a new config; an old field name of
        :data:`RENAMED` works, with a :class:`DeprecationWarning`)."""
        changes = renamed_keys(changes, warn=True)
        check_fields(changes, "ModelConfig")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelConfig":
        """The inverse of :meth:`to_dict`; unknown keys are an error, not silently ignored. A dict
        recorded before a field was renamed (``command`` for ``command_mode``, :data:`RENAMED`)
        reads as the new name."""
        if not isinstance(data, Mapping):
            raise ModelError(f"a model config must be a JSON object, got {type(data).__name__}")
        if "name" not in data:
            raise ModelError("a model config must name its model ('name')")
        data = renamed_keys(data)
        check_fields(data, "ModelConfig")
        return cls(**data)


def _image_size(value: Any) -> tuple[int, int]:
    return check_image_size("image_size", value, ModelError)


def _channels(value: Any) -> tuple[int, ...]:
    try:
        channels = tuple(int(c) for c in value)
    except (TypeError, ValueError):
        channels = ()
    if len(channels) < 2 or not all(1 <= c <= 1024 for c in channels):
        raise ModelError(f"channels={value!r} must list at least 2 widths, each 1..1024")
    return channels


def check_fields(data: Mapping[str, Any], what: str) -> None:
    """Raise :class:`ModelError` if ``data`` has keys that are not :class:`ModelConfig` fields
    (or their old names, :data:`RENAMED`, which its ``__init__`` still takes)."""
    known = {f.name for f in dataclasses.fields(ModelConfig)} | set(RENAMED)
    unknown = sorted(set(data) - known)
    if unknown:
        raise ModelError(f"unknown {what} field(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")


__all__ = ["ModelConfig", "ModelError", "ExportError", "CheckpointError", "SPEED_SCALE_MPS", "COMMAND_MODES", "LATERAL_MODES",
           "N_COMMANDS", "RENAMED", "renamed_keys", "accepts_renamed", "check_fields"]
