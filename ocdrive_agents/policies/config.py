"""What builds one policy (:class:`ModelConfig`, saved as JSON beside its weights) and the
errors of the policy family."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from ocdrive_env.control import LATERAL_MODES
from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import COMMANDS, IMAGE_SIZE

from ocdrive_agents.cli import check_image_size, check_whole
from ocdrive_agents.names import MODEL_NAMES, OBJECT_MODELS

SPEED_SCALE_MPS = 10.0
"""The ego speed (m/s) is divided by this before it enters the final layer (``use_speed=True``)."""


COMMAND_MODES: tuple[str, ...] = ("none", "branch", "input")
"""How a model takes the route command (``ModelConfig.command``): ``none`` (the paper: it does not),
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
    command: str = "none"
    """how the route command enters (:data:`COMMAND_MODES`): ``none``, ``branch`` or ``input``"""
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
        if self.command not in COMMAND_MODES:
            raise ModelError(f"command={self.command!r} is not valid; choose one of {', '.join(COMMAND_MODES)}")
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
        return self.command != "none"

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
        """A copy with ``changes`` applied (validated like a new config)."""
        check_fields(changes, "ModelConfig")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelConfig":
        """The inverse of :meth:`to_dict`; unknown keys are an error, not silently ignored."""
        if not isinstance(data, Mapping):
            raise ModelError(f"a model config must be a JSON object, got {type(data).__name__}")
        if "name" not in data:
            raise ModelError("a model config must name its model ('name')")
        check_fields(data, "ModelConfig")
        return cls(**dict(data))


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
    """Raise :class:`ModelError` if ``data`` has keys that are not :class:`ModelConfig` fields."""
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ModelError(f"unknown {what} field(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")


__all__ = ["ModelConfig", "ModelError", "ExportError", "CheckpointError", "SPEED_SCALE_MPS", "COMMAND_MODES", "LATERAL_MODES",
           "N_COMMANDS", "check_fields"]
