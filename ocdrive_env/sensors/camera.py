"""Front camera: a deterministic software rasteriser on numpy, numba kernels and OpenCV (no display, no GPU).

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
1. **Light** (cached per time of day, :mod:`~ocdrive_env.sensors.lighting`): a sun path gives
   the sun direction, a brightness and a warm tint that scale every colour; the sky is a
   gradient from a horizon to a zenith colour.
2. **Ground** (per frame: one ``cv2.remap`` per mip band of image rows,
   :mod:`~ocdrive_env.sensors.ground`): the ground layers (grass, then
   ``StaticScene.ground_layers()`` in order: sidewalks, roads, crosswalk stripes, white and
   yellow markings) are rasterised into a *clipmap* of top-down textures centred on the camera
   (0.1, 0.2, 0.4 m per texel by default, as many levels as needed to cover ``far_m``). Memory
   is bounded whatever the size of the scene (``L * window**2 * 3`` bytes: 9 MiB by default,
   for a 600 m town as for a 1.5 km highway), and a level is re-rasterised (about 1 ms) only
   when the camera crosses a quarter of its window or the time of day changes, so a frame is a
   pure function of (pose, agents, time): no history. The ground fades quadratically into the
   horizon haze colour, reached at ``far_m``.
3. **Objects**: buildings (prisms) and agents within ``far_m`` and inside the view frustum
   (vectorised culling) become boxes (:mod:`~ocdrive_env.sensors.bodies`): a vehicle is a body
   plus a narrower glass cabin, a pedestrian is legs, torso and head; an agent less than
   ``detail_px`` (10) pixels high on screen is one box (level of detail). Faces are back-face
   culled, shaded by their orientation to the sun (Lambert + ambient, relative to the ground),
   fogged by distance, and clipped in camera space against the near plane (Sutherland-Hodgman)
   when a box straddles it, so objects beside or behind the camera make no artefacts (no
   wrap-around, no huge triangles).
   Occlusion is an exact painter's algorithm for objects standing on the ground with disjoint
   footprints (checked against a brute-force ray caster in the tests; agents whose footprints
   interpenetrate fall back to centre distance; :mod:`~ocdrive_env.sensors.raster`). Objects
   are ordered far to near by centre distance; for each pair whose screen boxes and distance
   ranges both overlap, a separating axis of their 2-D footprints tells which one is in front
   (the one on the camera's side of the separating line is never behind the other along any
   ray); if the distance order contradicts one of them, all overlapping pairs are
   topologically sorted instead (farthest first among the free ones). Within an object, its
   stacked boxes are painted by vertical distance to the camera height. Faces are filled with
   OpenCV's convex fill (1/16 px sub-pixel precision; compiled in
   :mod:`~ocdrive_env.sensors.polyfill`) into a face-index buffer; colours and
   instance ids are then looked up per pixel in one pass.
4. **Boxes** (:mod:`~ocdrive_env.sensors.frame`): from the instance buffer, the tight box of
   each agent's visible pixels; its visible fraction is visible pixels / pixels of its
   unoccluded silhouette. An agent gets a box iff the box is at least ``min_box_px`` pixels
   wide *and* high and its visible fraction is ``>= min_visible_fraction``. Boxes are sorted
   nearest first (horizontal distance from the camera to the agent centre, ties by id).
   OpenCV's polygon fill includes the pixels whose centre lies within about half a pixel of
   the polygon, so a box is typically 0.5 px larger on each side than the exact projection of
   the drawn shape; :meth:`Camera.project_boxes` gives the projection of the full 3-D box
   (which contains the detailed shape: the cabin and the head are narrower).

The instance buffer is ``int32``: 0 is background or static (ground, sky, buildings), other
values are agent ids, which therefore must be in ``1 .. 2**31 - 1``.

Run ``python -m experiments.bench_render`` (in a clone) for the render benchmark.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import IMAGE_SIDE_PX
from ocdrive_env.world.scene import AgentArrays, StaticScene

from .bodies import DARK_LAMP, agent_parts
from .depth import DEPTH_FAR_M, frame_depth, ground_depth
from .frame import CameraFrame, Paint, finish_frame
from .ground import GroundView
from .labels import GroundLabels, frame_labels
from .polyfill import fill_faces
from .lighting import GROUND_COLORS, Light, sun_light
from .raster import (BOX_EDGES, SHIFT, edge_normals, footprint_corners, frustum_cull, in_reach,
                     merge_clipped, object_boxes, ordered_faces, painter_order, prism_points, screen_corners)
from .shading import face_colours

__all__ = ["CameraConfig", "CameraFrame", "Camera", "GROUND_COLORS"]

MAX_AGENT_ID = 2 ** 31 - 1
"""Agent ids must fit the ``int32`` instance buffer (1 .. this)."""


def _check(name: str, value: float, ok: bool, accepted: str) -> None:
    if not ok:
        raise OCDriveError(f"CameraConfig.{name}={value!r} is out of range; accepted: {accepted}")


def _finite(v: object) -> bool:
    """A real, finite number (not a bool, not a string)."""
    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            and math.isfinite(float(v)))


@dataclass(frozen=True)
class CameraConfig:
    """Camera parameters (validated on construction; a bad value raises ``ValueError``).

    Attributes:
        height_px, width_px: image size, each 8..2048 (:data:`~ocdrive_env.spec.IMAGE_SIDE_PX`).
        fov_deg: horizontal field of view, in (10, 170) degrees.
        mount_height_m: camera height above the ground, in (0, 50].
        mount_forward_m: camera position ahead of the ego centre (the windshield), [-20, 20].
        pitch_deg: downward tilt (positive looks down), in [-60, 60].
        near_m, far_m: near clipping plane and view distance, 0 < near < far <= 10000.
            Objects farther than ``far_m`` are not drawn; the ground fades into haze at it.
        min_box_px: an agent gets a box only if its visible-pixel box is at least this many
            pixels wide *and* high (1..512). 3 boxes what these frames show legibly: a light
            head whose lit lamp covers 2x2 pixels (about 48 m away) is 3 pixels wide, as is a
            pedestrian 30 to 40 m away (with 4 it lost its box between 20 and 30 m, by where it
            fell on the pixel grid); the detector misses small boxes often (``detector``).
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
    min_box_px: int = 3
    min_visible_fraction: float = 0.15
    ground_res_m: float = 0.1
    texture_window_px: int = 1024
    detail_px: float = 10.0

    def __post_init__(self) -> None:
        lo, hi = IMAGE_SIDE_PX
        for name in ("height_px", "width_px"):
            v = getattr(self, name)
            _check(name, v, isinstance(v, (int, np.integer)) and lo <= v <= hi, f"integer {lo}..{hi}")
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


@dataclass
class _InView:
    """The objects of one frame that survived culling.

    ``bsel`` building rows, ``b_pc`` their camera-frame corners ``[nb, 8, 3]``; ``asel`` agent
    rows, ``a_fp`` their footprints ``[na, 4, 2]``, ``a_pc`` camera-frame corners, ``a_rad``
    ``[N]`` the bounding radius of every agent."""

    bsel: np.ndarray
    b_pc: np.ndarray
    asel: np.ndarray
    a_fp: np.ndarray
    a_pc: np.ndarray
    a_rad: np.ndarray | None


@dataclass
class _Parts:
    """The boxes (parts) of the objects in view: buildings first, then the agents' boxes.

    Per part ``[P]``: footprint ``fp [P, 4, 2]``, camera corners ``pc [P, 8, 3]``, ``z0``,
    ``z1``, object index ``obj``, ``role`` (:data:`~ocdrive_env.sensors.bodies.BODY` for
    buildings); the agents' part colours ``a_side``, ``a_top`` ``[P - nb, 3]``.
    Per object ``[nb + na]``: footprint ``obj_fp``, horizontal distance ``obj_dist`` from the
    camera and bounding radius ``obj_rad``; ``bsel`` the building rows."""

    fp: np.ndarray
    pc: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    obj: np.ndarray
    role: np.ndarray
    a_side: np.ndarray | None
    a_top: np.ndarray | None
    obj_fp: np.ndarray
    obj_dist: np.ndarray
    obj_rad: np.ndarray
    nb: int
    na: int
    bsel: np.ndarray


def _cat(arrays: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(arrays) if len(arrays) > 1 else arrays[0]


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
        self._side_norm = math.hypot(1.0, self._tan_x)   # |gradient| of x - z tan_x (camera frame)
        self._tan_y = (H / 2.0) / fx
        p = math.radians(cfg.pitch_deg)
        self._sp, self._cp = math.sin(p), math.cos(p)
        self._tan_p = abs(math.tan(p))
        self._view = np.array([self._cp, self._sp, self._tan_x, self._side_norm])   # for in_reach
        self._ground = GroundView(scene, cfg, (self.fx, self.fy, self.cx, self.cy), self._sp, self._cp)
        self._prepare_buildings()
        self._light_key: float | None = None
        self._light: Light | None = None
        self._scratch = np.zeros((H, W), np.uint8)
        self._box_lim = np.array([W + 1.0, H + 1.0, W + 1.0, H + 1.0])
        self._labels: GroundLabels | None = None     # the label clipmap, made by the first render(labels=True)
        self._depth_bg: np.ndarray | None = None     # the ground's depth, made by the first render(depth=True)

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
        P, Q = cam[:, BOX_EDGES[:, 0]], cam[:, BOX_EDGES[:, 1]]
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
    def _prepare_buildings(self) -> None:
        fps = np.asarray(self.scene.building_footprints, np.float64).reshape(-1, 4, 2).copy()
        if len(fps):
            area = 0.5 * np.sum(fps[:, :, 0] * np.roll(fps[:, :, 1], -1, 1)
                                - np.roll(fps[:, :, 0], -1, 1) * fps[:, :, 1], axis=1)
            fps[area < 0] = fps[area < 0][:, ::-1]
        nb = len(fps)
        self._b_fp = fps
        self._b_h = np.asarray(self.scene.building_heights, np.float64).reshape(-1)
        cols = np.asarray(self.scene.building_colors, np.float64).reshape(-1, 3)
        self._b_side = cols
        self._b_top = cols * 0.55 + 40.0
        self._b_ctr = fps.mean(1) if nb else np.zeros((0, 2))
        self._b_rad = (np.linalg.norm(fps - self._b_ctr[:, None], axis=2).max(1)
                       if nb else np.zeros(0))
        self._b_pts = prism_points(fps, np.zeros(nb), self._b_h)

    def _lighting(self, tod: float) -> Light:
        if self._light is not None and self._light_key == tod:
            return self._light
        g = self._ground
        self._light = sun_light(tod, g.sky_s, g.ground_row, g.sky_rows_end, self._b_fp, self._b_side,
                                self._b_top)
        self._light_key = tod
        return self._light

    # ------------------------------------------------------------------ one frame
    def render(self, ego_x: float, ego_y: float, ego_heading: float, agents: AgentArrays,
               time_of_day_h: float, labels: bool = False, depth: bool = False) -> CameraFrame:
        """Render one frame from the ego pose.

        Args:
            ego_x, ego_y: ego centre (m). ego_heading: radians. agents: every other road user.
            time_of_day_h: hours, 8.0 .. 19.0 intended (values are clamped to 5 .. 21).
            labels: also fill :attr:`CameraFrame.labels`, the semantic class of every pixel
                (:mod:`~ocdrive_env.sensors.labels`; the colours are the same either way).
            depth: also fill :attr:`CameraFrame.depth`, the camera-frame depth of every pixel's
                surface in metres, clipped at :data:`~ocdrive_env.sensors.depth.DEPTH_FAR_M`
                (:mod:`~ocdrive_env.sensors.depth`; the colours are the same either way).
        Returns:
            :class:`CameraFrame` (image ``uint8[H,W,3]``, instance ``int32[H,W]``, boxes ...).
        """
        frame, paint, cam, c, s = self._render(ego_x, ego_y, ego_heading, agents, time_of_day_h)
        if labels:
            if self._labels is None:
                self._labels = GroundLabels(self._ground)
            frame.labels = frame_labels(self._labels.labels(cam, c, s), paint, frame.instance, frame.lit_lamp,
                                        agents)
        if depth:
            if self._depth_bg is None:
                self._depth_bg = ground_depth(self._ground, self.fy, self.cy, self._sp, self._cp,
                                              self.config.mount_height_m, DEPTH_FAR_M)
            frame.depth = frame_depth(self._depth_bg, paint, (self.fx, self.fy, self.cx, self.cy), self.config.near_m,
                                      DEPTH_FAR_M)
        return frame

    def _render(self, ego_x: float, ego_y: float, ego_heading: float, agents: AgentArrays, time_of_day_h: float
                ) -> tuple[CameraFrame, Paint | None, np.ndarray, float, float]:
        """The frame, its faces (None: nothing drawn), the camera position and heading's (cos, sin)."""
        cfg = self.config
        light = self._lighting(float(time_of_day_h))
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        sp, cp = self._sp, self._cp
        R = np.array([[s, -c, 0.0], [-sp * c, -sp * s, -cp], [cp * c, cp * s, -sp]])
        f = cfg.mount_forward_m
        cam = np.array([ego_x + f * c, ego_y + f * s, cfg.mount_height_m])
        tvec = -R @ cam
        img = self._ground.background(cam, c, s, light)
        view = self._in_view(agents, cam, c, s, R, tvec)
        if len(view.bsel) + len(view.asel) == 0:
            return finish_frame(img, None, agents, view.asel, cfg, self._scratch), None, cam, c, s
        parts = self._parts(agents, view, cam, R, tvec)
        vis, fcol = self._face_colours(parts, cam, light)
        paint = self._rasterise(parts, vis, fcol, cam)
        return finish_frame(img, paint, agents, view.asel, cfg, self._scratch), paint, cam, c, s

    def _in_view(self, agents: AgentArrays, cam: np.ndarray, c: float, s: float, R: np.ndarray,
                 tvec: np.ndarray) -> _InView:
        """Culling: distance first, then the view frustum on the 8 corners of each prism."""
        cfg = self.config
        if len(self._b_fp):
            bidx = in_reach(self._b_ctr, self._b_h, self._b_rad, cam, c, s, float(cfg.far_m), -1.0, self._view)
        else:
            bidx = np.zeros(0, np.intp)
        pre, a_fp, a_pts, a_rad = self._agents_ahead(agents, cam, c, s)
        nbi = len(bidx)
        pts = np.concatenate([self._b_pts[bidx], a_pts]) if len(pre) else self._b_pts[bidx]
        keep, pc_all = frustum_cull(pts, R, tvec, self._tan_x, self._tan_y, cfg.near_m)
        kb, ka = keep[:nbi], keep[nbi:]
        return _InView(bsel=bidx[kb], b_pc=pc_all[:nbi][kb], asel=pre[ka], a_fp=a_fp[ka],
                       a_pc=pc_all[nbi:][ka], a_rad=a_rad)

    def _agents_ahead(self, agents: AgentArrays, cam: np.ndarray, c: float, s: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Agents not behind the camera and within ``far_m``: their rows ``[n]``, footprints
        ``[n, 4, 2]`` and prism corners ``[n, 8, 3]``, and every agent's bounding radius ``[N]``."""
        if not len(agents):
            return np.zeros(0, np.intp), np.zeros((0, 4, 2)), np.zeros((0, 8, 3)), None
        ids_all = np.asarray(agents.ids)
        if ids_all.min() < 1 or ids_all.max() > MAX_AGENT_ID:
            raise ValueError("agent ids must be in 1 .. 2**31-1 for the int32 instance buffer")
        axy = np.asarray(agents.xy, np.float64)
        a_h = np.asarray(agents.height, np.float64)
        a_rad = 0.5 * np.hypot(agents.length, agents.width)
        pre = in_reach(axy, a_h, a_rad, cam, c, s, float(self.config.far_m), self._tan_p, self._view)
        ah = np.asarray(agents.heading, np.float64)[pre]
        a_fp = footprint_corners(axy[pre, 0], axy[pre, 1], np.cos(ah), np.sin(ah),
                                 np.asarray(agents.length, np.float64)[pre],
                                 np.asarray(agents.width, np.float64)[pre])
        return pre, a_fp, prism_points(a_fp, np.zeros(len(pre)), a_h[pre]), a_rad

    def _parts(self, agents: AgentArrays, view: _InView, cam: np.ndarray, R: np.ndarray,
               tvec: np.ndarray) -> _Parts:
        """The boxes of the objects in view: one per building, then the agents' boxes."""
        bsel, asel = view.bsel, view.asel
        nb, na = len(bsel), len(asel)
        fps, pcs, z0s, z1s, objs, roles = [], [], [], [], [], []
        a_side = a_top = None
        if nb:
            fps.append(self._b_fp[bsel])
            pcs.append(view.b_pc)
            z0s.append(np.zeros(nb))
            z1s.append(self._b_h[bsel])
            objs.append(np.arange(nb))
            roles.append(np.zeros(nb, np.int8))
        if na:
            cfg = self.config
            pa = agent_parts(agents, asel, view.a_pc, R, tvec, nb, self.fy, cfg.near_m, cfg.detail_px)
            for lst, arr in zip((fps, pcs, z0s, z1s), pa[:4]):
                lst.append(arr)
            a_side, a_top = pa[4], pa[5]
            objs.append(pa[6])
            roles.append(pa[7])
        obj_fp = np.concatenate([self._b_fp[bsel], view.a_fp]) if na else self._b_fp[bsel]
        obj_ctr = (obj_fp[:, 0] + obj_fp[:, 1] + obj_fp[:, 2] + obj_fp[:, 3]) * 0.25
        obj_dist = np.hypot(obj_ctr[:, 0] - cam[0], obj_ctr[:, 1] - cam[1])
        obj_rad = np.concatenate([self._b_rad[bsel], view.a_rad[asel]]) if na else self._b_rad[bsel]
        return _Parts(fp=_cat(fps), pc=_cat(pcs), z0=_cat(z0s), z1=_cat(z1s), obj=_cat(objs),
                      role=_cat(roles), a_side=a_side, a_top=a_top, obj_fp=obj_fp, obj_dist=obj_dist, obj_rad=obj_rad,
                      nb=nb, na=na, bsel=bsel)

    def _face_colours(self, parts: _Parts, cam: np.ndarray, light: Light) -> tuple[np.ndarray, np.ndarray]:
        """Back-face visibility ``bool[P, 5]`` and lit, fogged colours ``uint8[P, 5, 3]`` of the
        5 faces (4 sides, top) of every part (:func:`~ocdrive_env.sensors.shading.face_colours`)."""
        nrm = edge_normals(parts.fp)
        nb = parts.nb
        a_side = parts.a_side if parts.na else np.zeros((0, 3))
        a_top = parts.a_top if parts.na else np.zeros((0, 3))
        return face_colours(parts.fp, nrm, nrm[nb:] @ light.sun[:2], cam, parts.z1, parts.role, nb,
                            light.b_fcol[parts.bsel], a_side, a_top, float(light.ambient),
                            float(light.diffuse), float(light.sun[2]), light.gain, light.haze,
                            float(self.config.far_m))

    def _rasterise(self, parts: _Parts, vis: np.ndarray, fcol: np.ndarray, cam: np.ndarray) -> Paint:
        """Project the parts (those straddling the near plane are clipped face by face), order
        them for the painter and fill their visible faces into a face-index buffer."""
        uvi, pb, straddle, gone = screen_corners(parts.pc, self.config.near_m, self.fx, self.fy,
                                                 self.cx - 0.5, self.cy - 0.5, self.W, self.H)
        vis &= ~gone[:, None]
        n_obj = parts.nb + parts.na
        ob = pb if len(pb) == n_obj else object_boxes(pb, parts.obj, n_obj)
        rank, over = painter_order(parts.obj_fp, parts.obj_dist, parts.obj_rad, ob, cam, self._box_lim)
        verts, starts, f_part, f_k = self._faces_in_order(parts, vis, straddle, uvi, rank, cam)
        fb = np.zeros((self.H, self.W), np.int32)
        fill_faces(fb, verts, starts, SHIFT)
        return Paint(fb=fb, verts=verts, starts=starts, f_part=f_part, f_col=fcol[f_part, f_k], p_obj=parts.obj,
                     p_role=parts.role, nb=parts.nb, na=parts.na, rank=rank, over=over, obj_dist=parts.obj_dist, obj_box=ob,
                     f_k=f_k, p_pc=parts.pc)

    def _faces_in_order(self, parts: _Parts, vis: np.ndarray, straddle: np.ndarray, uvi: np.ndarray,
                        rank: np.ndarray, cam: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The visible faces in painting order: objects by ``rank``, the boxes of an object by
        height distance to the camera, a traffic light's lamps (front faces, drawn only when the
        camera is in front of them) after its housing. Returns the screen polygons' vertices
        ``int32[V, 2]`` and bounds ``[F + 1]`` (:func:`~ocdrive_env.sensors.raster.merge_clipped`),
        their part and face index."""
        part_order, f_part, f_k, f_key, quads, st = ordered_faces(
            parts.z0, parts.z1, float(cam[2]), parts.role, rank[parts.obj], vis, straddle, uvi, DARK_LAMP)
        if not len(st):
            return quads.reshape(-1, 2), np.arange(0, 4 * len(quads) + 1, 4), f_part, f_k
        return merge_clipped(quads, f_key, f_part, f_k, st, part_order, vis, parts.pc, self.config.near_m,
                             (self.fx, self.fy, self.cx, self.cy))
