"""Front camera: a deterministic software rasteriser on numpy and OpenCV (no display, no GPU).

It reads only :class:`~ocdrive_env.world.scene.StaticScene` (flat ground polygons and building
prisms) and :class:`~ocdrive_env.world.scene.AgentArrays` (vehicles and pedestrians), and
produces an RGB image, an instance-id buffer and the ground-truth boxes of the visible agents.

Conventions
-----------
* World: metres, x east, y north, z up, headings counter-clockwise from +x (see ``scene.py``).
* Camera frame (OpenCV): x right, y down, z forward. The camera sits ``mount_forward_m`` ahead
  of the ego centre at ``mount_height_m``, looks along the ego heading, pitched down by
  ``pitch_deg``; no roll. Pinhole intrinsics with square pixels, ``fov_deg`` horizontal.
* Image coordinates are *continuous*: pixel ``(row r, col c)`` covers ``[c, c+1) x [r, r+1)``,
  so its centre is ``(c + 0.5, r + 0.5)``; the principal point is the image centre
  ``(W/2, H/2)``. Boxes are ``xyxy`` in these coordinates: a box around the pixels of columns
  ``c0..c1`` and rows ``r0..r1`` is ``(c0, r0, c1 + 1, r1 + 1)``; every box lies in
  ``[0, W] x [0, H]``.

Pipeline of :meth:`Camera.render`
---------------------------------
1. **Light** (cached per time of day): a simple sun path (rises 6:00 in the east, 60 deg at
   13:00, sets 20:00 in the west) gives the sun direction, a brightness and a warm tint
   (darker and warmer towards the evening, slightly warm in the early morning); every colour
   below is multiplied by this per-channel gain, so the lighting scales the whole image. The
   sky is a gradient from a horizon to a zenith colour, each interpolated between a day and a
   low-sun palette by the sun elevation.
2. **Ground** (per frame: one ``cv2.remap`` per mip band of image rows): the ground
   layers (grass, then ``StaticScene.ground_layers()`` in order: sidewalks, roads, crosswalk
   stripes, white and yellow markings) are rasterised with anti-aliased ``cv2.fillPoly`` into
   a *clipmap*: ``L`` square top-down textures of ``texture_window_px`` texels centred on the
   camera, level ``l`` at ``ground_res_m * 2**l`` metres per texel (0.1, 0.2, 0.4 m by
   default, as many levels as needed to cover ``far_m``). Memory is bounded whatever the size
   of the scene (``L * window**2 * 3`` bytes: 9 MiB by default, for a 600 m town as for a
   1.5 km highway), and a level is re-rasterised (about 1 ms) only when the camera crosses a
   quarter of its window or the time of day changes. Window centres are snapped to a fixed
   world grid, so a frame is a pure function of (pose, agents, time): no history. The camera
   is rigid on the ego and the ground is flat, so the ground point seen by each pixel below
   the horizon is fixed in the ego frame: it is precomputed, and a frame only applies a 2-D
   rigid transform to it (``cv2.transform``) to get the texel coordinates. Each row band
   samples the finest level whose texels are not smaller than the pixels' ground footprint (a
   mip-map: distant markings do not shimmer) and whose window covers it. The ground fades
   quadratically into the horizon haze colour, reached at ``far_m``.
3. **Objects**: buildings (prisms) and agents within ``far_m`` and inside the view frustum
   (vectorised culling) become boxes: a vehicle is a body plus a narrower glass cabin (a long
   window band for vehicles over 2.4 m high), a pedestrian is legs, torso and head; an agent
   less than ``detail_px`` (10) pixels high on screen is one box (level of detail). Faces are
   back-face culled, shaded by their orientation to the sun (Lambert + ambient, relative to
   the ground), fogged by distance, and clipped in camera space against the near plane
   (Sutherland-Hodgman) when a box straddles it, so objects beside or behind the camera make
   no artefacts (no wrap-around, no huge triangles).
   Occlusion is an exact painter's algorithm for objects standing on the ground with disjoint
   footprints (checked against a brute-force ray caster in the tests; agents whose footprints
   interpenetrate fall back to centre distance). Objects are ordered far to near by centre
   distance; for each pair whose screen boxes and distance ranges both overlap, a separating
   axis of their 2-D footprints tells which one is in front (the one on the camera's side of
   the separating line is never behind the other along any ray); if the distance order
   contradicts one of them, all overlapping pairs are topologically sorted instead (farthest
   first among the free ones). Within an object, its stacked boxes are painted by vertical
   distance to the camera height. Faces are filled with ``cv2.fillConvexPoly`` (1/16 px
   sub-pixel precision) into a face-index buffer; colours and instance ids are then looked up
   per pixel in one pass.
4. **Boxes**: from the instance buffer, the tight box of each agent's visible pixels; its
   visible fraction is visible pixels / pixels of its unoccluded silhouette (the same faces
   rasterised alone, clipped to the image; exactly 1 when nothing painted after it overlaps
   it). An agent gets a box iff the box is at least ``min_box_px`` pixels wide *and* high and
   its visible fraction is ``>= min_visible_fraction``. Boxes are sorted nearest first
   (horizontal distance from the camera to the agent centre, ties by id).
   OpenCV's polygon fill includes the pixels whose centre lies within about half a pixel of
   the polygon, so a box is typically 0.5 px larger on each side than the exact projection of
   the drawn shape; :meth:`Camera.project_boxes` gives the projection of the full 3-D box
   (which contains the detailed shape: the cabin and the head are narrower).

The instance buffer is ``int32``: 0 is background or static (ground, sky, buildings), other
values are agent ids, which therefore must be in ``1 .. 2**31 - 1``.

Run ``python -m ocdrive_env.camera`` for the render benchmark.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.world.scene import (
    GROUND_CROSSWALK,
    GROUND_GRASS,
    GROUND_MARKING_WHITE,
    GROUND_MARKING_YELLOW,
    GROUND_ROAD,
    GROUND_SIDEWALK,
    PEDESTRIAN,
    VEHICLE,
    AgentArrays,
    StaticScene,
)

__all__ = [
    "CameraConfig",
    "CameraFrame",
    "Camera",
    "GROUND_COLORS",
    "make_demo_scene",
    "make_demo_agents",
    "benchmark_render",
]

# Base (noon, unlit) RGB colours of the ground layers.
GROUND_COLORS: dict[int, tuple[int, int, int]] = {
    GROUND_GRASS: (88, 118, 64),
    GROUND_SIDEWALK: (160, 156, 148),
    GROUND_ROAD: (74, 74, 78),
    GROUND_CROSSWALK: (224, 224, 218),
    GROUND_MARKING_WHITE: (228, 228, 222),
    GROUND_MARKING_YELLOW: (224, 180, 54),
}

_SHIFT = 4                      # sub-pixel bits for OpenCV drawing
_ONE = float(1 << _SHIFT)
_FACE_IDX = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])
_BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                       [0, 4], [1, 5], [2, 6], [3, 7]])
_GLASS = np.array([40.0, 48.0, 60.0])
_TROUSERS = np.array([46.0, 48.0, 64.0])
_SKIN = np.array([[224.0, 184.0, 152.0], [176, 126, 92], [122, 84, 60]])
# Colour modes of an agent's boxes: colour = A * body colour + B (mode 3, skin, set per agent).
_MIX_A = np.array([1.0, 0.25, 0.35, 0.0])
_MIX_B = np.array([[0.0, 0.0, 0.0], 0.75 * _GLASS, 0.65 * _TROUSERS, [0.0, 0.0, 0.0]])
# Box templates per agent type: (offset along heading / L, length / L, width / W, z0 / H,
# z1 / H, side colour mode, top colour mode). Types: 0 far away (one box), 1 car (body and a
# glass cabin), 2 tall vehicle (truck, bus: long window band), 3 pedestrian (legs, torso, head).
_TPL_ROWS = {
    0: [(0.0, 1.0, 1.0, 0.0, 1.0, 0, 0)],
    1: [(0.0, 1.0, 1.0, 0.0, 0.52, 0, 0), (-0.08, 0.52, 0.84, 0.52, 1.0, 1, 0)],
    2: [(0.0, 1.0, 1.0, 0.0, 0.62, 0, 0), (0.0, 0.92, 0.97, 0.62, 1.0, 1, 0)],
    3: [(0.0, 0.7, 0.7, 0.0, 0.47, 2, 2), (0.0, 1.0, 1.0, 0.47, 0.84, 0, 0),
        (0.0, 0.6, 0.45, 0.84, 1.0, 3, 3)],
}
_TPL = np.array([r for k in range(4) for r in _TPL_ROWS[k]], np.float64)
_TPL_COUNT = np.array([len(_TPL_ROWS[k]) for k in range(4)])
_TPL_START = np.cumsum(_TPL_COUNT) - _TPL_COUNT


def _check(name: str, value: float, ok: bool, accepted: str) -> None:
    if not ok:
        raise OCDriveError(f"CameraConfig.{name}={value!r} is out of range; accepted: {accepted}")


@dataclass(frozen=True)
class CameraConfig:
    """Camera parameters (validated on construction; a bad value raises ``ValueError``).

    Attributes:
        height_px, width_px: image size, each 8..2048.
        fov_deg: horizontal field of view, in (10, 170) degrees.
        mount_height_m: camera height above the ground, in (0, 50].
        mount_forward_m: camera position ahead of the ego centre (the windshield), [-20, 20].
        pitch_deg: downward tilt (positive looks down), in [-60, 60].
        near_m, far_m: near clipping plane and view distance, 0 < near < far <= 10000.
            Objects farther than ``far_m`` are not drawn; the ground fades into haze at it.
        min_box_px: an agent gets a box only if its visible-pixel box is at least this many
            pixels wide *and* high (1..512).
        min_visible_fraction: ... and at least this fraction of its silhouette is visible [0, 1].
        ground_res_m: finest ground texture resolution, metres per texel, [0.02, 2].
        texture_window_px: side of each clipmap level's texture, 256..4096.
        detail_px: agents at least this many pixels high on screen are drawn in detail
            (vehicle body and cabin; pedestrian legs, torso, head), smaller ones as one box;
            ``inf`` draws every agent as its plain 3-D box. >= 0.
    """

    height_px: int = 96
    width_px: int = 160
    fov_deg: float = 60.0
    mount_height_m: float = 1.4
    mount_forward_m: float = 0.5
    pitch_deg: float = 0.0
    near_m: float = 0.3
    far_m: float = 150.0
    min_box_px: int = 4
    min_visible_fraction: float = 0.15
    ground_res_m: float = 0.1
    texture_window_px: int = 1024
    detail_px: float = 10.0

    def __post_init__(self) -> None:
        for name in ("height_px", "width_px"):
            v = getattr(self, name)
            _check(name, v, isinstance(v, (int, np.integer)) and 8 <= v <= 2048, "integer 8..2048")
        _check("fov_deg", self.fov_deg, _finite(self.fov_deg) and 10 < self.fov_deg < 170,
               "(10, 170) degrees")
        _check("mount_height_m", self.mount_height_m,
               _finite(self.mount_height_m) and 0 < self.mount_height_m <= 50, "(0, 50] m")
        _check("mount_forward_m", self.mount_forward_m,
               _finite(self.mount_forward_m) and -20 <= self.mount_forward_m <= 20, "[-20, 20] m")
        _check("pitch_deg", self.pitch_deg, _finite(self.pitch_deg) and -60 <= self.pitch_deg <= 60,
               "[-60, 60] degrees")
        _check("far_m", self.far_m, _finite(self.far_m) and 0 < self.far_m <= 10000, "(0, 10000] m")
        _check("near_m", self.near_m, _finite(self.near_m) and 0 < self.near_m < self.far_m,
               f"(0, far_m={self.far_m}) m")
        _check("min_box_px", self.min_box_px,
               isinstance(self.min_box_px, (int, np.integer)) and 1 <= self.min_box_px <= 512,
               "integer 1..512")
        _check("min_visible_fraction", self.min_visible_fraction,
               _finite(self.min_visible_fraction) and 0 <= self.min_visible_fraction <= 1, "[0, 1]")
        _check("ground_res_m", self.ground_res_m,
               _finite(self.ground_res_m) and 0.02 <= self.ground_res_m <= 2, "[0.02, 2] m")
        _check("texture_window_px", self.texture_window_px,
               isinstance(self.texture_window_px, (int, np.integer))
               and 256 <= self.texture_window_px <= 4096, "integer 256..4096")
        _check("detail_px", self.detail_px,
               isinstance(self.detail_px, (int, float, np.integer, np.floating))
               and not isinstance(self.detail_px, bool) and self.detail_px >= 0,
               ">= 0 (inf allowed)")


def _finite(v: object) -> bool:
    """A real, finite number (not a bool, not a string)."""
    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            and math.isfinite(float(v)))


@dataclass
class CameraFrame:
    """One rendered frame.

    Attributes:
        image: ``uint8[H, W, 3]`` RGB.
        instance: ``int32[H, W]`` agent id per pixel, 0 for sky, ground and buildings.
        boxes: ``float32[M, 4]`` xyxy pixel boxes of the visible agents (tight box of their
            visible pixels), nearest first.
        box_ids: ``int64[M]`` agent ids. box_class: ``int64[M]`` agent kind (0 vehicle,
            1 pedestrian). visible_fraction: ``float32[M]`` in (0, 1].
        box_distance: ``float32[M]`` horizontal distance camera -> agent centre, metres.
    """

    image: np.ndarray
    instance: np.ndarray
    boxes: np.ndarray
    box_ids: np.ndarray
    box_class: np.ndarray
    visible_fraction: np.ndarray
    box_distance: np.ndarray


@dataclass
class _Light:
    sun: np.ndarray          # float64[3] unit vector towards the sun
    ambient: float
    diffuse: float
    gain: np.ndarray         # float64[3] per-channel light (brightness and tint)
    haze: np.ndarray         # float64[3] lit colour of the horizon / fog
    background: np.ndarray   # uint8[H, W, 3] lit sky + haze rows
    haze_rows: np.ndarray    # uint8[rows, W, 3] haze over the sampled ground rows
    ground: dict             # layer -> lit RGB tuple
    b_fcol: np.ndarray       # float64[B, 5, 3] lit building face colours (sides, roof)
    key: float


class _Level:
    __slots__ = ("res", "step", "key", "tex", "ox", "oy", "light_key")

    def __init__(self, res: float, step: float) -> None:
        self.res, self.step = res, step
        self.key: tuple[int, int] | None = None
        self.light_key: float | None = None
        self.tex: np.ndarray | None = None
        self.ox = self.oy = 0.0


class Camera:
    """Software front camera for one static scene (see the module docstring).

    Args:
        scene: static geometry; polygons in any orientation (building footprints are reordered
            counter-clockwise internally), ground polygons simple (non self-intersecting).
        config: camera parameters.
    """

    def __init__(self, scene: StaticScene, config: CameraConfig = CameraConfig()) -> None:
        self.scene = scene
        self.config = cfg = config
        H, W = cfg.height_px, cfg.width_px
        self.H, self.W = H, W
        fx = (W / 2.0) / math.tan(math.radians(cfg.fov_deg) / 2.0)
        self.fx = self.fy = fx
        self.cx, self.cy = W / 2.0, H / 2.0
        self._K = np.array([[fx, 0.0, self.cx], [0.0, fx, self.cy], [0.0, 0.0, 1.0]])
        self._tan_x = (W / 2.0) / fx
        self._tan_y = (H / 2.0) / fx
        p = math.radians(cfg.pitch_deg)
        self._sp, self._cp = math.sin(p), math.cos(p)
        self._tan_p = abs(math.tan(p))
        self._prepare_ground()
        self._prepare_static()
        self._light_key: float | None = None
        self._light: _Light | None = None
        self._scratch = np.zeros((H, W), np.uint8)
        self._box_lim = np.array([W + 1.0, H + 1.0, W + 1.0, H + 1.0])

    # ------------------------------------------------------------------ geometry
    @property
    def intrinsics(self) -> np.ndarray:
        """``float64[3, 3]`` pinhole matrix K (continuous pixel coordinates, see module doc)."""
        return self._K.copy()

    def camera_position(self, ego_x: float, ego_y: float, ego_heading: float) -> np.ndarray:
        """``float64[3]`` camera centre in the world."""
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        f = self.config.mount_forward_m
        return np.array([ego_x + f * c, ego_y + f * s, self.config.mount_height_m])

    def _rotation(self, ego_heading: float) -> np.ndarray:
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        sp, cp = self._sp, self._cp
        fwd = np.array([cp * c, cp * s, -sp])
        right = np.array([s, -c, 0.0])
        down = np.cross(fwd, right)
        return np.stack([right, down, fwd])

    def world_to_camera(self, ego_x: float, ego_y: float, ego_heading: float) -> np.ndarray:
        """``float64[4, 4]`` rigid transform world -> camera frame (x right, y down, z forward)."""
        R = self._rotation(ego_heading)
        C = self.camera_position(ego_x, ego_y, ego_heading)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ C
        return T

    def project(self, points_world: np.ndarray, pose: tuple[float, float, float]
                ) -> tuple[np.ndarray, np.ndarray]:
        """Project world points.

        Args:
            points_world: ``float[N, 3]``. pose: ``(ego_x, ego_y, ego_heading)``.
        Returns:
            ``uv float64[N, 2]`` continuous pixel coordinates (NaN where depth <= 0) and
            ``depth float64[N]`` (camera-frame z, metres).
        """
        T = self.world_to_camera(*pose)
        P = np.asarray(points_world, np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * P[:, 0] / z + self.cx, self.fy * P[:, 1] / z + self.cy], 1)
        uv[z <= 0] = np.nan
        return uv, z.copy()

    def project_boxes(self, ego_x: float, ego_y: float, ego_heading: float, agents: AgentArrays
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Image boxes of the agents' full 3-D boxes (8 corners, edges clipped at the near plane).

        Returns:
            ``boxes float32[N, 4]`` xyxy clipped to the image and ``valid bool[N]`` (False when
            the box is entirely behind the near plane or outside the image). It ignores
            occlusion and the ``far_m`` limit; compare with :attr:`CameraFrame.boxes`.
        """
        n = len(agents)
        out = np.zeros((n, 4), np.float32)
        if n == 0:
            return out, np.zeros(0, bool)
        T = self.world_to_camera(ego_x, ego_y, ego_heading)
        fp = agents.corners()
        hgt = np.asarray(agents.height, np.float64)
        pts = np.concatenate([np.dstack([fp, np.zeros((n, 4))]),
                              np.dstack([fp, np.repeat(hgt[:, None], 4, 1)])], 1)
        cam = pts @ T[:3, :3].T + T[:3, 3]
        near = self.config.near_m
        P, Q = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]
        cross = (P[..., 2] - near) * (Q[..., 2] - near) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (near - P[..., 2]) / (Q[..., 2] - P[..., 2])
        inter = P + np.where(cross, t, 0.0)[..., None] * (Q - P)
        allp = np.concatenate([cam, inter], 1)
        ok = np.concatenate([cam[..., 2] >= near, cross], 1)
        z = np.where(ok, allp[..., 2], 1.0)
        u = np.where(ok, self.fx * allp[..., 0] / z + self.cx, np.nan)
        v = np.where(ok, self.fy * allp[..., 1] / z + self.cy, np.nan)
        anyok = ok.any(1)
        with np.errstate(invalid="ignore"):
            u0 = np.where(anyok, np.nanmin(np.where(anyok[:, None], u, 0), 1), 0)
            u1 = np.where(anyok, np.nanmax(np.where(anyok[:, None], u, 0), 1), 0)
            v0 = np.where(anyok, np.nanmin(np.where(anyok[:, None], v, 0), 1), 0)
            v1 = np.where(anyok, np.nanmax(np.where(anyok[:, None], v, 0), 1), 0)
        b = np.stack([np.clip(u0, 0, self.W), np.clip(v0, 0, self.H),
                      np.clip(u1, 0, self.W), np.clip(v1, 0, self.H)], 1)
        valid = anyok & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
        out[:] = b
        out[~valid] = 0
        return out, valid

    def project_box(self, ego_x: float, ego_y: float, ego_heading: float, agents: AgentArrays,
                    index: int) -> np.ndarray | None:
        """``float32[4]`` xyxy of agent row ``index``'s projected 3-D box; None if not in view."""
        sub = AgentArrays(**{k: np.asarray(getattr(agents, k))[index:index + 1]
                             for k in ("ids", "kind", "xy", "heading", "length", "width",
                                       "height", "color", "speed")})
        b, ok = self.project_boxes(ego_x, ego_y, ego_heading, sub)
        return b[0] if ok[0] else None

    # ------------------------------------------------------------------ setup
    def _prepare_ground(self) -> None:
        cfg, H, W = self.config, self.H, self.W
        u = (np.arange(W) + 0.5 - self.cx) / self.fx
        v = (np.arange(H) + 0.5 - self.cy) / self.fy
        X, Y = np.meshgrid(u, v)
        sp, cp = self._sp, self._cp
        # ray = x*right + y*down + forward, in the ego frame (fwd, left, up)
        r_fwd = -Y * sp + cp
        r_left = -X
        r_up = -Y * cp - sp
        norm = np.sqrt(r_fwd ** 2 + r_left ** 2 + r_up ** 2)
        self._sky_s = np.clip(np.arcsin(np.clip(r_up / norm, -1, 1)) / (math.pi / 2.5), 0, 1) ** 0.6
        row_up = r_up[:, 0]
        ground_row = row_up < -1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ground_row[:, None], cfg.mount_height_m / -r_up, np.inf)
        a, b = t * r_fwd, t * r_left
        with np.errstate(invalid="ignore"):
            d = np.sqrt(a ** 2 + b ** 2)
        d[~ground_row] = np.inf
        far = cfg.far_m
        row_min = d.min(1)
        sample_row = ground_row & (row_min <= far)
        rows = np.flatnonzero(sample_row)
        self._sky_rows_end = int(rows[0]) if len(rows) else H   # rows >= this are sampled ground
        # clipmap levels
        S = cfg.texture_window_px
        base = cfg.ground_res_m
        cover0 = (0.375 * S - 2) * base
        n_levels = 1
        while cover0 * 2 ** (n_levels - 1) < far and n_levels < 12:
            n_levels += 1
        self._levels = [_Level(base * 2 ** k, (S // 4) * base * 2 ** k) for k in range(n_levels)]
        s0 = self._sky_rows_end
        self._bands: list[tuple[int, int, int]] = []
        if s0 < H:
            ag, bg, dg = a[s0:], b[s0:], d[s0:]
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
            # keep bands monotone (coarser towards the horizon)
            row_lvl = np.maximum.accumulate(row_lvl[::-1])[::-1]
            start = 0
            for r in range(1, len(row_lvl) + 1):
                if r == len(row_lvl) or row_lvl[r] != row_lvl[start]:
                    self._bands.append((int(row_lvl[start]), s0 + start, s0 + r))
                    start = r
            w = np.clip(dg / far, 0, 1) ** 2
            foggy = np.flatnonzero(w.max(1) >= 1.0 / 512)
            n_fog = int(foggy[-1] + 1) if len(foggy) else 0
            self._fog_rows = n_fog                                   # rows s0 .. s0 + n_fog
            self._fog_w = np.ascontiguousarray(w[:n_fog].astype(np.float32))
            self._fog_1w = np.ascontiguousarray((1 - w[:n_fog]).astype(np.float32))
            # ground point (forward, left) of every ground pixel, relative to the camera
            self._ab = np.ascontiguousarray(np.dstack([ag, bg]).astype(np.float32))
        self._ground_row = ground_row

    def _prepare_static(self) -> None:
        sc = self.scene
        fps = np.asarray(sc.building_footprints, np.float64).reshape(-1, 4, 2).copy()
        if len(fps):
            area = 0.5 * np.sum(fps[:, :, 0] * np.roll(fps[:, :, 1], -1, 1)
                                - np.roll(fps[:, :, 0], -1, 1) * fps[:, :, 1], axis=1)
            fps[area < 0] = fps[area < 0][:, ::-1]
        nb = len(fps)
        self._b_fp = fps
        self._b_h = np.asarray(sc.building_heights, np.float64).reshape(-1)
        cols = np.asarray(sc.building_colors, np.float64).reshape(-1, 3)
        self._b_side = cols
        self._b_top = cols * 0.55 + 40.0
        self._b_ctr = fps.mean(1) if nb else np.zeros((0, 2))
        self._b_rad = (np.linalg.norm(fps - self._b_ctr[:, None], axis=2).max(1)
                       if nb else np.zeros(0))
        self._b_pts = _prism_points(fps, np.zeros(nb), self._b_h)
        layers = []
        for layer, polys in sc.ground_layers():
            polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in polys if len(p) >= 3]
            if not polys:
                continue
            verts = np.concatenate(polys)
            starts = np.cumsum([0] + [len(p) for p in polys])
            bb = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()]
                           for p in polys])
            layers.append((layer, verts, starts, bb))
        self._layers = layers

    # ------------------------------------------------------------------ lighting
    def _lighting(self, tod: float) -> _Light:
        if self._light is not None and self._light_key == tod:
            return self._light
        t = float(np.clip(tod, 5.0, 21.0))
        elev = math.radians(60.0) * math.sin(math.pi * (t - 6.0) / 14.0)
        elev = max(elev, math.radians(2.0))
        az = -math.pi * (t - 6.0) / 14.0          # east (0) -> south (-pi/2) -> west (-pi)
        ce = math.cos(elev)
        sun = np.array([ce * math.cos(az), ce * math.sin(az), math.sin(elev)])
        se = math.sin(elev)
        warm = 1.0 - min(1.0, se / math.sin(math.radians(32.0)))
        if t < 13.0:
            warm *= 0.6
        bright = 0.5 + 0.5 * min(1.0, se / math.sin(math.radians(38.0)))
        gain = bright * np.array([1 + 0.10 * warm, 1 - 0.04 * warm, 1 - 0.24 * warm])
        zen = (1 - warm) * np.array([66.0, 126, 208]) + warm * np.array([62.0, 80, 142])
        hor = (1 - warm) * np.array([182.0, 208, 232]) + warm * np.array([238.0, 168, 116])
        s = self._sky_s[..., None]
        sky = (hor * (1 - s) + zen * s) * gain
        haze = hor * gain
        sky[self._ground_row] = haze
        bgimg = np.clip(np.round(sky), 0, 255).astype(np.uint8)
        hz = np.clip(np.round(haze), 0, 255).astype(np.uint8)
        n_rows = self.H - self._sky_rows_end
        haze_rows = np.ascontiguousarray(np.broadcast_to(hz, (n_rows, self.W, 3)))
        ground = {k: tuple(int(v) for v in np.clip(np.round(np.array(c) * gain), 0, 255))
                  for k, c in GROUND_COLORS.items()}
        amb, dif = 0.6, 0.55
        # building face colours (lit, before fog): sides by their normal, roof by the elevation
        b_fcol = np.empty((len(self._b_fp), 5, 3))
        if len(self._b_fp):
            nrm = _normals(self._b_fp)
            shade = (amb + dif * np.maximum(nrm @ sun[:2], 0.0)) / (amb + dif * se)
            b_fcol[:, :4] = self._b_side[:, None] * shade[..., None]
            b_fcol[:, 4] = self._b_top
        b_fcol *= gain
        self._light = _Light(sun=sun, ambient=amb, diffuse=dif, gain=gain, haze=haze,
                             background=bgimg, haze_rows=haze_rows, ground=ground,
                             b_fcol=b_fcol, key=tod)
        self._light_key = tod
        return self._light

    # ------------------------------------------------------------------ ground
    def _update_level(self, lv: _Level, cxw: float, cyw: float, light: _Light) -> None:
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
        for layer, verts, starts, bb in self._layers:
            hit = np.flatnonzero((bb[:, 0] < x1) & (bb[:, 2] > ox)
                                 & (bb[:, 1] < oy) & (bb[:, 3] > y0))
            if len(hit) == 0:
                continue
            color = light.ground.get(layer, (255, 0, 255))
            px = ((verts[:, 0] - ox) / res - 0.5) * _ONE
            py = ((oy - verts[:, 1]) / res - 0.5) * _ONE
            P = np.round(np.clip(np.stack([px, py], 1), -2e8, 2e8)).astype(np.int32)
            for i in hit:   # one call per polygon: fillPoly is even-odd where polygons overlap
                cv2.fillPoly(tex, [P[starts[i]:starts[i + 1]]], color, cv2.LINE_AA, _SHIFT)
        lv.key, lv.ox, lv.oy, lv.light_key = key, ox, oy, light.key

    def _background(self, cam: np.ndarray, c: float, s: float, light: _Light) -> np.ndarray:
        img = light.background.copy()
        s0 = self._sky_rows_end
        if s0 >= self.H:
            return img
        grass = light.ground[GROUND_GRASS]
        for level, r0, r1 in self._bands:
            lv = self._levels[level]
            self._update_level(lv, cam[0], cam[1], light)
            res = lv.res
            # ground point (a, b) relative to the camera -> texel coordinates of this level
            M = np.array([[c / res, -s / res, (cam[0] - lv.ox) / res - 0.5],
                          [-s / res, -c / res, (lv.oy - cam[1]) / res - 0.5]])
            maps = cv2.transform(self._ab[r0 - s0:r1 - s0], M)
            cv2.remap(lv.tex, maps, None, cv2.INTER_LINEAR, dst=img[r0:r1],
                      borderMode=cv2.BORDER_CONSTANT, borderValue=grass)
        if self._fog_rows:
            f1 = s0 + self._fog_rows
            img[s0:f1] = cv2.blendLinear(img[s0:f1], light.haze_rows[:self._fog_rows],
                                         self._fog_1w, self._fog_w)
        return img

    # ------------------------------------------------------------------ objects
    def _cull(self, pts: np.ndarray, R: np.ndarray, tvec: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """View-frustum test of prisms (world corners ``pts[N, 8, 3]``): an object is culled when
        all its corners are outside one of the 5 planes (near, left, right, top, bottom).

        Returns ``keep bool[N]`` and the camera-frame corners ``float[N, 8, 3]``."""
        P = pts @ R.T + tvec
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        tx, ty = z * self._tan_x, z * self._tan_y
        q = np.empty((len(P), 5, 8), bool)               # outside plane k, per corner
        np.less(z, self.config.near_m, out=q[:, 0])
        np.less(tx, x, out=q[:, 1])
        np.less(x, -tx, out=q[:, 2])
        np.less(ty, y, out=q[:, 3])
        np.less(y, -ty, out=q[:, 4])
        return ~q.all(2).any(1), P

    def _agent_parts(self, agents: AgentArrays, sel: np.ndarray, pc: np.ndarray, R: np.ndarray,
                     tvec: np.ndarray, first_obj: int) -> tuple[np.ndarray, ...]:
        """Boxes making up the selected agents (templates in ``_TPL``, see the module docstring).

        Args:
            sel: agent rows. pc: ``float[n, 8, 3]`` camera-frame corners of their full boxes.
        Returns:
            footprints ``[P, 4, 2]``, camera corners ``[P, 8, 3]``, z0, z1 ``[P]``, side and
            top colours ``[P, 3]``, object index ``[P]``.
        """
        kind = np.asarray(agents.kind)[sel]
        Hh = np.asarray(agents.height, np.float64)[sel]
        depth = np.maximum(pc[:, :, 2].sum(1) * 0.125, self.config.near_m)
        detailed = self.fy * Hh / depth >= self.config.detail_px
        typ = np.where(~detailed, 0, np.where(kind == PEDESTRIAN, 3, np.where(Hh > 2.4, 2, 1)))
        cnt = _TPL_COUNT[typ]
        rep = np.repeat(np.arange(len(sel)), cnt)
        first = np.cumsum(cnt) - cnt
        row = _TPL_START[typ][rep] + np.arange(len(rep)) - first[rep]
        tpl = _TPL[row]
        ag = sel[rep]
        hd = np.asarray(agents.heading, np.float64)[ag]
        L = np.asarray(agents.length, np.float64)[ag]
        h = Hh[rep]
        xy = np.asarray(agents.xy, np.float64)[ag]
        c, s = np.cos(hd), np.sin(hd)
        off = tpl[:, 0] * L
        xy = xy + (off * c)[:, None] * _EX + (off * s)[:, None] * _EY
        fp = _corners(xy[:, 0], xy[:, 1], c, s, tpl[:, 1] * L,
                      tpl[:, 2] * np.asarray(agents.width, np.float64)[ag])
        z0, z1 = tpl[:, 3] * h, tpl[:, 4] * h
        col = np.asarray(agents.color, np.float64)[ag]
        ms, mt = tpl[:, 5].astype(np.intp), tpl[:, 6].astype(np.intp)
        side = _MIX_A[ms, None] * col + _MIX_B[ms]
        top = _MIX_A[mt, None] * col + _MIX_B[mt]
        skin = ms == 3
        if skin.any():
            sk = _SKIN[np.asarray(agents.ids)[ag[skin]] % len(_SKIN)]
            side[skin] = sk
            top[skin] = sk
        pcs = _prism_points(fp, z0, z1) @ R.T + tvec
        return fp, pcs, z0, z1, side, top, first_obj + rep

    def render(self, ego_x: float, ego_y: float, ego_heading: float, agents: AgentArrays,
               time_of_day_h: float) -> CameraFrame:
        """Render one frame from the ego pose.

        Args:
            ego_x, ego_y: ego centre (m). ego_heading: radians. agents: every other road user.
            time_of_day_h: hours, 8.0 .. 19.0 intended (values are clamped to 5 .. 21).
        Returns:
            :class:`CameraFrame` (image ``uint8[H,W,3]``, instance ``int32[H,W]``, boxes ...).
        """
        cfg, H, W = self.config, self.H, self.W
        light = self._lighting(float(time_of_day_h))
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        sp, cp = self._sp, self._cp
        R = np.array([[s, -c, 0.0], [-sp * c, -sp * s, -cp], [cp * c, cp * s, -sp]])
        f = cfg.mount_forward_m
        cam = np.array([ego_x + f * c, ego_y + f * s, cfg.mount_height_m])
        tvec = -R @ cam
        img = self._background(cam, c, s, light)

        # ---- culling: distance first, then the view frustum on the 8 corners of each prism
        if len(self._b_fp):
            bd = np.hypot(self._b_ctr[:, 0] - cam[0], self._b_ctr[:, 1] - cam[1]) - self._b_rad
            bidx = (bd <= cfg.far_m).nonzero()[0]
        else:
            bidx = np.zeros(0, np.intp)
        if len(agents):
            ids_all = np.asarray(agents.ids)
            if ids_all.min() < 1 or ids_all.max() > 2 ** 31 - 1:
                raise ValueError("agent ids must be in 1 .. 2**31-1 for the int32 instance buffer")
            axy = np.asarray(agents.xy, np.float64)
            a_h = np.asarray(agents.height, np.float64)
            a_rad = 0.5 * np.hypot(agents.length, agents.width)
            dx, dy = axy[:, 0] - cam[0], axy[:, 1] - cam[1]
            margin = a_rad + (cam[2] + a_h) * self._tan_p
            pre = ((dx * c + dy * s > -margin)
                   & (dx * dx + dy * dy <= (cfg.far_m + a_rad) ** 2)).nonzero()[0]
            ah = np.asarray(agents.heading, np.float64)[pre]
            a_fp = _corners(axy[pre, 0], axy[pre, 1], np.cos(ah), np.sin(ah),
                            np.asarray(agents.length, np.float64)[pre],
                            np.asarray(agents.width, np.float64)[pre])
            a_pts = _prism_points(a_fp, np.zeros(len(pre)), a_h[pre])
        else:
            pre = np.zeros(0, np.intp)
            a_fp = np.zeros((0, 4, 2))
            a_pts = np.zeros((0, 8, 3))
        nbi = len(bidx)
        pts = np.concatenate([self._b_pts[bidx], a_pts]) if len(pre) else self._b_pts[bidx]
        keep, pc_all = self._cull(pts, R, tvec)
        kb, ka = keep[:nbi], keep[nbi:]
        bsel, b_pc = bidx[kb], pc_all[:nbi][kb]
        asel, a_fp, a_pc = pre[ka], a_fp[ka], pc_all[nbi:][ka]
        nb, na = len(bsel), len(asel)
        if nb + na == 0:
            return self._finish(img, None, agents, asel)

        # ---- parts (boxes): buildings, then agents' boxes
        fps, pcs, z0s, z1s, sides, tops, objs = [], [], [], [], [], [], []
        if nb:
            fps.append(self._b_fp[bsel])
            pcs.append(b_pc)
            z0s.append(np.zeros(nb))
            z1s.append(self._b_h[bsel])
            objs.append(np.arange(nb))
        if na:
            pa = self._agent_parts(agents, asel, a_pc, R, tvec, nb)
            for lst, arr in zip((fps, pcs, z0s, z1s), pa[:4]):
                lst.append(arr)
            a_side, a_top = pa[4], pa[5]
            objs.append(pa[6])
        p_fp = np.concatenate(fps) if len(fps) > 1 else fps[0]
        pc = np.concatenate(pcs) if len(pcs) > 1 else pcs[0]
        z0 = np.concatenate(z0s) if len(z0s) > 1 else z0s[0]
        z1 = np.concatenate(z1s) if len(z1s) > 1 else z1s[0]
        p_obj = np.concatenate(objs) if len(objs) > 1 else objs[0]
        obj_fp = np.concatenate([self._b_fp[bsel], a_fp]) if na else self._b_fp[bsel]
        obj_ctr = (obj_fp[:, 0] + obj_fp[:, 1] + obj_fp[:, 2] + obj_fp[:, 3]) * 0.25
        obj_dist = np.hypot(obj_ctr[:, 0] - cam[0], obj_ctr[:, 1] - cam[1])
        obj_rad = np.concatenate([self._b_rad[bsel], a_rad[asel]]) if na else self._b_rad[bsel]
        n_obj = nb + na
        P = len(p_fp)

        # ---- visibility and colours of the 5 faces (4 sides, top) of every part
        nrm = _normals(p_fp)
        vis = np.empty((P, 5), bool)
        rel = cam[:2] - p_fp
        vis[:, :4] = rel[..., 0] * nrm[..., 0] + rel[..., 1] * nrm[..., 1] > 1e-9
        vis[:, 4] = cam[2] > z1
        fcol = np.empty((P, 5, 3))
        if nb:
            fcol[:nb] = light.b_fcol[bsel]
        if na:
            sun = light.sun
            shade = ((light.ambient + light.diffuse * np.maximum(nrm[nb:] @ sun[:2], 0.0))
                     / (light.ambient + light.diffuse * sun[2]))
            fcol[nb:, :4] = a_side[:, None] * shade[..., None]
            fcol[nb:, 4] = a_top
            fcol[nb:] *= light.gain
        pctr = (p_fp[:, 0] + p_fp[:, 1] + p_fp[:, 2] + p_fp[:, 3]) * 0.25
        fog = np.minimum(np.hypot(pctr[:, 0] - cam[0], pctr[:, 1] - cam[1]) / cfg.far_m, 1.0) ** 2
        fcol += fog[:, None, None] * (light.haze - fcol)
        np.minimum(fcol, 255.0, out=fcol)          # colours and haze are >= 0
        fcol = fcol.astype(np.uint8)

        # ---- projection (parts straddling the near plane are clipped face by face below)
        near = cfg.near_m
        zc = pc[..., 2]
        behind = zc < near
        straddle = behind.any(1)
        vis &= ~behind.all(1)[:, None]
        zs = np.where(behind, 1.0, zc)
        u = self.fx * pc[..., 0] / zs + (self.cx - 0.5)
        v = self.fy * pc[..., 1] / zs + (self.cy - 0.5)
        uvi = np.empty((P, 8, 2), np.int32)
        lim = 1e6 * _ONE
        np.rint(np.minimum(np.maximum(u * _ONE, -lim), lim), out=uvi[..., 0], casting="unsafe")
        np.rint(np.minimum(np.maximum(v * _ONE, -lim), lim), out=uvi[..., 1], casting="unsafe")
        # screen boxes (continuous coords) per object; straddling parts cover the whole image
        pb = np.empty((P, 4))
        pb[:, 0], pb[:, 1] = u.min(1) + 0.5, v.min(1) + 0.5
        pb[:, 2], pb[:, 3] = u.max(1) + 0.5, v.max(1) + 0.5
        pb[straddle] = (-1.0, -1.0, W + 1.0, H + 1.0)
        if P == n_obj:
            ob = pb
        else:
            ob = np.empty((n_obj, 4))
            ob[:, :2] = np.inf
            ob[:, 2:] = -np.inf
            np.minimum.at(ob[:, 0], p_obj, pb[:, 0])
            np.minimum.at(ob[:, 1], p_obj, pb[:, 1])
            np.maximum.at(ob[:, 2], p_obj, pb[:, 2])
            np.maximum.at(ob[:, 3], p_obj, pb[:, 3])

        # ---- painter's order: objects, then the boxes of an object by height distance
        rank, over = self._order(obj_fp, obj_dist, obj_rad, ob, cam)
        zkey = np.maximum(z0 - cam[2], 0.0) + np.maximum(cam[2] - z1, 0.0)
        part_order = np.lexsort((-zkey, rank[p_obj]))
        sel = vis[part_order]
        sel[straddle[part_order]] = False
        pi, ki = np.nonzero(sel)
        f_part = part_order[pi]
        f_k = ki
        polys: list[np.ndarray] = list(uvi[f_part[:, None], _FACE_IDX[f_k]])
        st = straddle[part_order].nonzero()[0]
        if len(st):
            polys, f_part, f_k = self._merge_clipped(polys, pi * 8 + ki, f_part, f_k, st,
                                                     part_order, vis, pc)
        fb = np.zeros((H, W), np.int32)
        fill = cv2.fillConvexPoly
        for i, poly in enumerate(polys, 1):
            fill(fb, poly, i, cv2.LINE_8, _SHIFT)
        paint = _Paint(fb=fb, polys=polys, f_part=f_part, f_col=fcol[f_part, f_k], p_obj=p_obj,
                       nb=nb, na=na, rank=rank, over=over, obj_dist=obj_dist, obj_box=ob)
        return self._finish(img, paint, agents, asel)

    def _merge_clipped(self, polys: list, f_key: np.ndarray, f_part: np.ndarray,
                       f_k: np.ndarray, st: np.ndarray, part_order: np.ndarray, vis: np.ndarray,
                       pc: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
        """Near-clip the visible faces of straddling parts and merge them into the face list."""
        near = self.config.near_m
        ex_polys, ex_part, ex_k, ex_key = [], [], [], []
        for j in st:
            p = part_order[j]
            for k in np.flatnonzero(vis[p]):
                poly = _clip_near(pc[p, _FACE_IDX[k]], near)
                if poly is None:
                    continue
                pu = self.fx * poly[:, 0] / poly[:, 2] + self.cx - 0.5
                pv = self.fy * poly[:, 1] / poly[:, 2] + self.cy - 0.5
                q = np.rint(np.clip(np.stack([pu, pv], 1), -1e6, 1e6) * _ONE).astype(np.int32)
                ex_polys.append(q)
                ex_part.append(p)
                ex_k.append(k)
                ex_key.append(j * 8 + k)
        if not ex_polys:
            return polys, f_part, f_k
        polys = polys + ex_polys
        f_part = np.concatenate([f_part, np.array(ex_part, np.intp)])
        f_k = np.concatenate([f_k, np.array(ex_k, np.intp)])
        f_key = np.concatenate([f_key, np.array(ex_key, np.intp)])
        o = np.argsort(f_key, kind="stable")
        return [polys[i] for i in o], f_part[o], f_k[o]

    def _order(self, fp: np.ndarray, dist: np.ndarray, rad: np.ndarray, ob: np.ndarray,
               cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Painting rank per object (0 first) and the screen-box overlap matrix ``bool[n, n]``.

        Objects are first ordered far to near by centre distance ``dist``. That order is right
        for every pair whose distance ranges ``dist -/+ rad`` are disjoint, so only the other
        screen-overlapping pairs are checked with :func:`_sat_front`; if one of them disagrees,
        all overlapping pairs are resolved and topologically sorted."""
        n = len(fp)
        rank = np.empty(n, np.intp)
        rank[np.lexsort((np.arange(n), -dist))] = np.arange(n)
        obc = np.minimum(np.maximum(ob, -1.0), self._box_lim)
        x0, y0, x1, y1 = obc[:, 0], obc[:, 1], obc[:, 2], obc[:, 3]
        over = ((x0[:, None] < x1[None, :]) & (x0[None, :] < x1[:, None])
                & (y0[:, None] < y1[None, :]) & (y0[None, :] < y1[:, None]))
        np.fill_diagonal(over, False)
        I, J = np.nonzero(over)
        m = I < J
        I, J = I[m], J[m]
        lo, hi = dist - rad, dist + rad
        amb = (lo[I] < hi[J]) & (lo[J] < hi[I])
        if not amb.any():
            return rank, over
        front, back = _sat_front(fp, I[amb], J[amb], dist, cam)
        if len(front) == 0 or (rank[back] < rank[front]).all():
            return rank, over
        front, back = _sat_front(fp, I, J, dist, cam)
        cnt_l = np.bincount(front, minlength=n).tolist()
        succ: list[list[int]] = [[] for _ in range(n)]
        for b_, f_ in zip(back.tolist(), front.tolist()):
            succ[b_].append(f_)
        dl = dist.tolist()
        heap = [(-dl[i], i) for i in range(n) if cnt_l[i] == 0]
        heapq.heapify(heap)
        done = [False] * n
        k = 0
        while k < n:
            if not heap:   # a cycle (only from conservative screen boxes): break it far first
                i = max((j for j in range(n) if not done[j]), key=lambda j: (dl[j], -j))
            else:
                _, i = heapq.heappop(heap)
                if done[i]:
                    continue
            done[i] = True
            rank[i] = k
            k += 1
            for j in succ[i]:
                cnt_l[j] -= 1
                if cnt_l[j] == 0 and not done[j]:
                    heapq.heappush(heap, (-dl[j], j))
        return rank, over

    def _finish(self, img: np.ndarray, paint: "_Paint | None", agents: AgentArrays,
                asel: np.ndarray) -> CameraFrame:
        H, W, cfg = self.H, self.W, self.config
        frame = CameraFrame(image=img, instance=np.zeros((H, W), np.int32),
                            boxes=np.zeros((0, 4), np.float32), box_ids=np.zeros(0, np.int64),
                            box_class=np.zeros(0, np.int64),
                            visible_fraction=np.zeros(0, np.float32),
                            box_distance=np.zeros(0, np.float32))
        if paint is None or not paint.polys:
            return frame
        fb = paint.fb
        nf = len(paint.polys)
        # colours: one 32-bit gather per pixel (RGBA packed), then masked copy
        c4 = np.zeros((nf + 1, 4), np.uint8)
        c4[1:, :3] = paint.f_col
        packed = np.take(c4.view(np.uint32).reshape(-1), fb).view(np.uint8).reshape(H, W, 4)
        cv2.copyTo(cv2.cvtColor(packed, cv2.COLOR_RGBA2RGB), (fb > 0).view(np.uint8), img)
        nb, na = paint.nb, paint.na
        if na == 0:
            return frame
        f_obj = paint.p_obj[paint.f_part]
        slot_lut = np.zeros(nf + 1, np.int32)            # face -> agent slot 1..na (0: none)
        slot_lut[1:] = np.where(f_obj >= nb, f_obj - nb + 1, 0)
        ids = np.zeros(na + 1, np.int32)
        ids[1:] = np.asarray(agents.ids)[asel]
        frame.instance = np.take(ids[slot_lut], fb)
        # per-agent pixel counts and tight boxes, on the agent pixels only
        pix = frame.instance.reshape(-1).nonzero()[0]
        if len(pix) == 0:
            return frame
        sl = slot_lut.take(fb.reshape(-1).take(pix))
        r = pix // W
        cc = pix - r * W
        counts = np.bincount(sl, minlength=na + 1)
        present = counts[1:].nonzero()[0] + 1
        rows = np.zeros((na + 1) * H, bool)
        cols = np.zeros((na + 1) * W, bool)
        rows[sl * H + r] = True
        cols[sl * W + cc] = True
        rp = rows.reshape(na + 1, H)[present]
        cp = cols.reshape(na + 1, W)[present]
        r0 = rp.argmax(1)
        r1 = H - rp[:, ::-1].argmax(1)
        c0 = cp.argmax(1)
        c1 = W - cp[:, ::-1].argmax(1)
        keep = (c1 - c0 >= cfg.min_box_px) & (r1 - r0 >= cfg.min_box_px)
        present, r0, r1, c0, c1 = present[keep], r0[keep], r1[keep], c0[keep], c1[keep]
        frac = np.ones(len(present))
        # silhouettes only for agents that something painted later overlaps on screen
        objs = present - 1 + nb
        later = paint.over[objs] & (paint.rank[None, :] > paint.rank[objs][:, None])
        need = later.any(1).nonzero()[0]
        if len(need):
            scratch = self._scratch
            fill = cv2.fillConvexPoly
            for q in need:
                o = objs[q]
                bx = paint.obj_box[o]
                xa = int(max(0, math.floor(bx[0]) - 2))
                xb = int(min(W, math.ceil(bx[2]) + 2))
                ya = int(max(0, math.floor(bx[1]) - 2))
                yb = int(min(H, math.ceil(bx[3]) + 2))
                scratch[ya:yb, xa:xb] = 0
                for fi in np.flatnonzero(f_obj == o):
                    fill(scratch, paint.polys[fi], 1, cv2.LINE_8, _SHIFT)
                sil = int(np.count_nonzero(scratch[ya:yb, xa:xb]))
                frac[q] = counts[present[q]] / max(sil, 1)
        frac = np.minimum(frac, 1.0)
        keep = frac >= cfg.min_visible_fraction
        present, r0, r1, c0, c1, frac = (present[keep], r0[keep], r1[keep], c0[keep], c1[keep],
                                         frac[keep])
        rows_sel = asel[present - 1]
        dist = paint.obj_dist[present - 1 + nb]
        aid = np.asarray(agents.ids)[rows_sel].astype(np.int64)
        o = np.lexsort((aid, dist))
        boxes = np.empty((len(o), 4), np.float32)
        boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3] = c0[o], r0[o], c1[o], r1[o]
        frame.boxes = boxes
        frame.box_ids = aid[o]
        frame.box_class = np.asarray(agents.kind)[rows_sel][o].astype(np.int64)
        frame.visible_fraction = frac[o].astype(np.float32)
        frame.box_distance = dist[o].astype(np.float32)
        return frame


@dataclass
class _Paint:
    fb: np.ndarray
    polys: list
    f_part: np.ndarray
    f_col: np.ndarray
    p_obj: np.ndarray
    nb: int
    na: int
    rank: np.ndarray
    over: np.ndarray
    obj_dist: np.ndarray
    obj_box: np.ndarray


def _prism_points(fp: np.ndarray, z0: np.ndarray, z1: np.ndarray) -> np.ndarray:
    """``float64[N, 8, 3]``: footprint ``fp[N, 4, 2]`` at ``z0`` (corners 0-3) and ``z1`` (4-7)."""
    n = len(fp)
    pts = np.empty((n, 8, 3))
    pts[:, :4, :2] = fp
    pts[:, 4:, :2] = fp
    pts[:, :4, 2] = np.asarray(z0)[:, None]
    pts[:, 4:, 2] = np.asarray(z1)[:, None]
    return pts


_FLIP = np.array([1.0, -1.0])
_NEXT = np.array([1, 2, 3, 0])
_EX = np.array([1.0, 0.0])
_EY = np.array([0.0, 1.0])
_SF = np.array([1.0, 1.0, -1.0, -1.0])
_SL = np.array([-1.0, 1.0, 1.0, -1.0])


def _corners(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray, length: np.ndarray,
             width: np.ndarray) -> np.ndarray:
    """Same as :func:`~ocdrive_env.world.scene.box_corners` (FR, FL, RL, RR), from cos/sin."""
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = (c * hl)[:, None], (s * hl)[:, None]
    lx, ly = (-s * hw)[:, None], (c * hw)[:, None]
    out = np.empty((len(x), 4, 2))
    out[..., 0] = x[:, None] + fx * _SF + lx * _SL
    out[..., 1] = y[:, None] + fy * _SF + ly * _SL
    return out


def _normals(fp: np.ndarray) -> np.ndarray:
    """``float64[N, 4, 2]`` unit outward normals of the edges k -> k+1 of CCW quads ``fp``."""
    e = fp[:, (1, 2, 3, 0)] - fp
    n = np.empty_like(e)
    n[..., 0], n[..., 1] = e[..., 1], -e[..., 0]
    n /= np.maximum(np.sqrt(n[..., 0] ** 2 + n[..., 1] ** 2), 1e-12)[..., None]
    return n


def _sat_front(fp: np.ndarray, I: np.ndarray, J: np.ndarray, dist: np.ndarray, cam: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Which object of each pair (I, J) of convex ground footprints ``fp[n, 4, 2]`` is in front.

    If an edge normal of either quad separates them, the one on the camera's side of the
    separating line is never behind the other along any ray from the camera (for prisms
    standing on the ground); if the camera lies between them, neither can hide the other. Pairs
    whose footprints intersect fall back to centre distance.

    Returns ``(front, back)`` index arrays, one entry per related pair.
    """
    Q = fp[np.concatenate([I, J])]                                      # (2p, 4, 2) corners
    nrm = (Q.take(_NEXT, 1) - Q)[..., ::-1] * _FLIP                     # (2p, 4, 2) normals
    p = len(I)
    Qp = np.concatenate([Q[:p], Q[p:]], 1)                              # (p, 8, 2)
    proj = np.matmul(np.concatenate([nrm[:p], nrm[p:]], 1), Qp.transpose(0, 2, 1))
    proj = proj.transpose(2, 1, 0)                                      # (corner, axis, p)
    amin = np.minimum(np.minimum(proj[0], proj[1]), np.minimum(proj[2], proj[3]))
    amax = np.maximum(np.maximum(proj[0], proj[1]), np.maximum(proj[2], proj[3]))
    bmin = np.minimum(np.minimum(proj[4], proj[5]), np.minimum(proj[6], proj[7]))
    bmax = np.maximum(np.maximum(proj[4], proj[5]), np.maximum(proj[6], proj[7]))
    c = np.concatenate([nrm[:p], nrm[p:]], 1) @ cam[:2]
    c = c.T
    a_low = amax < bmin - 1e-6
    sep = a_low | (bmax < amin - 1e-6)
    first = np.argmax(sep, 0)
    ar = np.arange(len(I))
    has, al, c_ = sep[first, ar], a_low[first, ar], c[first, ar]
    lo_max = np.where(al, amax[first, ar], bmax[first, ar])   # max of the low-side object
    hi_min = np.where(al, bmin[first, ar], amin[first, ar])   # min of the high-side object
    # +1 if the low-side object is in front, -1 if the high-side one, 0 if neither can hide
    low_front = np.where(c_ <= lo_max, 1, np.where(c_ >= hi_min, -1, 0))
    rel = np.where(has, np.where(al, low_front, -low_front), np.where(dist[I] <= dist[J], 1, -1))
    m = rel != 0
    front = np.where(rel > 0, I, J)[m]
    back = np.where(rel > 0, J, I)[m]
    return front, back


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a planar polygon ``float[k, 3]`` (camera frame) to z >= near."""
    out = []
    k = len(poly)
    for i in range(k):
        P, Q = poly[i], poly[(i + 1) % k]
        pin, qin = P[2] >= near, Q[2] >= near
        if pin:
            out.append(P)
        if pin != qin:
            t = (near - P[2]) / (Q[2] - P[2])
            out.append(P + t * (Q - P))
    if len(out) < 3:
        return None
    return np.array(out)


# ---------------------------------------------------------------------- demo and benchmark
def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def make_demo_scene(length_m: float = 400.0, seed: int = 0) -> StaticScene:
    """A straight east-west road (two lanes each way, markings, a zebra crossing at x = 60 m),
    sidewalks, and a row of buildings on each side. The road runs from x = -50 to ``length_m``."""
    rng = np.random.default_rng(seed)
    x0, x1 = -50.0, length_m
    lw = 3.5
    roads = [_rect(x0, -2 * lw, x1, 2 * lw)]
    sidewalks = [_rect(x0, 2 * lw, x1, 2 * lw + 3), _rect(x0, -2 * lw - 3, x1, -2 * lw)]
    yellow = [_rect(x0, 0.06, x1, 0.2), _rect(x0, -0.2, x1, -0.06)]
    white = [_rect(x0, 2 * lw - 0.3, x1, 2 * lw - 0.15),
             _rect(x0, -2 * lw + 0.15, x1, -2 * lw + 0.3)]
    for x in np.arange(x0, x1, 9.0):
        for y in (lw, -lw):
            white.append(_rect(x, y - 0.07, x + 3.0, y + 0.07))
    stripes = [_rect(58.0, y - 0.25, 62.0, y + 0.25) for y in np.arange(-6.5, 6.6, 1.0)]
    fps, hts, cols = [], [], []
    palette = np.array([[176, 164, 148], [150, 120, 100], [190, 190, 180], [120, 110, 120],
                        [200, 180, 150], [140, 150, 160], [170, 100, 80]])
    for side in (1, -1):
        x = x0
        while x < x1 - 10:
            w = rng.uniform(10, 24)
            dpt = rng.uniform(10, 16)
            y_in = side * (2 * lw + 3 + 1.5)
            y_out = y_in + side * dpt
            fps.append(_rect(x, min(y_in, y_out), x + w, max(y_in, y_out)))
            hts.append(rng.uniform(6, 25))
            cols.append(palette[rng.integers(len(palette))])
            x += w + rng.uniform(2, 6)
    return StaticScene(
        bounds=(x0, -40.0, x1, 40.0), sidewalks=sidewalks, roads=roads, crosswalk_stripes=stripes,
        markings_white=white, markings_yellow=yellow, building_footprints=np.array(fps),
        building_heights=np.array(hts), building_colors=np.array(cols, np.uint8),
    )


def make_demo_agents(n: int = 40, x_min: float = 10.0, x_max: float = 110.0, seed: int = 0,
                     ped_fraction: float = 0.35) -> AgentArrays:
    """``n`` agents ahead of an ego at ``(0, -1.75)`` heading east on :func:`make_demo_scene`
    (all inside its field of view): vehicles in the four lanes between ``x_min`` and ``x_max``,
    pedestrians on the sidewalks (from 20 m) and on the zebra crossing."""
    rng = np.random.default_rng(seed)
    n_ped = int(round(n * ped_fraction))
    n_veh = n - n_ped
    lanes = np.array([-5.25, -1.75, 1.75, 5.25])
    vx = np.sort(rng.uniform(x_min, x_max, n_veh))
    vy = lanes[rng.integers(0, 4, n_veh)] + rng.uniform(-0.3, 0.3, n_veh)
    vh = np.where(vy > 0, math.pi, 0.0) + rng.uniform(-0.05, 0.05, n_veh)
    big = rng.random(n_veh) < 0.15
    vl = np.where(big, rng.uniform(8, 11, n_veh), rng.uniform(4.0, 5.0, n_veh))
    vw = np.where(big, 2.5, rng.uniform(1.7, 2.0, n_veh))
    vhh = np.where(big, rng.uniform(3.0, 3.5, n_veh), rng.uniform(1.4, 1.7, n_veh))
    px = rng.uniform(max(x_min, 20.0), max(x_max * 0.8, 21.0), n_ped)
    py = rng.choice([8.5, -8.5], n_ped) + rng.uniform(-1, 1, n_ped)
    cross = rng.random(n_ped) < 0.25
    px = np.where(cross, rng.uniform(58.5, 61.5, n_ped), px)
    py = np.where(cross, rng.uniform(-6.5, 6.5, n_ped), py)
    ph = rng.uniform(-math.pi, math.pi, n_ped)
    veh_cols = np.array([[200, 30, 30], [30, 60, 180], [230, 230, 230], [30, 30, 30],
                         [150, 150, 155], [220, 180, 30], [40, 130, 70]], np.uint8)
    ped_cols = np.array([[180, 40, 40], [40, 90, 170], [230, 200, 60], [60, 160, 90],
                         [200, 200, 200], [150, 60, 160]], np.uint8)
    return AgentArrays(
        ids=np.arange(1, n + 1, dtype=np.int64),
        kind=np.r_[np.full(n_veh, VEHICLE), np.full(n_ped, PEDESTRIAN)].astype(np.int64),
        xy=np.column_stack([np.r_[vx, px], np.r_[vy, py]]),
        heading=np.r_[vh, ph],
        length=np.r_[vl, rng.uniform(0.3, 0.45, n_ped)],
        width=np.r_[vw, rng.uniform(0.45, 0.6, n_ped)],
        height=np.r_[vhh, rng.uniform(1.55, 1.9, n_ped)],
        color=np.concatenate([veh_cols[rng.integers(len(veh_cols), size=n_veh)],
                              ped_cols[rng.integers(len(ped_cols), size=n_ped)]]),
        speed=np.r_[rng.uniform(3, 6, n_veh), rng.uniform(0.8, 1.5, n_ped)],
    )


def benchmark_render(n_frames: int = 200, config: CameraConfig = CameraConfig(),
                     single_thread: bool = True) -> dict:
    """Median render time on the demo scene, 40 agents in view, the ego driving at 20 km/h.

    The traffic (25 vehicles, 15 pedestrians, 10 to 110 m ahead) moves with the ego, so all 40
    agents stay inside the field of view while the ground and buildings scroll by.

    Returns a dict: ``median_ms``, ``p90_ms``, ``mean_ms``, ``mean_boxes`` (boxes per frame),
    ``agents_in_view`` (mean agents inside the frustum), ``frames``, ``size`` (H, W). With
    ``single_thread`` OpenCV runs on one thread meanwhile (restored afterwards).
    """
    scene = make_demo_scene(length_m=600.0)
    agents = make_demo_agents(40)
    cam = Camera(scene, config)
    old = cv2.getNumThreads()
    if single_thread:
        cv2.setNumThreads(1)
    try:
        cam.render(0.0, -1.75, 0.0, agents, 10.0)
        times, nbox, inview = [], [], []
        dx = (20 / 3.6) / 12.0
        for i in range(n_frames):
            a = AgentArrays(**{**agents.__dict__, "xy": agents.xy + [i * dx, 0.0]})
            t0 = time.perf_counter()
            fr = cam.render(i * dx, -1.75, 0.0, a, 10.0)
            times.append(time.perf_counter() - t0)
            nbox.append(len(fr.boxes))
            _, ok = cam.project_boxes(i * dx, -1.75, 0.0, a)
            inview.append(int(ok.sum()))
    finally:
        cv2.setNumThreads(old)
    ms = np.array(times) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "mean_ms": float(ms.mean()), "mean_boxes": float(np.mean(nbox)),
            "agents_in_view": float(np.mean(inview)), "frames": n_frames,
            "size": (config.height_px, config.width_px)}


if __name__ == "__main__":
    print(benchmark_render())
