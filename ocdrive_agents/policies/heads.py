"""The six heads of the policy family (paper section III, Algorithm 1, Figure 3), one class each.

A head turns the backbone's feature map into its part of the final layer's input ``x``; the
policy (:class:`~ocdrive_agents.policies.policy.OCDrivePolicy`) appends the global context ``G``
(and the ego speed) and maps ``x`` to the action logits.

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
  (On a CPU the same numbers come from :func:`~ocdrive_agents.policies.ops.fast_roi_align`, 3x
  faster in training than torchvision's CPU kernel; on CUDA it is ``torchvision.ops.roi_align`` itself.)
* ``w_i = Selector([f_i, G])``: one scalar score per object (a linear map, as in the paper's
  implementation details); ``w̄ = softmax(w)`` over the frame's *real* boxes only (padding gets
  weight exactly 0).

The heads
---------
``baseline`` (Fig. 3a, object-agnostic): :class:`BaselineHead`
    ``x = G``. Nothing but the globally pooled image features.
``pixel_attention`` (Fig. 3b, continuous attention, after Kim & Canny 2017): :class:`PixelAttentionHead`
    A learned score per feature-map cell, ``a = conv1x1(F)``, a softmax over the ``h * w`` cells
    gives the attention map ``α``; the attended features ``Σ_hw α_hw F_hw`` are concatenated
    with G: ``x = [Σ α F, G]``.
``dense`` (Fig. 3c, discrete, dense, sum): :class:`DenseHead`
    ``x = [Σ_i w̄_i f_i, G]`` over all real boxes.
``sparse`` (Fig. 3d, discrete, sparse, sum; the paper's best model): :class:`SparseHead`
    As ``dense`` but only the top ``k = 5`` objects by ``w̄`` enter the sum:
    ``x = [Σ_{i in top-k} w̄_i f_i, G]``. Following Algorithm 1 literally, the softmax runs over
    *all* real boxes first (line 8), the features are scaled (line 9) and only then are the
    top k kept (line 11): the kept weights are **not renormalised** and sum to at most 1. The
    discarded boxes therefore still enter the output, through the softmax's normaliser (a
    scalar), but never through their features; and the selector keeps learning to push their
    scores down. ``ModelConfig(topk_renormalize=True)`` renormalises the softmax over the kept k
    instead, so that the output depends on the kept boxes alone.
``sparse_concat`` (Fig. 3e, discrete, sparse, concatenation): :class:`SparseConcatHead`
    The top-k scaled features ``w̄_i f_i``, concatenated in order of decreasing weight,
    zero-padded to k slots when the frame has fewer boxes: ``x = [w̄_(1) f_(1), ..., w̄_(k) f_(k), G]``.
``heuristic`` (the paper's "heuristic selector"): :class:`HeuristicHead`
    As ``sparse``, but the k objects are the k *largest boxes* (by pixel area) instead of the
    top k of a learned selector; there is no selector, and the kept boxes are weighted equally:
    ``x = [mean_{i in k largest} f_i, G]`` (weights ``1 / n_kept``, summing to 1 like a softmax).

A frame without boxes is valid: its object representation is zeros (and so is an all-empty
batch's). A note on the selector: a *linear* map of ``[f_i, G]`` adds the same ``G`` term to every
box of a frame, which the softmax cancels; ``selector_hidden > 0`` makes it an MLP, for which
``G`` does matter.

A head's layers
---------------
A head is a plain object, not an ``nn.Module`` of its own: the policy registers the head's layers
(:meth:`Head.layers`) as its own submodules, under the names every checkpoint has used
(``roi_proj``, ``selector``, ``attention``), so the weights keep their ``state_dict`` keys. The
layers are built in the order the weights were always initialised in (``roi_proj`` before
``selector``), so a seed gives the same initial weights.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ocdrive_agents.policies.config import ModelConfig
from ocdrive_agents.policies.ops import box_areas, fast_roi_align, masked_softmax, top_k_mask


class HeadOutput(NamedTuple):
    """What a head computes from ``F`` (see :class:`~ocdrive_agents.policies.policy.PolicyOutput`)."""

    representation: torch.Tensor            #: [B, out_dim], the head's part of x (before G); [B, 0] for baseline
    weights: torch.Tensor | None = None     #: [B, K] per-box weights (object heads), zero on padding
    kept: torch.Tensor | None = None        #: [B, K] bool, the boxes a top-k head used
    attention: torch.Tensor | None = None   #: [B, h, w], the pixel attention map


class Head:
    """One way of turning the feature map (and the boxes) into the head's part of ``x``.

    Built from the config, the backbone's channel count ``C`` and its stride ``s``; ``out_dim``
    is the size of :attr:`HeadOutput.representation`. Call it as ``head(fmap, G, boxes, mask,
    image_hw)``: ``fmap [B, C, h, w]``, ``G [B, C]``, ``boxes [B, K, 4]`` float xyxy input pixels,
    ``mask [B, K]`` bool (true = a real box), ``image_hw = (H, W)`` of the input image.
    """

    name: ClassVar[str]
    LAYERS: ClassVar[tuple[str, ...]] = ()
    """the attributes holding the head's layers, which the policy registers under these names"""
    fixed_shape: bool = False
    """True: no tensor's shape depends on how many boxes are real (padded rows are computed and
    masked instead of gathered), so that ``torch.jit.trace`` records a graph valid for any
    frame; the same numbers, slower to train (:mod:`ocdrive_agents.policies.export`)"""

    def __init__(self, config: ModelConfig, channels: int, stride: int) -> None:
        self.config = config
        self.channels = channels
        self.stride = stride
        self.out_dim = 0

    def layers(self) -> dict[str, nn.Module]:
        """The head's trainable layers by the names of their weights in a checkpoint, in build order."""
        return {name: getattr(self, name) for name in self.LAYERS}

    def __call__(self, fmap: torch.Tensor, G: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                 image_hw: tuple[int, int]) -> HeadOutput:
        raise NotImplementedError


def scorer(in_dim: int, hidden: int) -> nn.Module:
    """One score from ``in_dim`` features: linear (``hidden == 0``, the paper's) or a one-hidden-layer MLP."""
    if hidden == 0:
        return nn.Linear(in_dim, 1)
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))


class BaselineHead(Head):
    """``x = G``: the head adds nothing (an empty ``[B, 0]`` representation)."""

    name = "baseline"

    def __call__(self, fmap: torch.Tensor, G: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                 image_hw: tuple[int, int]) -> HeadOutput:
        return HeadOutput(G.new_zeros(G.shape[0], 0))


class PixelAttentionHead(Head):
    """``[Σ_hw α_hw F_hw]`` with ``α = softmax(conv1x1(F))`` over the ``h * w`` cells; ``out_dim = C``."""

    name = "pixel_attention"
    LAYERS = ("attention",)

    def __init__(self, config: ModelConfig, channels: int, stride: int) -> None:
        super().__init__(config, channels, stride)
        hidden = config.selector_hidden
        self.attention = nn.Conv2d(channels, 1, 1) if hidden == 0 else nn.Sequential(
            nn.Conv2d(channels, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1))
        self.out_dim = channels

    def __call__(self, fmap: torch.Tensor, G: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                 image_hw: tuple[int, int]) -> HeadOutput:
        B = fmap.shape[0]
        a = self.attention(fmap).flatten(1)                                # [B, h*w]
        alpha = torch.softmax(a, dim=1)
        attended = torch.bmm(fmap.flatten(2), alpha[:, :, None])[:, :, 0]  # Σ α_hw F_hw, [B, C]
        return HeadOutput(attended, attention=alpha.view(B, *fmap.shape[2:]))


class ObjectHead(Head):
    """A head that reads boxes: ``f_i = ReLU(Linear(flatten(RoIAlign(F, o_i))))``, ``[B, K, D]``."""

    LAYERS = ("roi_proj",)

    def __init__(self, config: ModelConfig, channels: int, stride: int) -> None:
        super().__init__(config, channels, stride)
        r = config.roi_size
        self.roi_proj = nn.Linear(channels * r * r, config.feature_dim)
        self.out_dim = config.feature_dim

    def box_features(self, fmap: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                     image_hw: tuple[int, int]) -> torch.Tensor:
        """f_i for the boxes where ``mask`` is true: ``Tensor[B, K, D]``, zeros elsewhere.

        Only the real boxes go through RoIAlign (a batch holds ~16 of 32 rows); the empty case
        (no real box at all) is an RoIAlign over zero regions, handled by shape. With
        :attr:`~Head.fixed_shape` all ``B * K`` rows do (:meth:`padded_box_features`).
        """
        if self.fixed_shape:
            return self.padded_box_features(fmap, boxes, mask, image_hw)
        B, K = mask.shape
        idx = mask.nonzero(as_tuple=True)
        f = self.roi_features(fmap, idx[0], boxes[idx], image_hw)        # [N, D]
        out = f.new_zeros(B, K, f.shape[1])
        return out.index_put(idx, f)

    def padded_box_features(self, fmap: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                            image_hw: tuple[int, int]) -> torch.Tensor:
        """:meth:`box_features` with no shape that depends on the box count: every one of the
        ``B * K`` rows goes through RoIAlign (padding rows as an empty box at the origin, whatever
        they hold) and the padding's features are set to zero afterwards. Same numbers (to float
        rounding), what tracing needs; slower to train (by about 22 % for the selector heads, 30-40 %
        for ``heuristic``, whose normal path aligns only its k boxes; batch 128, one CPU thread)."""
        B, K = mask.shape
        frame = torch.arange(B, device=boxes.device)[:, None].expand(B, K).reshape(-1)
        rows = boxes.masked_fill(~mask[:, :, None], 0.0).reshape(-1, 4)
        f = self.roi_features(fmap, frame, rows, image_hw)               # [B*K, D]
        return f.view(B, K, -1).masked_fill(~mask[:, :, None], 0.0)

    def roi_features(self, fmap: torch.Tensor, frame: torch.Tensor, rows: torch.Tensor,
                     image_hw: tuple[int, int]) -> torch.Tensor:
        """``ReLU(Linear(flatten(RoIAlign(F, o))))`` of ``N`` boxes ``rows [N, 4]`` (xyxy pixels,
        clipped to the image here) of the frames ``frame [N]`` (int): ``Tensor[N, D]``."""
        H, W = image_hw
        rows = torch.minimum(torch.maximum(rows, rows.new_zeros(4)), rows.new_tensor([W, H, W, H]))
        rois = torch.cat([frame.to(rows.dtype)[:, None], rows], dim=1).to(fmap.dtype)
        pooled = fast_roi_align(fmap, rois, self.config.roi_size, 1.0 / self.stride,
                                self.config.roi_sampling_ratio, traceable=self.fixed_shape)  # [N, C, r, r]
        return F.relu(self.roi_proj(pooled.flatten(1)))


def weighted_sum(w: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """``Σ_i w_i f_i``: ``w [B, K]``, ``f [B, K, D]`` -> ``[B, D]``."""
    return (w[:, :, None] * f).sum(dim=1)


class HeuristicHead(ObjectHead):
    """The mean of ``f_i`` over the k largest boxes (by pixel area); no learned selector."""

    name = "heuristic"

    def __call__(self, fmap: torch.Tensor, G: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                 image_hw: tuple[int, int]) -> HeadOutput:
        # rank by area first; only the kept boxes need RoI features
        _, _, kept = top_k_mask(box_areas(boxes), mask, self.config.k)
        f = self.box_features(fmap, boxes, kept, image_hw)
        n_kept = kept.sum(dim=1, keepdim=True).clamp(min=1)
        w = kept.to(f.dtype) / n_kept
        return HeadOutput(weighted_sum(w, f), weights=w, kept=kept)


class SelectorHead(ObjectHead):
    """An object head with a learned selector: ``w̄ = softmax(Selector([f_i, G]))`` over the real
    boxes; a subclass's :meth:`pool` turns ``f``, the scores and ``w̄`` into its representation."""

    LAYERS = ("roi_proj", "selector")

    def __init__(self, config: ModelConfig, channels: int, stride: int) -> None:
        super().__init__(config, channels, stride)
        self.selector = scorer(config.feature_dim + channels, config.selector_hidden)

    def __call__(self, fmap: torch.Tensor, G: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor,
                 image_hw: tuple[int, int]) -> HeadOutput:
        f = self.box_features(fmap, boxes, mask, image_hw)                 # f_i [B, K, D]
        B, K = f.shape[:2]
        scores = self.selector(torch.cat([f, G[:, None, :].expand(B, K, G.shape[1])], dim=2))[..., 0]
        w = masked_softmax(scores, mask)                                   # w̄ [B, K]
        return self.pool(f, scores, w, mask)

    def pool(self, f: torch.Tensor, scores: torch.Tensor, w: torch.Tensor, mask: torch.Tensor) -> HeadOutput:
        """``f [B, K, D]``, selector ``scores [B, K]``, their masked softmax ``w [B, K]``, ``mask [B, K]``."""
        raise NotImplementedError


class DenseHead(SelectorHead):
    """``Σ_i w̄_i f_i`` over all real boxes."""

    name = "dense"

    def pool(self, f: torch.Tensor, scores: torch.Tensor, w: torch.Tensor, mask: torch.Tensor) -> HeadOutput:
        return HeadOutput(weighted_sum(w, f), weights=w)


class SparseHead(SelectorHead):
    """``Σ_{i in top-k} w̄_i f_i`` (weights not renormalised unless ``topk_renormalize``)."""

    name = "sparse"

    def pool(self, f: torch.Tensor, scores: torch.Tensor, w: torch.Tensor, mask: torch.Tensor) -> HeadOutput:
        _, _, kept = top_k_mask(scores, mask, self.config.k)
        wk = masked_softmax(scores, kept) if self.config.topk_renormalize else w * kept
        return HeadOutput(weighted_sum(wk, f), weights=w, kept=kept)


class SparseConcatHead(SelectorHead):
    """``[w̄_(1) f_(1), ..., w̄_(k) f_(k)]``: the top k, largest weight first, zero-padded; ``out_dim = k * D``."""

    name = "sparse_concat"

    def __init__(self, config: ModelConfig, channels: int, stride: int) -> None:
        super().__init__(config, channels, stride)
        self.out_dim = config.k * config.feature_dim

    def pool(self, f: torch.Tensor, scores: torch.Tensor, w: torch.Tensor, mask: torch.Tensor) -> HeadOutput:
        k = self.config.k
        order, valid, kept = top_k_mask(scores, mask, k)
        wf = (w[:, :, None] * f).gather(1, order[:, :, None].expand(-1, -1, f.shape[2]))
        wf = wf * valid[:, :, None]
        if wf.shape[1] < k:
            wf = F.pad(wf, (0, 0, 0, k - wf.shape[1]))
        return HeadOutput(wf.flatten(1), weights=w, kept=kept)


HEADS: dict[str, type[Head]] = {cls.name: cls for cls in (BaselineHead, PixelAttentionHead, DenseHead, SparseHead,
                                                           SparseConcatHead, HeuristicHead)}
"""The head class of each model name, in :data:`~ocdrive_agents.names.MODEL_NAMES` order."""


def build_head(config: ModelConfig, channels: int, stride: int) -> Head:
    """The head ``config.name`` names, for a backbone of ``channels`` (C) and ``stride`` (s)."""
    return HEADS[config.name](config, channels, stride)


__all__ = ["HeadOutput", "Head", "BaselineHead", "PixelAttentionHead", "ObjectHead", "HeuristicHead", "SelectorHead",
           "DenseHead", "SparseHead", "SparseConcatHead", "HEADS", "build_head", "scorer", "weighted_sum"]
