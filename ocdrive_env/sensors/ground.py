"""The camera's sky and flat ground: per-pixel ground rays, a clipmap of top-down textures, haze.

Step 2 of the camera pipeline (see :mod:`ocdrive_env.sensors.camera`). The ground layers (grass,
then ``StaticScene.ground_layers()`` in order) are rasterised with anti-aliased ``cv2.fillPoly``
into a *clipmap*: ``L`` square top-down textures of ``texture_window_px`` texels centred on the
camera, level ``l`` at ``ground_res_m * 2**l`` metres per texel. A level is re-rasterised only
when the camera crosses a quarter of its window or the time of day changes; window centres are
snapped to a fixed world grid, so a frame is a pure function of (pose, agents, time). The
camera is rigid on the ego and the ground is flat, so the ground point seen by each pixel below
the horizon is fixed in the ego frame: it is precomputed here, and a frame only applies a 2-D
rigid transform to it. Each band of image rows samples the finest level whose texels are not
smaller than the pixels' ground footprint (a mip-map) and whose window covers it; the ground
fades quadratically into the horizon haze, reached at ``far_m``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ocdrive_env.world.scene import GROUND_GRASS, StaticScene

from .lighting import Light
from .raster import ONE, SHIFT

if TYPE_CHECKING:
    from .camera import CameraConfig

MAX_LEVELS = 12


class Level:
    """One clipmap level: a ``uint8[S, S, 3]`` texture at ``res`` metres per texel."""

    __slots__ = ("res", "step", "key", "tex", "ox", "oy", "light_key")

    def __init__(self, res: float, step: float) -> None:
        self.res, self.step = res, step
        self.key: tuple[int, int] | None = None
        self.light_key: float | None = None
        self.tex: np.ndarray | None = None
        self.ox = self.oy = 0.0


def _ground_layers(scene: StaticScene) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Per ground layer in painting order: ``(layer, vertices [V, 2], polygon starts [n + 1],
    polygon bounding boxes [n, 4])``; layers without a polygon of 3 points are left out."""
    layers = []
    for layer, polys in scene.ground_layers():
        polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in polys if len(p) >= 3]
        if not polys:
            continue
        verts = np.concatenate(polys)
        starts = np.cumsum([0] + [len(p) for p in polys])
        bb = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()]
                       for p in polys])
        layers.append((layer, verts, starts, bb))
    return layers


class GroundView:
    """The sky gradient coordinates and the ground of one camera (see the module docstring).

    Args:
        scene: the static scene (its ground layers). config: the camera's parameters.
        intrinsics: ``(fx, fy, cx, cy)``. sin_pitch, cos_pitch: of the camera's downward tilt.
    """

    def __init__(self, scene: StaticScene, config: CameraConfig, intrinsics: tuple[float, float, float, float],
                 sin_pitch: float, cos_pitch: float) -> None:
        self.config = config
        self.H, self.W = config.height_px, config.width_px
        a, b, d = self._rays(intrinsics, sin_pitch, cos_pitch)
        far = config.far_m
        sample_row = self.ground_row & (d.min(1) <= far)
        rows = np.flatnonzero(sample_row)
        self.sky_rows_end = int(rows[0]) if len(rows) else self.H   # rows >= this are sampled ground
        self.levels, cover0 = self._clipmap_levels()
        self.bands: list[tuple[int, int, int]] = []                  # (level, first row, end row)
        self.fog_rows = 0
        s0 = self.sky_rows_end
        if s0 < self.H:
            ag, bg, dg = a[s0:], b[s0:], d[s0:]
            self._plan_bands(ag, bg, dg, cover0)
            self._plan_fog(dg)
            # ground point (forward, left) of every ground pixel, relative to the camera
            self.ab = np.ascontiguousarray(np.dstack([ag, bg]).astype(np.float32))
        self.layers = _ground_layers(scene)

    # ------------------------------------------------------------------ setup
    def _rays(self, intrinsics: tuple[float, float, float, float], sp: float, cp: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sets ``sky_s`` (each pixel's place in the sky gradient) and ``ground_row``; returns
        the ground point (forward ``a``, left ``b``) of each pixel's ray and its distance ``d``,
        each ``float64[H, W]`` (inf above the horizon)."""
        fx, fy, cx, cy = intrinsics
        H, W = self.H, self.W
        u = (np.arange(W) + 0.5 - cx) / fx
        v = (np.arange(H) + 0.5 - cy) / fy
        X, Y = np.meshgrid(u, v)
        # ray = x*right + y*down + forward, in the ego frame (fwd, left, up)
        r_fwd = -Y * sp + cp
        r_left = -X
        r_up = -Y * cp - sp
        norm = np.sqrt(r_fwd ** 2 + r_left ** 2 + r_up ** 2)
        self.sky_s = np.clip(np.arcsin(np.clip(r_up / norm, -1, 1)) / (math.pi / 2.5), 0, 1) ** 0.6
        row_up = r_up[:, 0]
        ground_row = row_up < -1e-9
        self.ground_row = ground_row
        # Rows above the horizon get t = inf; with an odd width the centre column's ray has no
        # sideways part (inf * 0 = nan there). Those rows are never sampled (d = inf below).
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ground_row[:, None], self.config.mount_height_m / -r_up, np.inf)
            a, b = t * r_fwd, t * r_left
            d = np.sqrt(a ** 2 + b ** 2)
        d[~ground_row] = np.inf
        return a, b, d

    def _clipmap_levels(self) -> tuple[list[Level], float]:
        """As many levels as needed to cover ``far_m``, and the ground distance level 0 covers."""
        cfg = self.config
        S, base = cfg.texture_window_px, cfg.ground_res_m
        cover0 = (0.375 * S - 2) * base
        n_levels = 1
        while cover0 * 2 ** (n_levels - 1) < cfg.far_m and n_levels < MAX_LEVELS:
            n_levels += 1
        return [Level(base * 2 ** k, (S // 4) * base * 2 ** k) for k in range(n_levels)], cover0

    def _plan_bands(self, ag: np.ndarray, bg: np.ndarray, dg: np.ndarray, cover0: float) -> None:
        """Bands of ground rows ``(level, r0, r1)``: per row the finest level whose texels are
        not smaller than the pixels' ground footprint and whose window covers the row, made
        monotone (coarser towards the horizon). ``ag, bg, dg``: ``float64[rows, W]``."""
        base, far, s0 = self.config.ground_res_m, self.config.far_m, self.sky_rows_end
        n_levels = len(self.levels)
        # ground footprint of each pixel (geometric mean of the two pixel steps)
        du = np.hypot(np.diff(ag, axis=1, append=ag[:, -1:] * 2 - ag[:, -2:-1]),
                      np.diff(bg, axis=1, append=bg[:, -1:] * 2 - bg[:, -2:-1]))
        pa_ = ag[:1] * 2 - ag[1:2] if len(ag) > 1 else ag[:1]
        pb_ = bg[:1] * 2 - bg[1:2] if len(bg) > 1 else bg[:1]
        dv = np.hypot(np.diff(ag, axis=0, prepend=pa_), np.diff(bg, axis=0, prepend=pb_))
        fp = np.sqrt(np.maximum(du * dv, 1e-12))
        lvl_fp = np.floor(np.log2(np.maximum(fp / base, 1.0)))
        lvl_cov = np.ceil(np.log2(np.maximum(np.minimum(dg, far) / cover0, 1.0)))
        lvl = np.clip(np.maximum(lvl_fp, lvl_cov), 0, n_levels - 1)
        lvl = np.where(dg <= far, lvl, 0)
        row_lvl = lvl.max(1).astype(int)
        row_lvl = np.maximum.accumulate(row_lvl[::-1])[::-1]
        start = 0
        for r in range(1, len(row_lvl) + 1):
            if r == len(row_lvl) or row_lvl[r] != row_lvl[start]:
                self.bands.append((int(row_lvl[start]), s0 + start, s0 + r))
                start = r

    def _plan_fog(self, dg: np.ndarray) -> None:
        """Haze weights ``(d / far)**2`` of the ground rows that have any (rows s0 .. s0 + fog_rows)."""
        w = np.clip(dg / self.config.far_m, 0, 1) ** 2
        foggy = np.flatnonzero(w.max(1) >= 1.0 / 512)
        n_fog = int(foggy[-1] + 1) if len(foggy) else 0
        self.fog_rows = n_fog
        self.fog_w = np.ascontiguousarray(w[:n_fog].astype(np.float32))
        self.fog_1w = np.ascontiguousarray((1 - w[:n_fog]).astype(np.float32))

    # ------------------------------------------------------------------ per frame
    def update_level(self, lv: Level, cxw: float, cyw: float, light: Light) -> None:
        """Re-rasterise level ``lv`` if the camera at world ``(cxw, cyw)`` left its window or the
        light changed."""
        key = (int(round(cxw / lv.step)), int(round(cyw / lv.step)))
        if key == lv.key and lv.light_key == light.key:
            return
        S = self.config.texture_window_px
        res = lv.res
        ox = key[0] * lv.step - S / 2 * res
        oy = key[1] * lv.step + S / 2 * res
        if lv.tex is None:
            lv.tex = np.empty((S, S, 3), np.uint8)
        tex = lv.tex
        cv2.rectangle(tex, (0, 0), (S, S), light.ground[GROUND_GRASS], -1)
        x1, y0 = ox + S * res, oy - S * res
        for layer, verts, starts, bb in self.layers:
            hit = np.flatnonzero((bb[:, 0] < x1) & (bb[:, 2] > ox)
                                 & (bb[:, 1] < oy) & (bb[:, 3] > y0))
            if len(hit) == 0:
                continue
            color = light.ground.get(layer, (255, 0, 255))
            px = ((verts[:, 0] - ox) / res - 0.5) * ONE
            py = ((oy - verts[:, 1]) / res - 0.5) * ONE
            P = np.round(np.clip(np.stack([px, py], 1), -2e8, 2e8)).astype(np.int32)
            for i in hit:   # one call per polygon: fillPoly is even-odd where polygons overlap
                cv2.fillPoly(tex, [P[starts[i]:starts[i + 1]]], color, cv2.LINE_AA, SHIFT)
        lv.key, lv.ox, lv.oy, lv.light_key = key, ox, oy, light.key

    def background(self, cam: np.ndarray, c: float, s: float, light: Light) -> np.ndarray:
        """``uint8[H, W, 3]``: the sky and the hazy ground seen from camera position ``cam[3]``
        heading ``(cos, sin) = (c, s)``."""
        img = light.background.copy()
        s0 = self.sky_rows_end
        if s0 >= self.H:
            return img
        grass = light.ground[GROUND_GRASS]
        for level, r0, r1 in self.bands:
            lv = self.levels[level]
            self.update_level(lv, cam[0], cam[1], light)
            res = lv.res
            # ground point (a, b) relative to the camera -> texel coordinates of this level
            M = np.array([[c / res, -s / res, (cam[0] - lv.ox) / res - 0.5],
                          [-s / res, -c / res, (lv.oy - cam[1]) / res - 0.5]])
            maps = cv2.transform(self.ab[r0 - s0:r1 - s0], M)
            cv2.remap(lv.tex, maps, None, cv2.INTER_LINEAR, dst=img[r0:r1],
                      borderMode=cv2.BORDER_CONSTANT, borderValue=grass)
        if self.fog_rows:
            f1 = s0 + self.fog_rows
            img[s0:f1] = cv2.blendLinear(img[s0:f1], light.haze_rows[:self.fog_rows],
                                         self.fog_1w, self.fog_w)
        return img
