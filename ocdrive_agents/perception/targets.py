"""CenterNet training targets from ground-truth boxes, and the loss.

Per box (xyxy px) of class c: a Gaussian peak of height 1 at the box centre's cell on heatmap
c (sigma a sixth of the box's side in cells, at least 0.4 cell; where two peaks of one class
overlap the larger value stays), and at that cell the regression targets log width, log height
(px) and the centre's sub-cell offset. Smaller boxes are written last, so a small object in
front of a large one keeps its cell.
"""

from __future__ import annotations

import numpy as np
import torch

from ocdrive_env.sensors.learned_detector import N_CLASSES, STRIDE

MIN_SIGMA_CELLS = 0.4


def render_targets(boxes: np.ndarray, mask: np.ndarray, cls: np.ndarray, image_hw: tuple[int, int]
                   ) -> dict[str, np.ndarray]:
    """Targets of a batch: ``boxes float[B, K, 4]``, ``mask [B, K]`` (nonzero: a real box),
    ``cls [B, K]`` -> ``heat float32[B, C, h, w]``, ``reg float32[B, 4, h, w]`` (log w, log h,
    offset x, offset y) and ``pos float32[B, 1, h, w]`` (1 where ``reg`` is a target)."""
    H, W = image_hw
    h, w = H // STRIDE, W // STRIDE
    B = boxes.shape[0]
    heat = np.zeros((B, N_CLASSES, h, w), np.float32)
    reg = np.zeros((B, 4, h, w), np.float32)
    pos = np.zeros((B, 1, h, w), np.float32)
    ys = np.arange(h, dtype=np.float32)[:, None]
    xs = np.arange(w, dtype=np.float32)[None, :]
    for b in range(B):
        sel = np.flatnonzero(mask[b] > 0)
        bx = boxes[b, sel].astype(np.float32)
        bw, bh = bx[:, 2] - bx[:, 0], bx[:, 3] - bx[:, 1]
        ok = (bw > 0.5) & (bh > 0.5)
        sel, bx, bw, bh = sel[ok], bx[ok], bw[ok], bh[ok]
        order = np.argsort(-(bw * bh), kind="stable")
        for i in order:
            c = int(cls[b, sel[i]])
            cx, cy = (bx[i, 0] + bx[i, 2]) / 2 / STRIDE, (bx[i, 1] + bx[i, 3]) / 2 / STRIDE
            ix, iy = min(int(cx), w - 1), min(int(cy), h - 1)
            sx = max(bw[i] / STRIDE / 6.0, MIN_SIGMA_CELLS)
            sy = max(bh[i] / STRIDE / 6.0, MIN_SIGMA_CELLS)
            g = np.exp(-((xs - ix) ** 2) / (2 * sx * sx) - ((ys - iy) ** 2) / (2 * sy * sy))
            np.maximum(heat[b, c], g, out=heat[b, c])
            heat[b, c, iy, ix] = 1.0
            reg[b, :, iy, ix] = (np.log(bw[i]), np.log(bh[i]), cx - ix, cy - iy)
            pos[b, 0, iy, ix] = 1.0
    return {"heat": heat, "reg": reg, "pos": pos}


def flip_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    """xyxy boxes of a horizontally flipped image."""
    out = boxes.copy()
    out[..., 0] = width - boxes[..., 2]
    out[..., 2] = width - boxes[..., 0]
    return out


def centernet_loss(outputs, targets: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
    """CenterNet's penalty-reduced focal loss on the heatmaps plus L1 on the size and offset at
    the peaks, each normalised by the number of objects. Returns ``(total, parts)``."""
    heat, size, offset = outputs
    gt, reg, pos = targets["heat"], targets["reg"], targets["pos"]
    p = torch.sigmoid(heat).clamp(1e-4, 1 - 1e-4)
    is_peak = gt.eq(1.0).float()
    n = is_peak.sum().clamp(min=1.0)
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * is_peak).sum()
    neg_loss = -(torch.log(1 - p) * p ** 2 * (1 - gt) ** 4 * (1 - is_peak)).sum()
    focal = (pos_loss + neg_loss) / n
    m = pos.sum().clamp(min=1.0)
    size_l1 = ((size - reg[:, :2]).abs() * pos).sum() / m
    off_l1 = ((offset - reg[:, 2:]).abs() * pos).sum() / m
    total = focal + size_l1 + off_l1
    return total, {"focal": float(focal.detach()), "size": float(size_l1.detach()), "offset": float(off_l1.detach())}
