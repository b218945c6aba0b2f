"""Top-down map of a scene (OpenCV, headless): the debug view beside the camera.

Vehicles are drawn as their footprints, pedestrians as orange dots, traffic light heads as small
squares in their lit colour, and (when given) each signal's stop line as a bar in its state's
colour.
"""

from __future__ import annotations

import cv2
import numpy as np

from ocdrive_env.world.scene import PEDESTRIAN, TRAFFIC_LIGHT, AgentArrays, StaticScene

from .bodies import LIT_RGB

GROUND_RGB = {
    "grass": (96, 128, 80),
    "sidewalk": (178, 176, 170),
    "road": (70, 70, 74),
    "crosswalk": (235, 235, 235),
    "white": (240, 240, 240),
    "yellow": (230, 190, 40),
}


class TopDownMap:
    """Rasterises a :class:`StaticScene` once, then draws agents and the ego on a crop of it.

    Args:
        scene: the static scene.
        px_per_m: map resolution.
    """

    def __init__(self, scene: StaticScene, px_per_m: float = 2.0) -> None:
        self.scene = scene
        self.k = float(px_per_m)
        x0, y0, x1, y1 = scene.bounds
        self.origin = np.array([x0, y1])
        W = int(np.ceil((x1 - x0) * self.k)) + 1
        H = int(np.ceil((y1 - y0) * self.k)) + 1
        img = np.empty((H, W, 3), np.uint8)
        img[:] = GROUND_RGB["grass"]
        for name, polys in (("sidewalk", scene.sidewalks), ("road", scene.roads),
                            ("crosswalk", scene.crosswalk_stripes), ("white", scene.markings_white),
                            ("yellow", scene.markings_yellow)):
            if polys:
                cv2.fillPoly(img, [self.to_px(p) for p in polys], GROUND_RGB[name], lineType=cv2.LINE_AA)
        if len(scene.building_footprints):
            for fp, col in zip(scene.building_footprints, scene.building_colors):
                cv2.fillConvexPoly(img, self.to_px(fp), tuple(int(c) for c in col), lineType=cv2.LINE_AA)
                cv2.polylines(img, [self.to_px(fp)], True, (60, 60, 60), 1)
        self.base = img

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World metres ``[..., 2]`` -> integer map pixels (x right, y down)."""
        xy = np.asarray(xy, dtype=np.float64)
        px = np.empty(xy.shape)
        px[..., 0] = (xy[..., 0] - self.origin[0]) * self.k
        px[..., 1] = (self.origin[1] - xy[..., 1]) * self.k
        return np.round(px).astype(np.int32)

    def draw(self, agents: AgentArrays, ego_corners: np.ndarray | None = None,
             center: np.ndarray | None = None, size_px: tuple[int, int] | None = None,
             path: np.ndarray | None = None,
             stop_lines: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The map with agents (vehicles as boxes, pedestrians as dots, traffic light heads as
        squares in their lit colour) and the ego in red.

        Args:
            agents: road users to draw.
            ego_corners: ``float[4, 2]`` footprint of the ego, or None.
            center, size_px: crop a window of ``size_px`` (H, W) pixels centred on ``center``;
                the whole map when None.
            path: optional ``float[T, 2]`` polyline drawn in yellow.
            stop_lines: optional ``(float[S, 2, 2] segments, int[S] states)``: each signal's stop
                line (:func:`~ocdrive_env.world.signal_heads.stop_lines`) and its light state,
                drawn as a bar in the state's colour.
        Returns:
            ``uint8[H, W, 3]`` RGB.
        """
        img = self.base.copy()
        if path is not None and len(path) > 1:
            cv2.polylines(img, [self.to_px(path)], False, (250, 210, 0), 2)
        if stop_lines is not None:
            for seg, state in zip(*stop_lines):
                a, b = self.to_px(seg)
                cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), _light_rgb(state),
                         max(2, int(round(0.6 * self.k))))
        if len(agents):
            corners = agents.corners()
            for kind, cs, col, state in zip(agents.kind, corners, agents.color, agents.lights()):
                if kind == TRAFFIC_LIGHT:
                    c = self.to_px(cs.mean(0))
                    r = max(2, int(round(0.6 * self.k)))
                    cv2.rectangle(img, (int(c[0]) - r, int(c[1]) - r), (int(c[0]) + r, int(c[1]) + r),
                                  _light_rgb(state), -1)
                    cv2.rectangle(img, (int(c[0]) - r, int(c[1]) - r), (int(c[0]) + r, int(c[1]) + r),
                                  (20, 20, 20), 1)
                elif kind == PEDESTRIAN:
                    c = self.to_px(cs.mean(0))
                    cv2.circle(img, (int(c[0]), int(c[1])), max(2, int(0.5 * self.k)), (255, 140, 0), -1)
                else:
                    cv2.fillConvexPoly(img, self.to_px(cs), tuple(int(v) for v in col))
                    cv2.polylines(img, [self.to_px(cs)], True, (20, 20, 20), 1)
        if ego_corners is not None:
            cv2.fillConvexPoly(img, self.to_px(ego_corners), (230, 30, 30))
            front = self.to_px(ego_corners[:2].mean(0))
            cv2.circle(img, (int(front[0]), int(front[1])), 2, (255, 255, 255), -1)
        if center is None or size_px is None:
            return img
        H, W = size_px
        c = self.to_px(center)
        pad = max(H, W)
        padded = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=GROUND_RGB["grass"])
        y0 = int(c[1]) + pad - H // 2
        x0 = int(c[0]) + pad - W // 2
        y0 = int(np.clip(y0, 0, padded.shape[0] - H))
        x0 = int(np.clip(x0, 0, padded.shape[1] - W))
        return padded[y0:y0 + H, x0:x0 + W].copy()


def _light_rgb(state: int) -> tuple[int, int, int]:
    """The map colour of a light state (dark grey when none)."""
    return LIT_RGB.get(int(state), (40, 40, 40))
