"""Boxes drawn over a camera image (the env's debug view, the README's sample frames)."""

from __future__ import annotations

import cv2
import numpy as np

from ocdrive_env.world.scene import PEDESTRIAN, TRAFFIC_LIGHT, VEHICLE

BOX_RGB: dict[int, tuple[int, int, int]] = {VEHICLE: (255, 60, 200), PEDESTRIAN: (60, 255, 60),
                                            TRAFFIC_LIGHT: (60, 220, 255)}
"""Outline colour per box class (:data:`~ocdrive_env.world.scene.KIND_NAMES`): vehicles magenta,
pedestrians green, traffic lights cyan."""


def draw_boxes(image: np.ndarray, boxes: np.ndarray, classes: np.ndarray, scores: np.ndarray | None = None,
               scale: int = 3, font_scale: float = 0.7, text_min_y: int = 8) -> np.ndarray:
    """``image`` (``uint8[H, W, 3]``) scaled up ``scale`` times (nearest neighbour) with the
    ``boxes`` (``float[N, 4]`` xyxy px of ``image``) outlined by class, and each box's score
    written above it when ``scores`` (``float[N]``) is given. Returns ``uint8[H*scale, W*scale, 3]``."""
    img = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    for i, b in enumerate(boxes):
        col = BOX_RGB.get(int(classes[i]), BOX_RGB[VEHICLE])
        x0, y0, x1, y1 = (int(round(v * scale)) for v in b)
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), col, 1)
        if scores is not None:
            cv2.putText(img, f"{scores[i]:.2f}", (x0, max(text_min_y, y0 - 2)), cv2.FONT_HERSHEY_PLAIN,
                        font_scale, col, 1)
    return img
