"""Compiled per-frame arithmetic of the noisy detector (:mod:`~ocdrive_env.sensors.detector`).

Only arithmetic lives here: the random numbers are drawn by numpy's Generator
(:mod:`~ocdrive_env.sensors.detector_draws`) and the exponential of the score logits stays in
numpy, so the detections are bit-identical to the numpy formulation (the interpolation follows
``np.interp``'s own formula, operation for operation).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def firing_probability(gt, vis_term, cls, class_factor, curve_x, curve_y):
    """Step 1: ``float64[M]`` firing probabilities of the GT boxes ``gt`` ``float[M, 4]`` xyxy:
    ``np.interp(w * h, curve_x, curve_y) * vis_term * class_factor[clip(cls)]``."""
    M = gt.shape[0]
    n = curve_x.shape[0]
    p = np.empty(M)
    top = class_factor.shape[0] - 1
    for i in range(M):
        x1 = np.float64(gt[i, 0])
        y1 = np.float64(gt[i, 1])
        a = (np.float64(gt[i, 2]) - x1) * (np.float64(gt[i, 3]) - y1)
        if np.isnan(a):
            v = a
        elif a > curve_x[n - 1]:
            v = curve_y[n - 1]
        elif a < curve_x[0]:
            v = curve_y[0]
        else:
            lo, hi = 0, n - 1  # curve_x[lo] <= a <= curve_x[hi]
            while hi - lo > 1:
                mid = (lo + hi) >> 1
                if curve_x[mid] <= a:
                    lo = mid
                else:
                    hi = mid
            j = hi if curve_x[hi] <= a else lo
            if j == n - 1 or curve_x[j] == a:
                v = curve_y[j]
            else:
                slope = (curve_y[j + 1] - curve_y[j]) / (curve_x[j + 1] - curve_x[j])
                v = slope * (a - curve_x[j]) + curve_y[j]
                if np.isnan(v):
                    v = slope * (a - curve_x[j + 1]) + curve_y[j + 1]
                    if np.isnan(v) and curve_y[j] == curve_y[j + 1]:
                        v = curve_y[j]
        v *= np.float64(vis_term[i])
        k = cls[i]
        v *= class_factor[0 if k < 0 else (top if k > top else k)]
        p[i] = v
    return p


@njit(cache=True, nogil=True)
def candidates(gt, ids, cls, p, u, e, i0, draws_u, coef, dcoef, dq, dupc, j0, n_fp, fp_boxes, fp_score, fp_meta):
    """Steps 2-5 for the M GT boxes ``gt`` ``float64[M, 4]`` and the false positives: candidate
    boxes ``[n, 4]``, scores ``[n]`` (negative when disabled) and ``(class, source id, is
    duplicate)`` rows ``int64[3, n]``.

    ``p`` the firing probabilities, ``u`` the latent detectabilities, ``e = exp(p * score_slope)``
    (all ``[M]``); the object draws (``draws_u`` ``[3, N]``, ``coef``, ``dcoef`` ``[N, 4]``, ``dq``
    ``[2, N]``, ``dupc`` ``[N]``) are read from row ``i0``, the false positives' (``fp_boxes``
    ``[F, 4]``, ``fp_score`` ``[F]``, ``fp_meta`` ``[3, F]``) from row ``j0``, ``n_fp`` of them. The M
    duplicates follow the M primaries only when any object fired with a duplicate.
    """
    M = gt.shape[0]
    s = np.empty(M)
    any_dup = False
    for i in range(M):
        miss = 1.0 if u[i] >= p[i] else 0.0
        v = e[i] * draws_u[2, i0 + i]
        v += 1.0
        v = 1.0 / v
        s[i] = v - miss
        if dupc[i0 + i] and miss == 0.0:
            any_dup = True
    n_dup = M if any_dup else 0
    n = M + n_dup + n_fp
    cb = np.empty((n, 4))
    cs = np.empty(n)
    ci = np.zeros((3, n), np.int64)
    for i in range(M):
        r = i0 + i
        x1, y1 = gt[i, 0], gt[i, 1]
        w, h = gt[i, 2] - x1, gt[i, 3] - y1
        for k in range(4):
            lo = x1 if k % 2 == 0 else y1
            sz = w if k % 2 == 0 else h
            cb[i, k] = sz * coef[r, k] + lo
            if n_dup:
                cb[M + i, k] = sz * dcoef[r, k] + lo
        cs[i] = s[i]
        ci[0, i] = cls[i]
        ci[1, i] = ids[i]
        if n_dup:
            v = s[i] * dq[0, r]
            cs[M + i] = v + dq[1, r]
            ci[0, M + i] = cls[i]
            ci[1, M + i] = ids[i]
            ci[2, M + i] = 1
    k0 = M + n_dup
    for j in range(n_fp):
        for k in range(4):
            cb[k0 + j, k] = fp_boxes[j0 + j, k]
        cs[k0 + j] = fp_score[j0 + j]
        for r in range(3):
            ci[r, k0 + j] = fp_meta[r, j0 + j]
    return cb, cs, ci


@njit(cache=True, nogil=True)
def select(cb, cs, ci, threshold, max_det, W, H):
    """Step 7: the candidates scoring at least ``threshold``, highest first (a stable order
    among equal scores), at most ``max_det``, clipped to the ``W x H`` image and at least 1 px
    wide and high: boxes ``float32[D, 4]``, classes ``int64[D]``, scores ``float32[D]``,
    source ids ``int64[D]`` and duplicate flags ``bool[D]``."""
    n = cs.shape[0]
    order = np.empty(n, np.int64)
    m = 0
    for i in range(n):  # insertion sort of the kept candidates by descending score (stable)
        v = cs[i]
        if not v >= threshold:
            continue
        j = m
        while j > 0 and cs[order[j - 1]] < v:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
        m += 1
    d = min(m, max_det)
    hi = (W - 1.0, H - 1.0, W, H)
    boxes = np.empty((d, 4), np.float32)
    cls = np.empty(d, np.int64)
    score = np.empty(d, np.float32)
    src = np.empty(d, np.int64)
    dup = np.empty(d, np.bool_)
    for r in range(d):
        i = order[r]
        b = np.empty(4)
        for k in range(4):
            b[k] = min(max(cb[i, k], 0.0), hi[k])
        b[2] = max(b[2], b[0] + 1.0)
        b[3] = max(b[3], b[1] + 1.0)
        for k in range(4):
            boxes[r, k] = np.float32(b[k])
        cls[r] = ci[0, i]
        score[r] = np.float32(cs[i])
        src[r] = ci[1, i]
        dup[r] = ci[2, i] != 0
    return boxes, cls, score, src, dup
