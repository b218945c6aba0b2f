"""The object-centric policy family of Wang et al. (paper section III, Algorithm 1, Figure 3).

Every model here is one :class:`OCDrivePolicy`: the same convolutional backbone, then one of six
*heads* that turn its feature map into the vector a final linear layer maps to the 9 discrete
actions of :mod:`ocdrive_env.control` (and, optionally, to the 900 joint future-speed bins of the
paper's Table I). The heads are chosen by name (:data:`MODEL_NAMES`).

Notation (the paper's)
----------------------
* ``I``: the camera image, ``[B, H, W, 3]`` uint8 in the env; ``F = CNN(I)``: the feature map,
  ``[B, C, h, w]`` with ``h = H / s``, ``w = W / s`` for the backbone stride ``s`` (8 for the
  small backbone: a 12 x 20 map at 96 x 160).
* ``G = GlobalAvgPool(F)``: the global context features, ``[B, C]``.
* ``O = (o_1 ... o_N)``: the frame's boxes (xyxy, input pixels; N <= K = 32, the rest of the K
  rows are padding, marked by ``box_mask``).
* ``f_i = MLP(RoIAlign(F, o_i))``: per-object features, ``[B, K, D]`` (D = ``feature_dim``).
  RoIAlign samples an ``r x r`` grid (``roi_size``) inside each box on the feature map; the box
  is given in input pixels and ``spatial_scale = 1 / s`` maps it onto ``F``; ``aligned=True``
  shifts by half a pixel so that a box's pixel corners land on the right feature-map points.
  (On a CPU the same numbers come from :func:`fast_roi_align`, 3x faster in training than
  torchvision's CPU kernel; on CUDA it is ``torchvision.ops.roi_align`` itself.)
* ``w_i = Selector([f_i, G])``: one scalar score per object (a linear map, as in the paper's
  implementation details); ``w̄ = softmax(w)`` over the frame's *real* boxes only (padding gets
  weight exactly 0).

The heads
---------
``baseline`` (Fig. 3a, object-agnostic)
    ``x = G``. Nothing but the globally pooled image features.
``pixel_attention`` (Fig. 3b, continuous attention, after Kim & Canny 2017)
    A learned score per feature-map cell, ``a = conv1x1(F)``, a softmax over the ``h * w`` cells
    gives the attention map ``α``; the attended features ``Σ_hw α_hw F_hw`` are concatenated
    with G: ``x = [Σ α F, G]``.
``dense`` (Fig. 3c, discrete, dense, sum)
    ``x = [Σ_i w̄_i f_i, G]`` over all real boxes.
``sparse`` (Fig. 3d, discrete, sparse, sum; the paper's best model)
    As ``dense`` but only the top ``k = 5`` objects by ``w̄`` enter the sum:
    ``x = [Σ_{i in top-k} w̄_i f_i, G]``. Following Algorithm 1 literally, the softmax runs over
    *all* real boxes first (line 8), the features are scaled (line 9) and only then are the
    top k kept (line 11): the kept weights are **not renormalised** and sum to at most 1. The
    discarded boxes therefore still enter the output, through the softmax's normaliser (a
    scalar), but never through their features; and the selector keeps learning to push their
    scores down. ``ModelConfig(topk_renormalize=True)`` renormalises the softmax over the kept k
    instead, so that the output depends on the kept boxes alone.
``sparse_concat`` (Fig. 3e, discrete, sparse, concatenation)
    The top-k scaled features ``w̄_i f_i``, concatenated in order of decreasing weight,
    zero-padded to k slots when the frame has fewer boxes: ``x = [w̄_(1) f_(1), ..., w̄_(k) f_(k), G]``.
``heuristic`` (the paper's "heuristic selector")
    As ``sparse``, but the k objects are the k *largest boxes* (by pixel area) instead of the
    top k of a learned selector; there is no selector, and the kept boxes are weighted equally:
    ``x = [mean_{i in k largest} f_i, G]`` (weights ``1 / n_kept``, summing to 1 like a softmax).

For every head a final linear layer maps ``x`` (optionally with the ego speed appended,
``use_speed=True``) to the action logits; an optional second linear layer maps it to
``offline_bins ** 2`` classes for the offline future-speed task. A frame without boxes is valid:
its object representation is zeros (and so is an all-empty batch's). A note on the selector: a
*linear* map of ``[f_i, G]`` adds the same ``G`` term to every box of a frame, which the softmax
cancels; ``selector_hidden > 0`` makes it an MLP, for which ``G`` does matter.

The backbone
------------
``backbone="small"`` (the default) is a plain CNN trained from scratch, sized for a 2-core CPU
(see :class:`SmallBackbone`). ``backbone="timm:<name>"`` builds any ``timm`` model as a feature
extractor (``timm`` is imported only then); pretrained weights come only from a local file
(``backbone_weights``), never from the network.

Checkpoints
-----------
:func:`save_checkpoint` writes a directory with ``model.safetensors`` (the weights) and
``config.json`` (the :class:`ModelConfig` that rebuilds the model, plus the caller's metadata);
:func:`load_checkpoint` reads them back without pickle and fails with one clear
:class:`CheckpointError` line when the directory is incomplete, corrupt, or holds another model.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.ops import roi_align

from ocdrive_env.errors import OCDriveError

MODEL_NAMES = ("baseline", "pixel_attention", "dense", "sparse", "sparse_concat", "heuristic")
#: the heads that read boxes
OBJECT_MODELS = ("dense", "sparse", "sparse_concat", "heuristic")
#: the heads with a learned per-box selector
SELECTOR_MODELS = ("dense", "sparse", "sparse_concat")
#: the heads that keep only the top k boxes
TOPK_MODELS = ("sparse", "sparse_concat", "heuristic")

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CHECKPOINT_FORMAT = "ocdrive-policy"
CHECKPOINT_VERSION = 1

#: the ego speed (m/s) is divided by this before it enters the final layer (``use_speed=True``)
SPEED_SCALE_MPS = 10.0


class ModelError(OCDriveError):
    """A bad model configuration or input: the message names the value and what is accepted."""


class CheckpointError(ModelError):
    """A checkpoint directory that cannot be loaded: missing, corrupt, or holding another model."""


# --------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class ModelConfig:
    """Everything that builds one policy; saved as JSON next to its weights.

    The defaults are the paper's head sizes (k = 5, 9 actions) on the small CPU backbone.
    """

    name: str
    """which head: one of :data:`MODEL_NAMES`"""
    k: int = 5
    """objects kept by the sparse heads (``sparse``, ``sparse_concat``, ``heuristic``)"""
    image_size: tuple[int, int] = (96, 160)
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
    """``sparse`` only: renormalise the softmax over the kept k (the paper does not; see the module doc)"""
    selector_hidden: int = 0
    """0: the selector (and the pixel attention scorer) is linear, as in the paper; > 0: an MLP with this many hidden units"""

    def __post_init__(self) -> None:
        if self.name not in MODEL_NAMES:
            raise ModelError(f"unknown model {self.name!r}; choose one of {', '.join(MODEL_NAMES)}")
        _check_int("k", self.k, 1, 32)
        try:
            size = tuple(int(v) for v in self.image_size)
        except (TypeError, ValueError):
            size = ()
        if len(size) != 2 or not all(16 <= v <= 4096 for v in size):
            raise ModelError(f"image_size={self.image_size!r} must be (height, width), each 16..4096 pixels")
        object.__setattr__(self, "image_size", size)
        if not isinstance(self.backbone, str) or not (self.backbone == "small" or
                                                      (self.backbone.startswith("timm:") and len(self.backbone) > 5)):
            raise ModelError(f"backbone={self.backbone!r} must be 'small' or 'timm:<model name>'")
        if self.backbone_weights is not None:
            if self.backbone == "small":
                raise ModelError("backbone_weights is for timm backbones only; the small backbone is trained from scratch")
            object.__setattr__(self, "backbone_weights", str(self.backbone_weights))
        try:
            channels = tuple(int(c) for c in self.channels)
        except (TypeError, ValueError):
            channels = ()
        if len(channels) < 2 or not all(1 <= c <= 1024 for c in channels):
            raise ModelError(f"channels={self.channels!r} must list at least 2 widths, each 1..1024")
        object.__setattr__(self, "channels", channels)
        _check_int("roi_size", self.roi_size, 1, 16)
        _check_int("roi_sampling_ratio", self.roi_sampling_ratio, 1, 8)
        _check_int("feature_dim", self.feature_dim, 1, 4096)
        _check_int("n_actions", self.n_actions, 1, 4096)
        _check_int("offline_bins", self.offline_bins, 0, 256)
        _check_int("selector_hidden", self.selector_hidden, 0, 4096)
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise ModelError(f"dropout={self.dropout!r} must be a probability in [0, 1)")
        for flag in ("use_speed", "topk_renormalize"):
            if not isinstance(getattr(self, flag), bool):
                raise ModelError(f"{flag}={getattr(self, flag)!r} must be true or false")

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with ``changes`` applied (validated like a new config)."""
        _check_fields(changes, "ModelConfig")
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
        _check_fields(data, "ModelConfig")
        return cls(**dict(data))


def _check_int(name: str, value: Any, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ModelError(f"{name}={value!r} must be an integer in [{low}, {high}]")


def _check_fields(data: Mapping[str, Any], what: str) -> None:
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ModelError(f"unknown {what} field(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")


# --------------------------------------------------------------------------------------------
# output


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


# --------------------------------------------------------------------------------------------
# backbones


class SmallBackbone(nn.Module):
    """A plain CNN for a CPU, trained from scratch; output stride 8.

    With the default ``channels=(16, 32, 48)``:

    ==============================  ===================  ===============
    layer                           output at 96 x 160   receptive field
    ==============================  ===================  ===============
    conv 4x4 / 4, 3 -> 16, ReLU     16 x 24 x 40         4 px
    conv 3x3 / 2, 16 -> 32, ReLU    32 x 12 x 20         12 px
    conv 3x3 / 1, dilation 2, ReLU  48 x 12 x 20 (= F)   44 px
    ==============================  ===================  ===============

    More widths add more stride-8 layers, with dilation 1, 2, 1, ... after it (each adds 16 or 32 px of
    receptive field). The first layer cuts the image into 4 x 4 patches: full-resolution
    activations (a stride-1 or stride-2 first layer) would cost more memory traffic on a CPU
    than the rest of the net. The dilation lets each 12 x 20 cell see about a quarter of the
    image's width, which matters because G is an average of cells. No normalisation layers:
    they cost ~20 % on a CPU and complicate RL fine-tuning (train/eval statistics); Kaiming
    initialisation and Adam train this depth fine. Sizing: on the 2-core development CPU the
    ``sparse`` model trains at about 1150 frames/s (batch 128, forward + backward + Adam),
    ``(16, 32, 64)`` at about 1000 (see :func:`benchmark`).
    """

    stride = 8

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(3, channels[0], 4, stride=4), nn.ReLU(inplace=True),
                                   nn.Conv2d(channels[0], channels[1], 3, stride=2, padding=1), nn.ReLU(inplace=True)]
        for i, (c_in, c_out) in enumerate(zip(channels[1:-1], channels[2:])):
            d = 2 if i % 2 == 0 else 1
            layers += [nn.Conv2d(c_in, c_out, 3, padding=d, dilation=d), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*layers)
        self.out_channels = channels[-1]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # pixels in [0, 1] -> roughly zero-mean, unit-variance (applied by OCDrivePolicy.normalize_image)
        self.pixel_mean = (0.5, 0.5, 0.5)
        self.pixel_std = (0.25, 0.25, 0.25)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``Tensor[B, 3, H, W]``, pixels normalised by ``pixel_mean`` and ``pixel_std`` (see
        :meth:`OCDrivePolicy.normalize_image`) -> ``Tensor[B, C, H/8, W/8]``."""
        return self.net(x)


class TimmBackbone(nn.Module):
    """Any ``timm`` model as a feature-map extractor (``features_only``), weights from a local file.

    The feature map used is the deepest level with stride <= 16 (the shallowest if none is), so
    that RoIAlign still has a few cells per object at 96 x 160; ``stride`` and ``out_channels``
    are read from timm's ``feature_info``. Inputs are normalised with the model's pretrained
    mean and std (ImageNet's by default).
    """

    MAX_STRIDE = 16

    def __init__(self, model_name: str, weights: str | None) -> None:
        super().__init__()
        try:
            import timm
        except ImportError:
            raise ModelError(f"backbone 'timm:{model_name}' needs the timm package, which is not installed "
                             "(pip install timm), or use backbone='small'") from None
        known = timm.is_model(model_name) if hasattr(timm, "is_model") else model_name in timm.list_models()
        if not known:
            raise ModelError(f"timm has no model {model_name!r} (see timm.list_models())")
        kwargs: dict[str, Any] = {"features_only": True, "pretrained": False}
        if weights is not None:
            path = Path(weights)
            if not path.is_file():
                raise ModelError(f"backbone_weights={weights!r} is not a file; give a local weights file "
                                 "(weights are never downloaded)")
            # timm reads a local file when the pretrained config names one; nothing is fetched
            kwargs.update(pretrained=True, pretrained_cfg_overlay={"file": str(path)})
        # a weightless probe tells the levels' strides and widths; then the one level we use
        probe = timm.create_model(model_name, features_only=True, pretrained=False)
        reductions = [int(r) for r in probe.feature_info.reduction()]
        usable = [i for i, r in enumerate(reductions) if r <= self.MAX_STRIDE]
        level = usable[-1] if usable else 0
        self.stride = reductions[level]
        self.out_channels = int(probe.feature_info.channels()[level])
        cfg = getattr(probe, "pretrained_cfg", None) or {}
        del probe
        self.net = timm.create_model(model_name, out_indices=(level,), **kwargs)
        self.pixel_mean = tuple(float(v) for v in cfg.get("mean", (0.485, 0.456, 0.406)))
        self.pixel_std = tuple(float(v) for v in cfg.get("std", (0.229, 0.224, 0.225)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: normalised by ``pixel_mean`` and ``pixel_std`` -> the chosen feature map ``[B, C, h, w]``."""
        return self.net(x)[-1]


def build_backbone(config: ModelConfig) -> nn.Module:
    """The backbone a config names; it has ``out_channels`` and ``stride`` attributes."""
    if config.backbone == "small":
        return SmallBackbone(config.channels)
    return TimmBackbone(config.backbone[len("timm:"):], config.backbone_weights)


# --------------------------------------------------------------------------------------------
# building blocks


def masked_softmax(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax of ``scores [B, K]`` over the entries where ``mask [B, K]`` (bool) is true.

    Masked entries get weight exactly 0 and no gradient; a row with no true entry gives all
    zeros (not NaN): it is filled with one finite value, whose uniform softmax the mask zeroes.
    """
    filled = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    return torch.softmax(filled, dim=-1) * mask


def box_areas(boxes: torch.Tensor) -> torch.Tensor:
    """``boxes [..., 4]`` xyxy -> areas ``[...]`` in square pixels (0 for degenerate boxes)."""
    return (boxes[..., 2] - boxes[..., 0]).clamp(min=0) * (boxes[..., 3] - boxes[..., 1]).clamp(min=0)


def top_k_mask(ranking: torch.Tensor, mask: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The k best real boxes of each frame by ``ranking [B, K]`` (larger is better).

    Returns ``order [B, k']`` (box indices, best first; k' = min(k, K)), ``valid [B, k']`` (the
    slot holds a real box; false for frames with fewer than k boxes) and ``kept [B, K]`` bool.
    """
    k_eff = min(k, ranking.shape[1])
    ranked = ranking.masked_fill(~mask, float("-inf"))
    order = torch.topk(ranked, k_eff, dim=1, sorted=True).indices
    valid = mask.gather(1, order)
    kept = torch.zeros_like(mask).scatter(1, order, valid)
    return order, valid, kept


def _roi_axis(lo: torch.Tensor, hi: torch.Tensor, size: int, bins: int, samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """RoIAlign's sample points along one axis of ``N`` regions, as torchvision computes them.

    ``lo``, ``hi``: ``Tensor[N]``, the region's ends in feature-map cells (already shifted by the
    half pixel of ``aligned=True``). Returns the two neighbouring cell indices and their
    bilinear weights, ``Tensor[N, bins, samples, 2]`` each (weight 0 for a point more than one
    cell outside the map, clamped onto the border cell otherwise, exactly as torchvision's
    ``bilinear_interpolate``).
    """
    step = (hi - lo) / bins
    t = (torch.arange(bins, dtype=lo.dtype, device=lo.device)[:, None]
         + (torch.arange(samples, dtype=lo.dtype, device=lo.device)[None, :] + 0.5) / samples)  # [bins, samples]
    p = lo[:, None, None] + t * step[:, None, None]
    inside = (p >= -1.0) & (p <= size)
    p = p.clamp(min=0.0)
    low = p.floor()
    edge = low >= size - 1
    low = torch.where(edge, torch.full_like(low, size - 1), low)
    p = torch.where(edge, low, p)
    high = torch.where(edge, low, low + 1)
    frac = p - low
    weight = torch.stack([1.0 - frac, frac], dim=-1) * inside[..., None]
    return torch.stack([low, high], dim=-1).long(), weight


def fast_roi_align(fmap: torch.Tensor, rois: torch.Tensor, output_size: int, spatial_scale: float,
                   sampling_ratio: int) -> torch.Tensor:
    """``torchvision.ops.roi_align(fmap, rois, output_size, spatial_scale, sampling_ratio, aligned=True)``,
    fast on a CPU in both directions.

    * ``fmap``: ``Tensor[B, C, h, w]``; ``rois``: ``Tensor[N, 5]`` rows ``(batch index, x1, y1,
      x2, y2)`` in input pixels; ``spatial_scale`` = feature-map size / input size (1 / stride).
    * Returns ``Tensor[N, C, output_size, output_size]``, the same numbers as torchvision's op
      (tests check forward and gradient to 1e-5).

    On CUDA this *is* ``torchvision.ops.roi_align``. On a CPU torchvision's backward is a serial
    loop that recomputes the bilinear weights for every channel: at batch 128 with ~16 boxes
    per frame (64 channels, 4 x 4 bins) forward + backward took 104 ms of one core with
    ``sampling_ratio=1`` and 203 ms with 2, more than the whole backbone. RoIAlign is linear in
    ``fmap``, so here it is one sparse matrix ``M`` (one row per output bin, one column per
    feature-map cell, ``4 * sampling_ratio**2`` bilinear weights a row) times the channels-last
    feature map ``[B*h*w, C]``; the backward is ``M^T`` times the gradient, a sparse product
    too: 30 ms and 72 ms for the same two cases.
    """
    if fmap.is_cuda or sampling_ratio <= 0:
        return roi_align(fmap, rois, output_size=output_size, spatial_scale=spatial_scale,
                         sampling_ratio=sampling_ratio, aligned=True)
    B, C, h, w = fmap.shape
    N, r, s = rois.shape[0], output_size, sampling_ratio
    rois = rois.to(fmap.dtype)
    b = rois[:, 0].long()
    x1, y1, x2, y2 = (rois[:, i] * spatial_scale - 0.5 for i in range(1, 5))
    yi, yw = _roi_axis(y1, y2, h, r, s)                                   # [N, r, s, 2]
    xi, xw = _roi_axis(x1, x2, w, r, s)
    # one entry per (roi, bin y, bin x, sample y, corner y, sample x, corner x)
    col = ((b[:, None, None, None, None, None, None] * h + yi[:, :, None, :, :, None, None]) * w
           + xi[:, None, :, None, None, :, :])
    val = yw[:, :, None, :, :, None, None] * xw[:, None, :, None, None, :, :] * (1.0 / (s * s))
    row = torch.arange(N * r * r, device=fmap.device).view(N, r, r, 1, 1, 1, 1).expand_as(col)
    M = torch.sparse_coo_tensor(torch.stack([row.reshape(-1), col.reshape(-1)]), val.reshape(-1),
                                (N * r * r, B * h * w), check_invariants=False)
    cells = fmap.permute(0, 2, 3, 1).reshape(B * h * w, C)               # a view when channels-last
    out = torch.sparse.mm(M, cells)                                       # [N*r*r, C]
    return out.view(N, r, r, C).permute(0, 3, 1, 2)


def _scorer(in_dim: int, hidden: int) -> nn.Module:
    if hidden == 0:
        return nn.Linear(in_dim, 1)
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))


# --------------------------------------------------------------------------------------------
# the policy


class OCDrivePolicy(nn.Module):
    """One of the six policies of :data:`MODEL_NAMES` (built by :func:`build_model`).

    Call it as ``model(image, boxes, box_mask, speed=None) -> PolicyOutput``:

    * ``image``: ``Tensor[B, H, W, 3]`` uint8 0..255 (the env's observation; a float tensor in
      this layout is read as 0..255 too) **or** ``Tensor[B, 3, H, W]`` float in [0, 1] (what
      Stable-Baselines3 hands a features extractor after ``VecTransposeImage`` and its /255).
      A uint8 ``[B, 3, H, W]`` is read as 0..255.
    * ``boxes``: ``Tensor[B, K, 4]`` xyxy in input pixels (any K, 0 included); ``None`` = no boxes.
    * ``box_mask``: ``Tensor[B, K]`` of any int, float or bool dtype; nonzero marks a real box.
    * ``speed``: ``Tensor[B]`` or ``Tensor[B, 1]`` ego speed in m/s (required iff ``use_speed``).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config)
        C, D, r = self.backbone.out_channels, config.feature_dim, config.roi_size
        self.stride = self.backbone.stride
        name = config.name
        if name in OBJECT_MODELS:
            # f_i = ReLU(Linear(flatten(RoIAlign(F, o_i))))
            self.roi_proj = nn.Linear(C * r * r, D)
        if name in SELECTOR_MODELS:
            self.selector = _scorer(D + C, config.selector_hidden)
        if name == "pixel_attention":
            self.attention = nn.Conv2d(C, 1, 1) if config.selector_hidden == 0 else nn.Sequential(
                nn.Conv2d(C, config.selector_hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(config.selector_hidden, 1, 1))
        object_dim = {"baseline": 0, "pixel_attention": C, "dense": D, "sparse": D,
                      "sparse_concat": config.k * D, "heuristic": D}[name]
        self.feature_size = object_dim + C + int(config.use_speed)
        self.dropout = nn.Dropout(config.dropout) if config.dropout > 0 else nn.Identity()
        self.action_head = nn.Linear(self.feature_size, config.n_actions)
        self.offline_head = (nn.Linear(self.feature_size, config.offline_bins ** 2)
                             if config.offline_bins > 0 else None)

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
        return boxes.to(device=device, dtype=torch.float32), mask.to(device)

    # -- parts ---------------------------------------------------------------------------------

    def box_features(self, fmap: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                     image_hw: tuple[int, int]) -> torch.Tensor:
        """f_i for the boxes where ``mask`` is true: ``Tensor[B, K, D]``, zeros elsewhere.

        Only the real boxes go through RoIAlign (a batch holds ~16 of 32 rows); the empty case
        (no real box at all) is an RoIAlign over zero regions, handled by shape.
        """
        B, K = mask.shape
        H, W = image_hw
        idx = mask.nonzero(as_tuple=True)
        real = boxes[idx]                                               # [N, 4], clipped to the image
        real = torch.minimum(torch.maximum(real, real.new_zeros(4)), real.new_tensor([W, H, W, H]))
        rois = torch.cat([idx[0].to(real.dtype)[:, None], real], dim=1).to(fmap.dtype)
        pooled = fast_roi_align(fmap, rois, self.config.roi_size, 1.0 / self.stride,
                                self.config.roi_sampling_ratio)          # [N, C, r, r]
        f = F.relu(self.roi_proj(pooled.flatten(1)))                     # [N, D]
        out = f.new_zeros(B, K, f.shape[1])
        return out.index_put(idx, f)

    def encode(self, image: torch.Tensor, boxes: torch.Tensor | None = None, box_mask: torch.Tensor | None = None,
               speed: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor | None]]:
        """The final layer's input ``x [B, feature_size]`` and what the head attended to."""
        cfg = self.config
        x = self.normalize_image(image)
        B = x.shape[0]
        boxes, mask = self._prepare_boxes(boxes, box_mask, B, x.device)
        fmap = self.backbone(x)                                            # F [B, C, h, w]
        G = fmap.mean(dim=(2, 3))                                          # [B, C]
        extra: dict[str, torch.Tensor | None] = {"weights": None, "kept": None, "attention": None}
        name = cfg.name
        if name == "baseline":
            parts = [G]
        elif name == "pixel_attention":
            a = self.attention(fmap).flatten(1)                            # [B, h*w]
            alpha = torch.softmax(a, dim=1)
            attended = torch.bmm(fmap.flatten(2), alpha[:, :, None])[:, :, 0]  # Σ α_hw F_hw, [B, C]
            extra["attention"] = alpha.view(B, *fmap.shape[2:])
            parts = [attended, G]
        elif name == "heuristic":
            # rank by area first; only the kept boxes need RoI features
            _, _, kept = top_k_mask(box_areas(boxes), mask, cfg.k)
            f = self.box_features(fmap, boxes, kept, x.shape[2:])
            n_kept = kept.sum(dim=1, keepdim=True).clamp(min=1)
            w = kept.to(f.dtype) / n_kept
            extra.update(weights=w, kept=kept)
            parts = [(w[:, :, None] * f).sum(dim=1), G]
        else:
            f = self.box_features(fmap, boxes, mask, x.shape[2:])          # f_i [B, K, D]
            K = f.shape[1]
            scores = self.selector(torch.cat([f, G[:, None, :].expand(B, K, G.shape[1])], dim=2))[..., 0]
            w = masked_softmax(scores, mask)                               # w̄ [B, K]
            extra["weights"] = w
            if name == "dense":
                parts = [(w[:, :, None] * f).sum(dim=1), G]
            else:
                order, valid, kept = top_k_mask(scores, mask, cfg.k)
                extra["kept"] = kept
                if name == "sparse":
                    wk = masked_softmax(scores, kept) if cfg.topk_renormalize else w * kept
                    parts = [(wk[:, :, None] * f).sum(dim=1), G]
                else:  # sparse_concat: w̄_i f_i of the top k, largest weight first, zero-padded
                    wf = (w[:, :, None] * f).gather(1, order[:, :, None].expand(-1, -1, f.shape[2]))
                    wf = wf * valid[:, :, None]
                    if wf.shape[1] < cfg.k:
                        wf = F.pad(wf, (0, 0, 0, cfg.k - wf.shape[1]))
                    parts = [wf.flatten(1), G]
        if cfg.use_speed:
            if speed is None:
                raise ModelError(f"model {name!r} was built with use_speed=True: pass speed (Tensor[B] in m/s)")
            parts.append(speed.reshape(B, 1).to(G) / SPEED_SCALE_MPS)
        return torch.cat(parts, dim=1), extra

    def features(self, image: torch.Tensor, boxes: torch.Tensor | None = None, box_mask: torch.Tensor | None = None,
                 speed: torch.Tensor | None = None) -> torch.Tensor:
        """The final layer's input, ``Tensor[B, feature_size]`` (what an SB3 extractor returns)."""
        return self.encode(image, boxes, box_mask, speed)[0]

    def forward(self, image: torch.Tensor, boxes: torch.Tensor | None = None, box_mask: torch.Tensor | None = None,
                speed: torch.Tensor | None = None) -> PolicyOutput:
        x, extra = self.encode(image, boxes, box_mask, speed)
        h = self.dropout(x)
        return PolicyOutput(logits=self.action_head(h),
                            offline_logits=self.offline_head(h) if self.offline_head is not None else None,
                            weights=extra["weights"], kept=extra["kept"], attention=extra["attention"], features=x)


def build_model(config_or_name: ModelConfig | str, **overrides: Any) -> OCDrivePolicy:
    """A fresh policy from a :class:`ModelConfig` or a model name, with ``overrides`` applied.

    ``build_model("sparse", k=3)`` is ``OCDrivePolicy(ModelConfig(name="sparse", k=3))``.
    """
    if isinstance(config_or_name, ModelConfig):
        config = config_or_name.replace(**overrides) if overrides else config_or_name
    elif isinstance(config_or_name, str):
        _check_fields(overrides, "model option")
        config = ModelConfig(name=config_or_name, **overrides)
    else:
        raise ModelError(f"build_model takes a ModelConfig or a model name, got {type(config_or_name).__name__}")
    return OCDrivePolicy(config)


# --------------------------------------------------------------------------------------------
# checkpoints


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_checkpoint(directory: str | os.PathLike, model: OCDrivePolicy, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``model.safetensors`` and ``config.json`` under ``directory`` (created if needed).

    ``extra`` (JSON-serialisable: epoch, metrics, dataset, ...) is stored in ``config.json`` and
    returned by :func:`load_checkpoint`. Each file is written under a temporary name and renamed,
    weights first, so a ``config.json`` always sits beside complete weights.
    """
    from safetensors.torch import save_file

    if not isinstance(model, OCDrivePolicy):
        raise ModelError(f"save_checkpoint saves an OCDrivePolicy, got {type(model).__name__}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    doc = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
           "config": model.config.to_dict(), "extra": dict(extra or {})}
    try:  # before writing anything
        text = json.dumps(doc, indent=2, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"save_checkpoint: extra must be JSON-serialisable (finite numbers, str, lists, "
                         f"dicts): {exc}") from None
    _atomic_write(directory / WEIGHTS_FILE,
                  lambda p: save_file(state, str(p), metadata={"format": "pt", "model": model.config.name}))
    _atomic_write(directory / CONFIG_FILE, lambda p: p.write_text(text + "\n"))
    return directory


def read_checkpoint_config(directory: str | os.PathLike) -> tuple[ModelConfig, dict[str, Any]]:
    """The :class:`ModelConfig` and metadata of a checkpoint, without reading its weights."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint {str(directory)!r} is not a directory; give the directory "
                              f"that holds {CONFIG_FILE} and {WEIGHTS_FILE}")
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(directory)!r} has no {CONFIG_FILE}; is it a checkpoint "
                              "directory written by save_checkpoint (or an unfinished one)?")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT or "config" not in doc:
        raise CheckpointError(f"{str(path)!r} is not an OCDrive policy config (expected format "
                              f"{CHECKPOINT_FORMAT!r} with a 'config')")
    if doc.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{str(path)!r} has format_version {doc.get('format_version')!r}; this version "
                              f"reads {CHECKPOINT_VERSION}")
    try:
        config = ModelConfig.from_dict(doc["config"])
    except (ModelError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {str(directory)!r}: bad config in {CONFIG_FILE}: {exc}") from None
    extra = doc.get("extra") or {}
    return config, dict(extra) if isinstance(extra, dict) else {"extra": extra}


def read_checkpoint_weights(directory: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and header metadata of ``model.safetensors`` (read without pickle)."""
    from safetensors import safe_open

    path = Path(directory) / WEIGHTS_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(directory)!r} has no {WEIGHTS_FILE}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            meta = dict(fh.metadata() or {})
            state = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises its own SafetensorError, OSError, ValueError...
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt or not a safetensors file "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    return state, meta


def load_weights_into(model: OCDrivePolicy, state: Mapping[str, torch.Tensor], source: str,
                      saved_model: str | None = None) -> None:
    """Copy ``state`` into ``model``, or raise :class:`CheckpointError` saying how they differ."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or shapes:
        problems = []
        if missing:
            problems.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            problems.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if shapes:
            k = shapes[0]
            problems.append(f"{len(shapes)} of another shape (e.g. {k}: {tuple(state[k].shape)} "
                            f"vs {tuple(own[k].shape)})")
        origin = (f"; they were saved from model {saved_model!r}" if saved_model and saved_model != model.name
                  else "")
        raise CheckpointError(f"{source}: weights do not fit model {model.name!r}: {', '.join(problems)}{origin}")
    with torch.no_grad():
        for k, v in own.items():
            v.copy_(state[k])


def load_checkpoint(directory: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[OCDrivePolicy, dict[str, Any]]:
    """Rebuild a policy from a :func:`save_checkpoint` directory: ``(model, extra)``.

    The model is returned in eval mode on ``device``. Only JSON and safetensors are read.
    """
    config, extra = read_checkpoint_config(directory)
    state, meta = read_checkpoint_weights(directory)
    try:
        model = OCDrivePolicy(config)
    except ModelError as exc:
        raise CheckpointError(f"checkpoint {str(directory)!r}: cannot build its model: {exc}") from None
    load_weights_into(model, state, f"checkpoint {str(directory)!r}", saved_model=meta.get("model"))
    return model.to(device).eval(), extra


# --------------------------------------------------------------------------------------------
# synthetic batches and the speed benchmark


def synthetic_batch(batch: int, image_size: tuple[int, int] = (96, 160), max_boxes: int = 32,
                    generator: torch.Generator | None = None, n_boxes: Iterable[int] | None = None) -> dict[str, torch.Tensor]:
    """A random batch shaped like the env's observations: ``image [B, H, W, 3]`` uint8, ``boxes
    [B, K, 4]``, ``box_mask [B, K]``, ``speed [B, 1]``, ``action [B]``.

    Each frame has ``n_boxes[b]`` boxes (default uniform in 0..K); box sizes are log-uniform from
    4 to ~H/1.5 pixels, aspect 0.4..2.5, placed inside the image, as a camera's boxes would be.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    H, W = image_size
    K = max_boxes
    counts = (torch.randint(0, K + 1, (batch,), generator=g) if n_boxes is None
              else torch.as_tensor(list(n_boxes), dtype=torch.long))
    mask = torch.arange(K)[None, :] < counts[:, None]
    size = torch.exp(torch.empty(batch, K).uniform_(math.log(4.0), math.log(H / 1.5), generator=g))
    aspect = torch.exp(torch.empty(batch, K).uniform_(math.log(0.4), math.log(2.5), generator=g))
    bw = (size * aspect.sqrt()).clamp(2, W - 1)
    bh = (size / aspect.sqrt()).clamp(2, H - 1)
    x1 = torch.rand(batch, K, generator=g) * (W - bw)
    y1 = torch.rand(batch, K, generator=g) * (H - bh)
    boxes = torch.stack([x1, y1, x1 + bw, y1 + bh], dim=2) * mask[:, :, None]
    return {"image": torch.randint(0, 256, (batch, H, W, 3), dtype=torch.uint8, generator=g),
            "boxes": boxes.float(), "box_mask": mask.to(torch.uint8),
            "speed": torch.rand(batch, 1, generator=g) * 6.0,
            "action": torch.randint(0, 9, (batch,), generator=g)}


def benchmark(names: Iterable[str] = MODEL_NAMES, batch: int = 128, steps: int = 8, warmup: int = 2,
              image_size: tuple[int, int] = (96, 160), seed: int = 0,
              overrides: Mapping[str, Any] | None = None) -> dict[str, dict[str, float]]:
    """Frames per second of each model on tensors already in memory (no data loading).

    ``train_fps``: one behavioural-cloning step (forward, cross-entropy, backward, Adam with
    weight decay 1e-4) on a uint8 batch of ``batch`` frames with 0..32 boxes each;
    ``forward_fps``: the same forward in eval mode under ``torch.inference_mode``. Each figure is
    the median over ``steps`` timed steps after ``warmup`` untimed ones, with torch's current
    thread count (reported as ``threads``). ``overrides`` go to every :class:`ModelConfig`
    (e.g. ``{"channels": (16, 32, 64)}``).

    Other processes on the same cores distort these figures badly: with torch's default two
    threads on a 2-core machine, one busy core from someone else made training ~4x slower
    (OpenMP threads wait for each other); ``torch.set_num_threads(1)`` is the better choice
    then. Measure on an idle machine.
    """
    results: dict[str, dict[str, float]] = {}
    for name in names:
        torch.manual_seed(seed)
        model = build_model(name, image_size=tuple(image_size), **dict(overrides or {}))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
        data = synthetic_batch(batch, tuple(image_size), generator=torch.Generator().manual_seed(seed))
        inputs = (data["image"], data["boxes"], data["box_mask"], data["speed"])

        def train_step() -> None:
            out = model(*inputs)
            loss = F.cross_entropy(out.logits, data["action"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        def forward_step() -> None:
            with torch.inference_mode():
                model(*inputs)

        rates = {}
        for key, step, train in (("train_fps", train_step, True), ("forward_fps", forward_step, False)):
            model.train(train)
            times = []
            for i in range(warmup + steps):
                t = time.perf_counter()
                step()
                if i >= warmup:
                    times.append(time.perf_counter() - t)
            rates[key] = batch / statistics.median(times)
        results[name] = {**rates, "params": float(sum(p.numel() for p in model.parameters())),
                         "threads": float(torch.get_num_threads()), "batch": float(batch)}
    return results


def format_benchmark(results: Mapping[str, Mapping[str, float]]) -> str:
    """A small text table of :func:`benchmark`'s results."""
    lines = [f"{'model':<16} {'train f/s':>10} {'forward f/s':>12} {'params':>9}"]
    for name, r in results.items():
        lines.append(f"{name:<16} {r['train_fps']:>10.0f} {r['forward_fps']:>12.0f} {int(r['params']):>9d}")
    return "\n".join(lines)


__all__ = ["MODEL_NAMES", "OBJECT_MODELS", "SELECTOR_MODELS", "TOPK_MODELS", "ModelConfig", "ModelError",
           "CheckpointError", "PolicyOutput", "OCDrivePolicy", "SmallBackbone", "TimmBackbone", "build_model",
           "build_backbone", "fast_roi_align", "masked_softmax", "top_k_mask", "box_areas", "save_checkpoint", "load_checkpoint",
           "read_checkpoint_config", "read_checkpoint_weights", "load_weights_into", "synthetic_batch",
           "benchmark", "format_benchmark", "SPEED_SCALE_MPS"]
