"""From the camera's face buffer to a frame: colours, the instance buffer and the ground-truth boxes.

Step 4 of the camera pipeline (see :mod:`ocdrive_env.sensors.camera`): from the instance
buffer, the tight box of each agent's visible pixels; its visible fraction is visible pixels /
pixels of its unoccluded silhouette (the same faces rasterised alone, clipped to the image;
exactly 1 when nothing painted after it overlaps it). An agent gets a box iff the box is at
least ``min_box_px`` pixels wide *and* high and its visible fraction is ``>= min_visible_fraction``.
Boxes are sorted nearest first (horizontal distance from the camera to the agent centre, ties by id).

A traffic light's pole is drawn but carries no instance id (0, like static geometry): the box
of a traffic light is its head (housing and lamps), as a detector's would be. The pixels of
lit lamps are marked in :attr:`CameraFrame.lit_lamp` with their head's id (in the instance
buffer they carry the head's id like the rest of the head).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ocdrive_env.world.scene import AgentArrays

from .bodies import LIT_LAMP, POLE
from .polyfill import fill_listed
from .raster import SHIFT

if TYPE_CHECKING:
    from .camera import CameraConfig


@dataclass
class CameraFrame:
    """One rendered frame.

    Attributes:
        image: ``uint8[H, W, 3]`` RGB.
        instance: ``int32[H, W]`` agent id per pixel, 0 for sky, ground and buildings.
        boxes: ``float32[M, 4]`` xyxy pixel boxes of the visible agents (tight box of their
            visible pixels), nearest first.
        box_ids: ``int64[M]`` agent ids. box_class: ``int64[M]`` agent kind
            (:data:`~ocdrive_env.world.scene.VEHICLE` or ``PEDESTRIAN``). visible_fraction:
            ``float32[M]`` in (0, 1].
        box_distance: ``float32[M]`` horizontal distance camera -> agent centre, metres.
        lit_lamp: ``int32[H, W]`` the id of the traffic light head whose lit lamp (or, far away,
            whose housing drawn in the lit colour) covers the pixel, 0 elsewhere; a subset of
            the pixels where ``instance`` holds that id.
        labels: ``uint8[H, W]`` the class of every pixel (:data:`~ocdrive_env.sensors.labels.CLASS_NAMES`)
            when rendered with ``labels=True``, else None.
        depth: ``float32[H, W]`` the camera-frame depth (metres) of every pixel's surface, clipped
            at :data:`~ocdrive_env.sensors.depth.DEPTH_FAR_M` (the sky is that far), when rendered
            with ``depth=True``, else None.
    """

    image: np.ndarray
    instance: np.ndarray
    boxes: np.ndarray
    box_ids: np.ndarray
    box_class: np.ndarray
    visible_fraction: np.ndarray
    box_distance: np.ndarray
    lit_lamp: np.ndarray
    labels: np.ndarray | None = None
    depth: np.ndarray | None = None

    @staticmethod
    def empty(image: np.ndarray) -> "CameraFrame":
        """A frame of ``image`` with no agent pixels and no boxes."""
        H, W = image.shape[:2]
        return CameraFrame(image=image, instance=np.zeros((H, W), np.int32),
                           boxes=np.zeros((0, 4), np.float32), box_ids=np.zeros(0, np.int64),
                           box_class=np.zeros(0, np.int64), visible_fraction=np.zeros(0, np.float32),
                           box_distance=np.zeros(0, np.float32), lit_lamp=np.zeros((H, W), np.int32))


@dataclass
class Paint:
    """The rasterised faces of one frame.

    Attributes:
        fb: ``int32[H, W]`` face buffer, 1-based index of the face (0 where no face).
        verts, starts: screen polygons of the faces in painting order (``int32[V, 2]`` at
        ``SHIFT`` bits; face ``i`` is ``verts[starts[i]:starts[i + 1]]``). f_part: ``[F]`` part of each face;
        f_col: ``uint8[F, 3]`` its colour. p_obj: ``[P]`` object of each part (buildings
        ``0 .. nb-1``, then agents). p_role: ``int8[P]`` role of each part
        (:data:`~ocdrive_env.sensors.bodies.BODY` ...). nb, na: numbers of buildings and agents drawn.
        rank: ``[nb + na]`` painting rank. over: ``bool[n, n]`` screen-box overlaps.
        obj_dist: ``[n]`` horizontal distances. obj_box: ``[n, 4]`` screen boxes.
        f_k: ``[F]`` face index of each face in its part (:data:`~ocdrive_env.sensors.raster.FACE_IDX`);
        p_pc: ``float64[P, 8, 3]`` camera-frame corners of each part (both for the depth,
        :mod:`~ocdrive_env.sensors.depth`).
    """

    fb: np.ndarray
    verts: np.ndarray
    starts: np.ndarray
    f_part: np.ndarray
    f_col: np.ndarray
    p_obj: np.ndarray
    p_role: np.ndarray
    nb: int
    na: int
    rank: np.ndarray
    over: np.ndarray
    obj_dist: np.ndarray
    obj_box: np.ndarray
    f_k: np.ndarray | None = None
    p_pc: np.ndarray | None = None


def finish_frame(img: np.ndarray, paint: Paint | None, agents: AgentArrays, asel: np.ndarray,
                 config: CameraConfig, scratch: np.ndarray) -> CameraFrame:
    """Colour ``img`` from the face buffer and read the agents' instance ids and boxes.

    Args:
        img: ``uint8[H, W, 3]`` the background (painted in place). paint: the faces, or None.
        asel: agent rows drawn (agent slot ``i`` is ``agents[asel[i]]``). scratch: ``uint8[H, W]``
            reusable buffer for silhouettes.
    """
    frame = CameraFrame.empty(img)
    if paint is None or len(paint.starts) < 2:
        return frame
    nb, na = paint.nb, paint.na
    ids = np.zeros(na + 1, np.int32)
    ids[1:] = np.asarray(agents.ids)[asel]
    f_obj, slot_lut, id_lut, lamp_lut = _face_luts(paint.f_part, paint.p_obj, paint.p_role, nb, ids)
    counts, ext = _pixel_pass(paint.fb, paint.f_col, slot_lut, id_lut, lamp_lut, img, frame.instance,
                              frame.lit_lamp, na)
    if na == 0:
        return frame
    boxes = _tight_boxes(counts, ext, config.min_box_px)
    if boxes is None:
        return frame
    present, counts, r0, r1, c0, c1 = boxes
    frac = _visible_fractions(paint, f_obj, present, counts, scratch)
    keep = frac >= config.min_visible_fraction
    present, r0, r1, c0, c1, frac = (present[keep], r0[keep], r1[keep], c0[keep], c1[keep],
                                     frac[keep])
    rows_sel = asel[present - 1]
    dist = paint.obj_dist[present - 1 + nb]
    aid = np.asarray(agents.ids)[rows_sel].astype(np.int64)
    o = np.lexsort((aid, dist))
    out = np.empty((len(o), 4), np.float32)
    out[:, 0], out[:, 1], out[:, 2], out[:, 3] = c0[o], r0[o], c1[o], r1[o]
    frame.boxes = out
    frame.box_ids = aid[o]
    frame.box_class = np.asarray(agents.kind)[rows_sel][o].astype(np.int64)
    frame.visible_fraction = frac[o].astype(np.float32)
    frame.box_distance = dist[o].astype(np.float32)
    return frame


@njit(cache=True, nogil=True)
def _face_luts(f_part: np.ndarray, p_obj: np.ndarray, p_role: np.ndarray, nb: int, ids: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per face (``f_part [F]``: its part), its object ``f_obj [F]`` (-1 for a pole: poles
    belong to no box) and, 1-based (entry 0: no face), its agent slot ``1..na`` (0: a building
    or a pole), its agent id (``ids int32[na + 1]``, ``ids[0] = 0``) and the id again where the
    face is a lit lamp (else 0): ``f_obj, slot_lut, id_lut, lamp_lut``."""
    F = len(f_part)
    f_obj = np.empty(F, p_obj.dtype)
    slot_lut = np.zeros(F + 1, np.int32)
    id_lut = np.zeros(F + 1, np.int32)
    lamp_lut = np.zeros(F + 1, np.int32)
    agents = len(ids) > 1
    for f in range(F):
        p = f_part[f]
        o = p_obj[p]
        if agents:
            if p_role[p] == POLE:
                o = -1
            if o >= nb:
                slot_lut[f + 1] = o - nb + 1
                id_lut[f + 1] = ids[o - nb + 1]
                if p_role[p] == LIT_LAMP:
                    lamp_lut[f + 1] = ids[o - nb + 1]
        f_obj[f] = o
    return f_obj, slot_lut, id_lut, lamp_lut


@njit(cache=True, nogil=True)
def _pixel_pass(fb: np.ndarray, f_col: np.ndarray, slot_lut: np.ndarray, id_lut: np.ndarray,
                lamp_lut: np.ndarray, img: np.ndarray, instance: np.ndarray, lit_lamp: np.ndarray,
                na: int) -> tuple[np.ndarray, np.ndarray]:
    """One pass over the face buffer ``fb int32[H, W]`` (1-based face index, 0 for none): each
    painted pixel takes its face's colour ``f_col uint8[F, 3]`` in ``img uint8[H, W, 3]``, its
    agent id ``id_lut[face]`` in ``instance`` and ``lamp_lut[face]`` in ``lit_lamp`` (both
    ``int32[H, W]``, zero-filled by the caller). Returns, per agent slot ``0..na`` (from
    ``slot_lut``), the number of its pixels ``int64[na + 1]`` and their extent ``int64[na + 1, 4]``
    (first row, last row, first column, last column; slot 0 and slots without pixels hold no
    pixel: ``(H, -1, W, -1)``)."""
    H, W = fb.shape
    counts = np.zeros(na + 1, np.int64)
    ext = np.empty((na + 1, 4), np.int64)
    for k in range(na + 1):
        ext[k, 0], ext[k, 1], ext[k, 2], ext[k, 3] = H, -1, W, -1
    for r in range(H):
        for c in range(W):
            f = fb[r, c]
            if f <= 0:
                continue
            img[r, c, 0] = f_col[f - 1, 0]
            img[r, c, 1] = f_col[f - 1, 1]
            img[r, c, 2] = f_col[f - 1, 2]
            agent = id_lut[f]
            if agent == 0:
                continue
            instance[r, c] = agent
            lit_lamp[r, c] = lamp_lut[f]
            sl = slot_lut[f]
            counts[sl] += 1
            if r < ext[sl, 0]:
                ext[sl, 0] = r
            if r > ext[sl, 1]:
                ext[sl, 1] = r
            if c < ext[sl, 2]:
                ext[sl, 2] = c
            if c > ext[sl, 3]:
                ext[sl, 3] = c
    return counts, ext


def _tight_boxes(counts: np.ndarray, ext: np.ndarray, min_box_px: int) -> tuple[np.ndarray, ...] | None:
    """Per agent slot with visible pixels and a box at least ``min_box_px`` wide and high: the
    slots ``present [m]`` (1-based), the pixel ``counts [na + 1]`` of every slot and the box
    rows ``r0, r1`` and columns ``c0, c1`` ``[m]`` (end exclusive), from :func:`_pixel_pass`'s
    counts and extents. None when no agent pixel."""
    present = counts[1:].nonzero()[0] + 1
    if len(present) == 0:
        return None
    e = ext[present]
    r0, r1, c0, c1 = e[:, 0], e[:, 1] + 1, e[:, 2], e[:, 3] + 1
    keep = (c1 - c0 >= min_box_px) & (r1 - r0 >= min_box_px)
    return present[keep], counts, r0[keep], r1[keep], c0[keep], c1[keep]


def _visible_fractions(paint: Paint, f_obj: np.ndarray, present: np.ndarray, counts: np.ndarray,
                       scratch: np.ndarray) -> np.ndarray:
    """``float64[m]`` visible pixels / silhouette pixels of the agents in slots ``present``, in
    [0, 1]; silhouettes are drawn only for agents that something painted later overlaps on screen."""
    return _silhouette_fractions(paint.over, paint.rank, paint.obj_box, paint.verts, paint.starts, f_obj,
                                 present, counts, paint.nb, scratch, SHIFT)


@njit(cache=True, nogil=True)
def _silhouette_fractions(over: np.ndarray, rank: np.ndarray, obj_box: np.ndarray, verts: np.ndarray,
                          starts: np.ndarray, f_obj: np.ndarray, present: np.ndarray, counts: np.ndarray,
                          nb: int, scratch: np.ndarray, shift: int) -> np.ndarray:
    """:func:`_visible_fractions` on the paint's arrays: ``over bool[n, n]``, ``rank [n]``,
    ``obj_box [n, 4]``, the faces' polygons ``verts, starts`` and objects ``f_obj [F]``; each
    silhouette is filled into ``scratch`` (``uint8[H, W]``) within its box plus 2 px."""
    H, W = scratch.shape
    frac = np.ones(len(present))
    faces = np.empty(len(f_obj), np.intp)
    for q in range(len(present)):
        o = present[q] - 1 + nb
        later = False
        for j in range(len(rank)):
            if over[o, j] and rank[j] > rank[o]:
                later = True
                break
        if not later:
            continue
        xa = max(0, math.floor(obj_box[o, 0]) - 2)
        xb = min(W, math.ceil(obj_box[o, 2]) + 2)
        ya = max(0, math.floor(obj_box[o, 1]) - 2)
        yb = min(H, math.ceil(obj_box[o, 3]) + 2)
        scratch[ya:yb, xa:xb] = 0
        n = 0
        for fi in range(len(f_obj)):
            if f_obj[fi] == o:
                faces[n] = fi
                n += 1
        fill_listed(scratch, verts, starts, faces[:n], 1, shift)
        sil = 0
        for y in range(ya, yb):
            for x in range(xa, xb):
                sil += scratch[y, x] != 0
        frac[q] = counts[present[q]] / max(sil, 1)
    return np.minimum(frac, 1.0)
