"""One policy of the family: backbone, head and final layer (:class:`OCDrivePolicy`), and
:func:`build_model`.

For every head (:mod:`ocdrive_agents.policies.heads`) a final linear layer maps ``x`` to the action
logits, where ``x`` is the head's part and ``G`` and, as the model's config asks:

* ``layout``: a coarse grid of F's cells (average-pooled, flattened, projected: where the lane and
  the objects are, which ``G`` averages away);
* the ego speed (``use_speed``);
* a one-hot of the route command (``command_mode="input"``).

With ``command_mode="branch"`` the final layer has one set of action logits per route command and the
command picks the set (conditional imitation learning's branches). ``speed_head`` adds an output
that predicts the ego speed from the image features alone (head, ``G``, layout; never the speed
input), an auxiliary task. An optional second linear layer maps ``x`` to ``offline_bins ** 2``
classes for the offline future-speed task. Every lever is off by default: the paper's policy.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ocdrive_agents.policies.backbones import build_backbone
from ocdrive_agents.policies.config import N_COMMANDS, SPEED_SCALE_MPS, ModelConfig, ModelError, check_fields
from ocdrive_agents.policies.heads import Head, HeadOutput, build_head


class PolicyOutput(NamedTuple):
    """What a policy returns: the logits and what it attended to.

    ``weights`` are the selector's softmax weights w̄ over each frame's real boxes (for ``sparse``
    the weights of all boxes, kept or not, as in Algorithm 1; for ``heuristic`` ``1 / n_kept`` on
    the kept boxes), zero on padding; ``kept`` marks the boxes a top-k head used; ``attention``
    is the pixel attention map (sums to 1 over the ``h x w`` cells of each frame).
    """

    logits: torch.Tensor                    #: [B, n_actions]
    offline_logits: torch.Tensor | None     #: [B, offline_bins ** 2], or None
    weights: torch.Tensor | None            #: [B, K] (object heads), or None
    kept: torch.Tensor | None               #: [B, K] bool (sparse, sparse_concat, heuristic), or None
    attention: torch.Tensor | None          #: [B, h, w] (pixel_attention), or None
    features: torch.Tensor                  #: [B, feature_size], the final layer's input
    speed: torch.Tensor | None = None       #: [B] predicted ego speed in m/s (``speed_head``), or None


def require(ok: torch.Tensor, message: str, got: Callable[[], str] | None = None) -> None:
    """:class:`ModelError` ``message`` unless the one-element bool tensor ``ok`` is true: a check of
    an input's *values* (finite boxes, the command's range).

    Traced by ``torch.export`` (or compiled) the check is an operator of the graph
    (``aten._assert_async.msg``, a ``RuntimeError`` with ``message`` when the program runs), so an
    exported program refuses what the policy refuses. ``torch.jit.trace`` cannot record one (it
    drops an operator whose result nothing reads): the TorchScript export checks its inputs in a
    scripted wrapper instead (:class:`~ocdrive_agents.policies.export.TorchScriptInputCheck`).
    ``got()``, called only for a refused input in eager mode, says what was wrong (``"got 7"``).
    """
    if torch.compiler.is_compiling():
        torch._assert_async(ok, message)
    elif not torch.jit.is_tracing() and not bool(ok):
        raise ModelError(f"{message}; {got()}" if got is not None else message)


class OCDrivePolicy(nn.Module):
    """One of the six policies of :data:`~ocdrive_agents.names.MODEL_NAMES` (built by :func:`build_model`).

    Call it as ``model(image, boxes, box_mask, speed=None, command=None) -> PolicyOutput``:

    * ``image``: ``Tensor[B, H, W, 3]`` uint8 0..255 (the env's observation; a float tensor in
      this layout is read as 0..255 too) **or** ``Tensor[B, 3, H, W]`` float in [0, 1] (what
      Stable-Baselines3 hands a features extractor after ``VecTransposeImage`` and its /255).
      A uint8 ``[B, 3, H, W]`` is read as 0..255.
    * ``boxes``: ``Tensor[B, K, 4]`` xyxy in input pixels (any K, 0 included); ``None`` = no boxes.
      A real box must be finite (NaN or inf is refused; padding rows may hold anything).
    * ``box_mask``: ``Tensor[B, K]`` of any int, float or bool dtype; nonzero marks a real box.
    * ``speed``: ``Tensor[B]`` or ``Tensor[B, 1]`` ego speed in m/s (required iff ``use_speed``).
    * ``command``: ``Tensor[B]`` or ``Tensor[B, 1]`` route command 0..3 (the env's ``command``
      observation, any number dtype; required iff the config's ``command_mode`` is not ``none``); any
      other value is refused, never clipped onto a command.

    A bad input raises :class:`~ocdrive_agents.policies.config.ModelError`; traced by
    ``torch.export`` the value checks stay in the graph (:func:`require`).

    Its modules: ``backbone``, the head's layers (``roi_proj``, ``selector``, ``attention``, as
    the head has them; :attr:`head` is the head itself), ``layout_proj`` (None without
    ``layout``), ``dropout``, ``action_head`` (``n_actions`` outputs, ``N_COMMANDS * n_actions``
    with branches), ``offline_head`` and ``speed_out`` (None without ``offline_bins`` /
    ``speed_head``).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config)
        self.stride = self.backbone.stride
        C = self.backbone.out_channels
        self.head = build_head(config, C, self.stride)
        for name, layer in self.head.layers().items():
            self.add_module(name, layer)      # the weights' names in every checkpoint
        rows, cols = config.layout
        self.layout_proj = (nn.Sequential(nn.Linear(C * rows * cols, config.layout_dim), nn.ReLU())
                            if rows else None)
        self.perception_size = self.head.out_dim + C + (config.layout_dim if rows else 0)
        self.feature_size = (self.perception_size + int(config.use_speed)
                             + (N_COMMANDS if config.command_mode == "input" else 0))
        self.branches = N_COMMANDS if config.command_mode == "branch" else 1
        self.dropout = nn.Dropout(config.dropout) if config.dropout > 0 else nn.Identity()
        self.action_head = nn.Linear(self.feature_size, config.n_actions * self.branches)
        self.offline_head = (nn.Linear(self.feature_size, config.offline_bins ** 2)
                             if config.offline_bins > 0 else None)
        self.speed_out = nn.Linear(self.perception_size, 1) if config.speed_head else None

    @property
    def name(self) -> str:
        return self.config.name

    # -- inputs --------------------------------------------------------------------------------

    def normalize_image(self, image: torch.Tensor) -> torch.Tensor:
        """Any accepted image layout -> the backbone's input: ``Tensor[B, 3, H, W]`` float,
        ``(pixel / 255 - mean) / std`` per channel, channels-last in memory.

        Layouts: ``[B, H, W, 3]`` (uint8, or float 0..255) or ``[B, 3, H, W]`` (float in [0, 1],
        or uint8 0..255). One copy for the dtype and layout, then the scaling in place.
        """
        if not isinstance(image, torch.Tensor) or image.dim() != 4:
            shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
            raise ModelError(f"image must be a Tensor[B, H, W, 3] or [B, 3, H, W], got {shape}")
        channels_first = image.shape[1] == 3 and image.shape[-1] != 3
        if not channels_first and image.shape[-1] != 3:
            raise ModelError(f"image must have 3 colour channels, first or last; got shape {tuple(image.shape)}")
        if channels_first:
            x, scale = image, (1.0 if image.is_floating_point() else 1.0 / 255.0)
        else:
            x, scale = image.permute(0, 3, 1, 2), 1.0 / 255.0  # a view: NHWC memory is channels-last
        # a fresh channels-last float copy (never the caller's tensor), then normalised in place
        x = x.to(dtype=self.action_head.weight.dtype, memory_format=torch.channels_last, copy=True)
        mean, std = self.backbone.pixel_mean, self.backbone.pixel_std
        if len(set(mean)) == 1 and len(set(std)) == 1:  # scalar ops: ~3x faster than a [1, 3, 1, 1] broadcast
            return x.mul_(scale / std[0]).sub_(mean[0] / std[0])
        m = x.new_tensor(mean).view(1, 3, 1, 1)
        sd = x.new_tensor(std).view(1, 3, 1, 1)
        return x.mul_(scale).sub_(m).div_(sd)

    def _prepare_boxes(self, boxes: torch.Tensor | None, box_mask: torch.Tensor | None,
                       batch: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(boxes [B, K, 4] float32, mask [B, K] bool)`` on ``device``; ``K = 0`` for no boxes."""
        if boxes is None:
            return torch.zeros(batch, 0, 4, device=device), torch.zeros(batch, 0, dtype=torch.bool, device=device)
        if boxes.dim() != 3 or boxes.shape[0] != batch or boxes.shape[2] != 4:
            raise ModelError(f"boxes must be a Tensor[B={batch}, K, 4] (xyxy pixels), got {tuple(boxes.shape)}")
        if box_mask is None:
            raise ModelError("box_mask is required with boxes (Tensor[B, K], nonzero = a real box)")
        if tuple(box_mask.shape) != tuple(boxes.shape[:2]):
            raise ModelError(f"box_mask must be a Tensor[B, K] = {tuple(boxes.shape[:2])} like boxes, "
                             f"got {tuple(box_mask.shape)}")
        mask = box_mask if box_mask.dtype == torch.bool else box_mask != 0
        boxes, mask = boxes.to(device=device, dtype=torch.float32), mask.to(device)
        # a NaN box crashes RoIAlign (torchvision's kernel reads outside the feature map)
        finite = torch.isfinite(boxes).all(dim=2) | ~mask
        require(finite.all(), "boxes must be finite where box_mask marks a real box (xyxy pixels)",
                lambda: f"got {boxes[~finite][0].tolist()} in {int((~finite).sum())} real row(s)")
        return boxes, mask

    # -- the forward pass ----------------------------------------------------------------------

    def encode(self, image: torch.Tensor, boxes: torch.Tensor | None = None, box_mask: torch.Tensor | None = None,
               speed: torch.Tensor | None = None, head: Head | None = None,
               command: torch.Tensor | None = None) -> tuple[torch.Tensor, HeadOutput]:
        """The final layer's input ``x [B, feature_size]`` and what the head computed; ``x``'s
        first :attr:`perception_size` columns are the image features (head, ``G``, layout).

        ``head``: a copy of :attr:`head` sharing its layers to run instead (the fixed-shape one of
        :class:`~ocdrive_agents.policies.export.FixedShapePolicy`); default :attr:`head`.
        """
        x = self.normalize_image(image)
        B = x.shape[0]
        boxes, mask = self._prepare_boxes(boxes, box_mask, B, x.device)
        fmap = self.backbone(x)                                            # F [B, C, h, w]
        G = fmap.mean(dim=(2, 3))                                          # [B, C]
        head = (self.head if head is None else head)(fmap, G, boxes, mask, x.shape[2:])
        parts = [head.representation, G]
        if self.layout_proj is not None:                                   # [B, C * rows * cols] -> [B, layout_dim]
            parts.append(self.layout_proj(F.adaptive_avg_pool2d(fmap, self.config.layout).flatten(1)))
        if self.config.use_speed:
            if speed is None:
                raise ModelError(f"model {self.name!r} was built with use_speed=True: pass speed (Tensor[B] in m/s)")
            parts.append(speed.reshape(B, 1).to(G) / SPEED_SCALE_MPS)
        if self.config.command_mode == "input":
            parts.append(F.one_hot(self._command_index(command, B), N_COMMANDS).to(G))
        return torch.cat(parts, dim=1), head

    def _command_index(self, command: torch.Tensor | None, batch: int) -> torch.Tensor:
        """``command`` as ``int64 [B]`` in 0..N_COMMANDS-1; :class:`ModelError` for any other
        value (a whole number outside, a fraction, NaN), which used to be clipped onto command 3."""
        if command is None:
            raise ModelError(f"model {self.name!r} reads the route command (command_mode={self.config.command_mode!r}): "
                             "pass command (Tensor[B], the env's 'command' observation)")
        if command.numel() != batch:
            raise ModelError(f"command must be a Tensor[B={batch}] or [B, 1], got {tuple(command.shape)}")
        if command.dtype == torch.bool:
            raise ModelError("command must be a number tensor of route commands 0..3, got a bool tensor")
        command = command.reshape(batch).to(self.action_head.weight.device)
        idx = command.long()
        ok = (idx >= 0) & (idx < N_COMMANDS)
        if command.is_floating_point():
            ok = ok & (command == idx)                  # 1.5 or NaN is no command
        require(ok.all(), f"command must hold route commands 0..{N_COMMANDS - 1} (the env's 'command' "
                          "observation: 0 follow, 1 left, 2 straight, 3 right)",
                lambda: f"got {sorted(set(command[~ok].tolist()))[:4]}")
        return idx

    def action_logits(self, h: torch.Tensor, command: torch.Tensor | None = None) -> torch.Tensor:
        """The final layer on ``h [B, feature_size]``: ``[B, n_actions]`` (with branches, the
        commanded branch's)."""
        logits = self.action_head(h)
        if self.branches == 1:
            return logits
        B = h.shape[0]
        idx = self._command_index(command, B)
        return logits.view(B, self.branches, self.config.n_actions)[torch.arange(B, device=h.device), idx]

    def features(self, image: torch.Tensor, boxes: torch.Tensor | None = None, box_mask: torch.Tensor | None = None,
                 speed: torch.Tensor | None = None, command: torch.Tensor | None = None) -> torch.Tensor:
        """The final layer's input, ``Tensor[B, feature_size]`` (what an SB3 extractor returns)."""
        return self.encode(image, boxes, box_mask, speed, command=command)[0]

    def forward(self, image: torch.Tensor, boxes: torch.Tensor | None = None, box_mask: torch.Tensor | None = None,
                speed: torch.Tensor | None = None, command: torch.Tensor | None = None) -> PolicyOutput:
        x, head = self.encode(image, boxes, box_mask, speed, command=command)
        h = self.dropout(x)
        speed_pred = (self.speed_out(x[:, :self.perception_size])[:, 0] * SPEED_SCALE_MPS
                      if self.speed_out is not None else None)
        return PolicyOutput(logits=self.action_logits(h, command),
                            offline_logits=self.offline_head(h) if self.offline_head is not None else None,
                            weights=head.weights, kept=head.kept, attention=head.attention, features=x,
                            speed=speed_pred)


def build_model(config_or_name: ModelConfig | str, **overrides: Any) -> OCDrivePolicy:
    """A fresh policy from a :class:`ModelConfig` or a model name, with ``overrides`` applied.

    ``build_model("sparse", k=3)`` is ``OCDrivePolicy(ModelConfig(name="sparse", k=3))``.
    """
    if isinstance(config_or_name, ModelConfig):
        config = config_or_name.replace(**overrides) if overrides else config_or_name
    elif isinstance(config_or_name, str):
        check_fields(overrides, "model option")
        config = ModelConfig(name=config_or_name, **overrides)
    else:
        raise ModelError(f"build_model takes a ModelConfig or a model name, got {type(config_or_name).__name__}")
    return OCDrivePolicy(config)


__all__ = ["PolicyOutput", "OCDrivePolicy", "build_model", "require"]
