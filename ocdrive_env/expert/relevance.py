"""Where the expert's relevant object shows in a frame's boxes.

The relevant object (:attr:`~ocdrive_env.expert.config.ExpertState.relevant`) is a tuple of
agent ids: one road user's, or the heads of a signal, or the pedestrians on a crosswalk, or
``()``. A box row *shows* it when the row's id is one of them: a ground-truth row by its box id,
a detection by its ``source_id`` (duplicates of a detected object included; false positives,
``source_id`` -1, never).
"""

from __future__ import annotations

import numpy as np


def rows_showing(row_ids: np.ndarray, ids, k: int) -> np.ndarray:
    """``bool[k]``: which of the first ``k`` rows (ids ``row_ids [n]``, -1 for none; rows past
    ``n`` are padding) show any of the agent ids ``ids``."""
    out = np.zeros(int(k), bool)
    row_ids = np.asarray(row_ids, np.int64)[:k]
    wanted = np.asarray(tuple(ids), np.int64)
    if len(wanted) and len(row_ids):
        out[:len(row_ids)] = np.isin(row_ids, wanted) & (row_ids >= 0)
    return out


def relevance_info(ids, gt_ids: np.ndarray, gt_boxes: np.ndarray, k: int) -> dict[str, int]:
    """``info``'s ``relevant_id`` (the first of ``ids``, -1 when empty) and ``relevant_box``
    (the row, among the first ``k`` ground-truth rows ``gt_ids [n]`` / ``gt_boxes [n, 4]`` xyxy,
    of the largest box showing any of ``ids``; -1 when none does)."""
    ids = tuple(ids)
    rows = np.nonzero(rows_showing(gt_ids, ids, k))[0]
    box = -1
    if len(rows):
        b = np.asarray(gt_boxes, np.float64)[rows]
        box = int(rows[np.argmax((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))])
    return {"relevant_id": int(ids[0]) if ids else -1, "relevant_box": box}
