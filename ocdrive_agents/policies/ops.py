"""The tensor operations of the heads: RoIAlign fast on a CPU, a softmax over the real boxes
only, box areas and a top-k selection that respects padding. Shapes: ``B`` frames, ``K`` box
rows per frame (real boxes and padding, marked by a bool ``mask [B, K]``)."""

from __future__ import annotations

import torch
from torchvision.ops import roi_align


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
    Equal rankings go to the lower index: ``torch.topk`` leaves their order unspecified (and
    ONNX's ``TopK`` takes the lower index), while the heuristic head's box areas tie on the pixel
    grid and an exported file must keep the boxes the policy keeps. Each box's place is counted
    (the boxes ranked above it, or equal with a lower index: a permutation of ``0..K-1``), and
    ``order`` is the first k' places.
    """
    B, K = ranking.shape
    k_eff = min(k, K)
    ranked = ranking.masked_fill(~mask, float("-inf"))
    index = torch.arange(K, device=ranking.device)
    other, this = ranked[:, None, :], ranked[:, :, None]                 # [B, K (this box), K (the other)]
    above = (other > this) | ((other == this) & (index[None, :] < index[:, None]))
    place = above.sum(dim=2)                                              # [B, K], 0 = the best
    order = torch.zeros_like(place).scatter(1, place, index.expand(B, K))[:, :k_eff]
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
                   sampling_ratio: int, traceable: bool = False) -> torch.Tensor:
    """``torchvision.ops.roi_align(fmap, rois, output_size, spatial_scale, sampling_ratio, aligned=True)``,
    fast on a CPU in both directions.

    * ``fmap``: ``Tensor[B, C, h, w]``; ``rois``: ``Tensor[N, 5]`` rows ``(batch index, x1, y1,
      x2, y2)`` in input pixels; ``spatial_scale`` = feature-map size / input size (1 / stride).
    * Returns ``Tensor[N, C, output_size, output_size]``, the same numbers as torchvision's op
      (tests check forward and gradient to 1e-5).
    * ``traceable=True`` always runs torchvision's op: a registered operator (``torchvision::roi_align``)
      that ``torch.jit.trace`` records and a TorchScript file replays wherever torchvision is
      imported, where the sparse matrix below is not (see :mod:`ocdrive_agents.policies.export`).

    On CUDA this *is* ``torchvision.ops.roi_align``. On a CPU torchvision's backward is a serial
    loop that recomputes the bilinear weights for every channel: at batch 128 with ~16 boxes
    per frame (64 channels, 4 x 4 bins) forward + backward took 104 ms of one core with
    ``sampling_ratio=1`` and 203 ms with 2, more than the whole backbone. RoIAlign is linear in
    ``fmap``, so here it is one sparse matrix ``M`` (one row per output bin, one column per
    feature-map cell, ``4 * sampling_ratio**2`` bilinear weights a row) times the channels-last
    feature map ``[B*h*w, C]``; the backward is ``M^T`` times the gradient, a sparse product
    too: 30 ms and 72 ms for the same two cases.
    """
    if fmap.is_cuda or sampling_ratio <= 0 or traceable:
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


__all__ = ["masked_softmax", "box_areas", "top_k_mask", "fast_roi_align"]
