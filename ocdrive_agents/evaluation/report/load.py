"""Pictures and tables of closed-loop evaluations: ``python -m ocdrive_agents.report EVAL [EVAL ...] --out DIR``.

Reads one or more evaluation directories written by ``python -m ocdrive_agents.rollout``
(``metrics.json``, ``rollouts/*.json`` and, with ``--video``, ``frames/*.npz``) and writes:

* ``fig5_driving_performance.png`` (the paper's Fig. 5): distance between interventions (m),
  interventions per 100 m and collisions per 100 m, one bar per evaluation with its 95%
  bootstrap interval, urban and highway side by side; object-centric models green,
  object-agnostic blue, the expert grey; noisy-detector boxes hatched.
* ``fig6_interventions.png`` (Fig. 6): the share of interventions by cause (collision, stuck,
  off-road) per evaluation and scene, and histograms of the distance driven between
  interventions (one per evaluation and scene, the median dashed).
* ``fig7_map_<location>.png`` (Fig. 7): a top-down map of each location with every rollout's
  path (dotted where the expert had taken over), collisions as red dots and the other
  interventions as yellow markers; one panel per evaluation.
* ``fig4_frames_<evaluation>.png`` (Figs. 4 and 8): a contact sheet of the saved camera frames
  with each box coloured by its selector weight (blue low, red high) or the pixel attention
  map, and the chosen action (see :func:`draw_attention_frame`).
* ``table.md`` and ``table.csv``: every metric as mean [ci_low, ci_high], overall, per scene
  and per location; the overall and per-scene rows are also printed.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ocdrive_env.control import ACTION_NAMES, N_ACTIONS
from ocdrive_env.errors import OCDriveError

SCHEMA_VERSION = 1
SCENES = ("urban", "highway")
STATS = ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
         "distance_between_interventions_m")
KINDS = ("vehicle", "pedestrian", "static")
CAUSES = ("collision", "stuck", "offroad")
CAUSE_NAMES = {"collision": "collision", "stuck": "stuck", "offroad": "off-road"}
CAUSE_COLORS = {"collision": "#d62728", "stuck": "#f2b701", "offroad": "#8e6cc0"}

#: Fig. 5's three panels, in the paper's order: key, axis label (with units).
PERFORMANCE_METRICS = (
    ("distance_between_interventions_m", "distance between\ninterventions (m)"),
    ("interventions_per_100m", "interventions per 100 m"),
    ("collisions_per_100m", "collisions per 100 m"),
)
#: Model colours as in the paper: object-centric green, object-agnostic blue; the expert grey.
MODEL_COLORS = {
    "baseline": "#1f5fa8", "pixel_attention": "#62a6dd",
    "dense": "#8ccf7e", "sparse": "#2e9e44", "sparse_concat": "#146b2b", "heuristic": "#b3c23a",
    "expert": "#4d4d4d", "expert-pid": "#9a9a9a",
}
FAMILIES = (("object-centric", ("dense", "sparse", "sparse_concat", "heuristic"), "#2e9e44"),
            ("object-agnostic", ("baseline", "pixel_attention"), "#1f5fa8"),
            ("expert", ("expert", "expert-pid"), "#4d4d4d"))
OTHER_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")
NOISY_HATCH = "///"


class ReportError(OCDriveError):
    """An evaluation directory (or a frame) the report cannot read: the message names the file and what to do."""


# ==================================================================================== frames
#: Blue (low) -> cyan -> green -> yellow -> red (high): bright stops that stay visible on asphalt.
_CMAP_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_CMAP_RGB = np.array([(40, 70, 255), (0, 200, 255), (60, 210, 60), (255, 210, 0), (255, 30, 30)], np.float64)


def weight_colors(values: np.ndarray) -> np.ndarray:
    """Colours of values in [0, 1] on the blue (0) -> red (1) map of the frames.

    Args:
        values: ``float[...]``, clipped to [0, 1].
    Returns:
        ``uint8[..., 3]`` RGB.
    """
    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0)
    rgb = np.stack([np.interp(v, _CMAP_STOPS, _CMAP_RGB[:, c]) for c in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8)


_HEAT_LUT = weight_colors(np.linspace(0.0, 1.0, 256)).astype(np.float32)


def _text(img: np.ndarray, text: str, org: tuple[int, int], fs: float, color, thickness: int = 1,
          outline: bool = True) -> None:
    if outline:
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, fs, tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def _dashed_rect(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], color, thickness: int, dash: int) -> None:
    (x0, y0), (x1, y1) = p0, p1
    for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        length = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
        for s in range(0, length + 1, 2 * dash):
            e = min(s + dash, length)
            f0, f1 = s / max(length, 1), e / max(length, 1)
            q0 = (int(round(a[0] + (b[0] - a[0]) * f0)), int(round(a[1] + (b[1] - a[1]) * f0)))
            q1 = (int(round(a[0] + (b[0] - a[0]) * f1)), int(round(a[1] + (b[1] - a[1]) * f1)))
            cv2.line(img, q0, q1, color, thickness, cv2.LINE_8)


def _per_box(name: str, value, k: int, dtype) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, dtype=dtype).reshape(-1) if np.ndim(value) else np.asarray([value], dtype)
    if a.shape[0] != k:
        raise ReportError(f"{name} has {a.shape[0]} entries but there are {k} boxes; expected {name}[K] "
                          f"with one entry per row of boxes[K, 4]")
    return a


def draw_attention_frame(image: np.ndarray, boxes: np.ndarray, box_mask: np.ndarray,
                         weights: np.ndarray | None = None, kept: np.ndarray | None = None,
                         attention: np.ndarray | None = None, action: int | None = None, scale: int = 3,
                         intervened: bool = False, speed: float | None = None) -> np.ndarray:
    """One camera frame as the paper's Figs. 4 and 8 show it.

    The frame is scaled up ``scale`` times. Each real box is outlined in the colour of its
    selector weight relative to the frame's largest weight (blue low -> red high, see
    :func:`weight_colors`): boxes a top-k head kept are thick and labelled with their weight,
    dropped ones thin and dashed; without weights the boxes are thin and white. A pixel
    attention map is laid over the frame as a heat map (same colours, brighter where
    attended). A footer shows the action (its name and a 3 x 3 grid: columns left, straight,
    right; rows fast, slow, stop), the speed and the colour key; ``intervened`` adds an
    "EXPERT" banner.

    Args:
        image: ``uint8[H, W, 3]`` RGB camera frame.
        boxes: ``float[K, 4]`` xyxy boxes in image pixels (K may be 0).
        box_mask: ``[K]``, nonzero for a real box (padding rows are ignored).
        weights: ``float[K]`` selector weights, or None.
        kept: ``bool[K]`` boxes the top-k head used, or None (dense models: all drawn solid).
        attention: ``float[h, w]`` pixel attention over the feature map (any h, w), or None.
        action: the chosen discrete action in ``0 .. 8``, or None / -1 for none.
        scale: integer magnification, 1 .. 16.
        intervened: the expert is driving: adds the "EXPERT" banner.
        speed: ego speed in m/s written in the footer, or None.
    Returns:
        ``uint8[H * scale + footer, W * scale, 3]`` RGB, footer = ``12 * scale + 4`` pixels
        (the same size for every frame of one camera, so frames can go into one video).
    Raises:
        ReportError: on arrays of the wrong shape or an unknown action.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ReportError(f"image has shape {img.shape}; expected uint8[H, W, 3] RGB")
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or not 1 <= scale <= 16:
        raise ReportError(f"scale={scale!r} must be an integer in [1, 16]")
    s = int(scale)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    H, W = img.shape[:2]
    b = np.asarray(boxes, np.float64)
    if b.size == 0:
        b = b.reshape(0, 4)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ReportError(f"boxes has shape {b.shape}; expected float[K, 4] xyxy pixels")
    k = b.shape[0]
    mask = _per_box("box_mask", box_mask, k, np.float64).astype(bool)
    w = _per_box("weights", weights, k, np.float64)
    kp = _per_box("kept", kept, k, np.float64)
    kp = None if kp is None else kp.astype(bool)
    if action is not None:
        if isinstance(action, (bool, np.bool_)) or not float(action).is_integer() or not -1 <= int(action) < N_ACTIONS:
            raise ReportError(f"action={action!r} is not one of 0 .. {N_ACTIONS - 1} (or -1 / None for none)")
        action = None if int(action) < 0 else int(action)

    if attention is not None:                 # blended at camera resolution, then scaled up with the frame
        a = np.nan_to_num(np.asarray(attention, np.float64))
        if a.ndim != 2 or a.size == 0:
            raise ReportError(f"attention has shape {a.shape}; expected float[h, w]")
        a = a - a.min()
        a = a / a.max() if a.max() > 0 else a
        a = np.clip(cv2.resize(a.astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
        heat = _HEAT_LUT[(a * 255).astype(np.uint8)]             # weight_colors through a 256-entry table
        alpha = 0.2 + 0.4 * a                                    # the heat colour's share grows with attention,
        keep = (0.4 + 0.6 * a) * (1.0 - alpha)                   # and so does the frame's brightness
        img = (img * keep[..., None] + heat * alpha[..., None]).astype(np.uint8)   # shares sum to <= 1
    canvas = cv2.resize(img, (W * s, H * s), interpolation=cv2.INTER_LINEAR if s > 1 else cv2.INTER_NEAREST)

    fs = 0.16 * s
    real = np.flatnonzero(mask)
    if len(real):
        if w is not None:
            wr = np.clip(np.nan_to_num(w[real]), 0.0, None)
            rel = wr / wr.max() if wr.max() > 0 else np.zeros_like(wr)
            colors = weight_colors(rel)
            order = np.argsort(rel, kind="stable")               # the heaviest drawn last, on top
            labelled = set(real[kp[real]]) if kp is not None else set(real[np.argsort(-rel, kind="stable")[:5]])
        else:
            colors = np.full((len(real), 3), 235, np.uint8)
            order = np.arange(len(real))
            labelled = set()
        for j in order:
            i = real[j]
            x0, y0, x1, y1 = (b[i] * s).round().astype(int)
            x0, x1 = sorted((int(np.clip(x0, 0, W * s - 1)), int(np.clip(x1, 0, W * s - 1))))
            y0, y1 = sorted((int(np.clip(y0, 0, H * s - 1)), int(np.clip(y1, 0, H * s - 1))))
            col = tuple(int(c) for c in colors[j])
            if w is None:
                cv2.rectangle(canvas, (x0, y0), (x1, y1), col, max(1, s // 2), cv2.LINE_8)
            elif kp is not None and not kp[i]:
                _dashed_rect(canvas, (x0, y0), (x1, y1), col, max(1, s // 2), dash=max(2, 2 * s))
            else:
                cv2.rectangle(canvas, (x0, y0), (x1, y1), col, max(2, s), cv2.LINE_8)
            if i in labelled and s >= 2:
                label = f"{w[i]:.2f}"
                th = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, fs * 0.85, 1)[0][1]
                inside = y0 - 3 - th < 0                          # no room above: write it inside the top edge
                org = (x0 + (s + 1 if inside else 0), y0 + th + s + 2 if inside else y0 - 3)
                _text(canvas, label, org, fs * 0.85, col)

    if intervened:
        bh = max(8, 9 * s)
        band = canvas[:bh].astype(np.float32)
        canvas[:bh] = np.clip(0.2 * band + 0.8 * np.array([255, 176, 0], np.float32), 0, 255).astype(np.uint8)
        (tw, th), _ = cv2.getTextSize("EXPERT", cv2.FONT_HERSHEY_SIMPLEX, fs * 1.2, 2)
        cv2.putText(canvas, "EXPERT", ((W * s - tw) // 2, (bh + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, fs * 1.2,
                    (20, 20, 20), 2, cv2.LINE_AA)

    key = "weight" if w is not None and len(real) else "attention" if attention is not None else None
    return np.concatenate([canvas, _footer(W * s, s, action, speed, key, intervened)], axis=0)


def _footer(width: int, s: int, action: int | None, speed: float | None, key: str | None,
            intervened: bool) -> np.ndarray:
    fh = 12 * s + 4
    f = np.full((fh, width, 3), 28, np.uint8)
    fs = 0.16 * s
    cell = max(3, (fh - 6) // 3)
    x = 4
    for lat in range(3):                      # the action grid: columns lateral, rows longitudinal
        for lon in range(3):
            p0 = (x + lat * cell, 3 + lon * cell)
            p1 = (p0[0] + cell - 2, p0[1] + cell - 2)
            on = action is not None and action == 3 * lat + lon
            cv2.rectangle(f, p0, p1, (245, 245, 245) if on else (90, 90, 90), -1 if on else 1)
    x += 3 * cell + 3 * s
    base_y = (fh + int(22 * fs)) // 2
    label = ACTION_NAMES[action] if action is not None else "expert command" if intervened else "no action"
    _text(f, label, (x, base_y), fs, (245, 245, 245), outline=False)
    (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
    x += tw + 5 * s
    if speed is not None and np.isfinite(speed):
        sp = f"{float(speed):.1f} m/s"
        _text(f, sp, (x, base_y), fs, (200, 200, 200), outline=False)
        x += cv2.getTextSize(sp, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)[0][0] + 5 * s
    if key is not None:
        lo_w = cv2.getTextSize("low", cv2.FONT_HERSHEY_SIMPLEX, fs * 0.85, 1)[0][0]
        hi_w = cv2.getTextSize(f"high {key}", cv2.FONT_HERSHEY_SIMPLEX, fs * 0.85, 1)[0][0]
        bar_w = 16 * s
        x1 = width - 4
        x0 = x1 - (lo_w + bar_w + hi_w + 4 * s)
        if x0 > x:                            # the key only where it fits
            _text(f, "low", (x0, base_y), fs * 0.85, (200, 200, 200), outline=False)
            bx = x0 + lo_w + 2 * s
            ramp = weight_colors(np.linspace(0, 1, bar_w))
            f[fh // 2 - 2 * s:fh // 2 + 2 * s, bx:bx + bar_w] = ramp[None]
            _text(f, f"high {key}", (bx + bar_w + 2 * s, base_y), fs * 0.85, (200, 200, 200), outline=False)
    return f


# ================================================================================ reading
@dataclass
class Evaluation:
    """One evaluation directory, read and checked.

    Attributes:
        path: the directory.
        metrics: the parsed ``metrics.json`` (missing statistics read as NaN).
        rollouts: the rollout records (``rollouts/*.json``, else ``metrics.json``'s ``rollouts``).
        frames: the saved frames ``frames/*.npz``, sorted by name.
        name: the label shown in figures (``metrics["label"]``, made unique by the report).
    """

    path: Path
    metrics: dict
    rollouts: list[dict] = field(default_factory=list)
    frames: list[Path] = field(default_factory=list)
    name: str = ""

    @property
    def model(self) -> str:
        return str(self.metrics.get("model") or "unknown")

    @property
    def boxes(self) -> str | None:
        b = self.metrics.get("boxes")
        return None if b is None else str(b)

    @property
    def group(self) -> str:
        """The label without its box suffix: "sparse (gt)" -> "sparse" (bars of one group sit together)."""
        return re.sub(r"\s*\((gt|noisy)\)\s*$", "", self.name) or self.model

    def scopes(self) -> list[tuple[str, dict]]:
        """``[("overall", M), ("urban", M), ("highway", M), ("urban/test-0", M), ...]``."""
        m = self.metrics
        out = [("overall", m["overall"])]
        out += [(k, m["per_scene"][k]) for k in _scene_order(m.get("per_scene", {}))]
        out += [(k, v) for k, v in sorted(m.get("per_location", {}).items())]
        return out


def _scene_order(keys) -> list[str]:
    return [s for s in SCENES if s in keys] + sorted(k for k in keys if k not in SCENES)


def _number(where: str, value) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ReportError(f"{where} is {value!r}; expected a number")
    return float(value)


def _check_m(src: Path, where: str, m) -> dict:
    if not isinstance(m, dict):
        raise ReportError(f"{src}: {where} is {type(m).__name__}, expected an object of metrics "
                          f"(schema_version {SCHEMA_VERSION}, see ocdrive_agents.evaluate)")
    for key in STATS:
        st = m.get(key)
        if not isinstance(st, dict) or "mean" not in st:
            raise ReportError(f"{src}: {where}.{key} is missing or has no 'mean'; expected "
                              f'{{"mean": x, "ci_low": x, "ci_high": x}} (schema_version {SCHEMA_VERSION}); '
                              "rerun python -m ocdrive_agents.rollout to rewrite it")
        for part in ("mean", "ci_low", "ci_high"):
            st[part] = _number(f"{src}: {where}.{key}.{part}", st.get(part))
    m["n_rollouts"] = int(_number(f"{src}: {where}.n_rollouts", m.get("n_rollouts", 0)) or 0)
    for key, names in (("collisions_by_kind", KINDS), ("interventions_by_cause", CAUSES)):
        d = m.get(key) or {}
        if not isinstance(d, dict):
            raise ReportError(f"{src}: {where}.{key} is {d!r}; expected counts by {', '.join(names)}")
        m[key] = {n: int(_number(f"{src}: {where}.{key}.{n}", d.get(n, 0)) or 0) for n in names} | \
            {n: int(_number(f"{src}: {where}.{key}.{n}", v) or 0) for n, v in d.items() if n not in names}
    lst = m.get("distance_between_interventions_list") or []
    if not isinstance(lst, list):
        raise ReportError(f"{src}: {where}.distance_between_interventions_list is {lst!r}; expected a list of metres")
    m["distance_between_interventions_list"] = [_number(f"{src}: {where}.distance_between_interventions_list", v)
                                                for v in lst]
    return m


def _read_json(path: Path, what: str):
    try:
        text = path.read_text()
    except OSError as exc:
        raise ReportError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}); "
                          f"it should be the {what} written by python -m ocdrive_agents.rollout") from None


def _check_rollout(src: Path, r) -> dict:
    if not isinstance(r, dict) or not isinstance(r.get("location"), str):
        raise ReportError(f"{src}: a rollout record has no 'location'; expected the rollout JSON written by "
                          "python -m ocdrive_agents.rollout")
    traj = r.get("trajectory")
    if traj is not None:
        if not isinstance(traj, dict):
            raise ReportError(f"{src}: trajectory is {type(traj).__name__}; expected {{t, x, y, intervened}} lists")
        n = {k: len(traj.get(k) or []) for k in ("x", "y")}
        if n["x"] != n["y"]:
            raise ReportError(f"{src}: trajectory has {n['x']} x but {n['y']} y values; they must be equally long")
        iv = traj.get("intervened") or []
        if iv and len(iv) != n["x"]:
            raise ReportError(f"{src}: trajectory has {n['x']} points but {len(iv)} intervened flags")
    inc = r.get("incidents") or []
    if not isinstance(inc, list) or not all(isinstance(i, dict) for i in inc):
        raise ReportError(f"{src}: incidents is not a list of objects")
    r.setdefault("scene", r["location"].split("/")[0])
    return r


def load_evaluation(path: str | Path) -> Evaluation:
    """Read and check one evaluation directory.

    Raises:
        ReportError: the directory, its ``metrics.json`` or a rollout file is missing or malformed.
    """
    p = Path(path)
    hint = "give a directory written by python -m ocdrive_agents.rollout --out DIR"
    if not p.exists():
        raise ReportError(f"evaluation directory {p} does not exist; {hint}")
    if not p.is_dir():
        raise ReportError(f"{p} is not a directory; {hint}")
    mpath = p / "metrics.json"
    if not mpath.is_file():
        raise ReportError(f"{p} has no metrics.json; {hint} (an unfinished rollout writes it at the end)")
    m = _read_json(mpath, "metrics")
    if not isinstance(m, dict):
        raise ReportError(f"{mpath} holds a {type(m).__name__}; expected an object with overall, per_scene, "
                          "per_location and rollouts")
    version = m.get("schema_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise ReportError(f"{mpath} has schema_version {version!r}; this report reads version {SCHEMA_VERSION}")
    if "overall" not in m:
        raise ReportError(f"{mpath} has no 'overall' metrics; expected schema_version {SCHEMA_VERSION} "
                          "(overall, per_scene, per_location, rollouts)")
    _check_m(mpath, "overall", m["overall"])
    for key in ("per_scene", "per_location"):
        d = m.setdefault(key, {})
        if not isinstance(d, dict):
            raise ReportError(f"{mpath}: {key} is {type(d).__name__}; expected an object of metrics by name")
        for name, mm in d.items():
            _check_m(mpath, f"{key}[{name!r}]", mm)
    rdir = p / "rollouts"
    if rdir.is_dir():
        rollouts = [_check_rollout(f, _read_json(f, "rollout record")) for f in sorted(rdir.glob("*.json"))]
    else:
        rs = m.get("rollouts") or []
        if not isinstance(rs, list):
            raise ReportError(f"{mpath}: rollouts is {type(rs).__name__}; expected a list of rollout records")
        rollouts = [_check_rollout(mpath, r) for r in rs]
    rollouts.sort(key=lambda r: (r["location"], r.get("rollout", 0)))
    frames = sorted((p / "frames").glob("*.npz")) if (p / "frames").is_dir() else []
    label = m.get("label") or (f"{m.get('model')} ({m.get('boxes')})" if m.get("model") and m.get("boxes")
                               else m.get("model") or p.name)
    return Evaluation(path=p, metrics=m, rollouts=rollouts, frames=frames, name=str(label))


def load_frame(path: str | Path) -> dict:
    """One saved frame (``frames/*.npz``) as keyword arguments of :func:`draw_attention_frame`."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ReportError(f"cannot read frame {p}: {exc}") from None
    missing = [k for k in ("image", "boxes", "box_mask") if k not in d]
    if missing:
        raise ReportError(f"frame {p} has no {', '.join(missing)}; expected image, boxes, box_mask "
                          "(and optionally weights, kept, attention, action, speed, intervened)")
    out = {k: d[k] for k in ("image", "boxes", "box_mask", "weights", "kept", "attention") if k in d}
    if "action" in d:
        out["action"] = int(d["action"])
    if "speed" in d:
        out["speed"] = float(np.asarray(d["speed"]).reshape(-1)[0])
    out["intervened"] = bool(d["intervened"]) if "intervened" in d else False
    return out


def _unique_names(evals: list[Evaluation]) -> None:
    seen: dict[str, int] = {}
    for e in evals:
        seen[e.name] = seen.get(e.name, 0) + 1
    for e in evals:
        if seen[e.name] > 1:
            e.name = f"{e.name} [{e.path.parent.name + '/' if e.path.parent.name else ''}{e.path.name}]"


# ================================================================================ colours
def _model_color(model: str, others: dict[str, str]) -> str:
    if model in MODEL_COLORS:
        return MODEL_COLORS[model]
    if model not in others:
        others[model] = OTHER_COLORS[len(others) % len(OTHER_COLORS)]
    return others[model]


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    a = abs(v)
    return f"{v:.0f}" if a >= 100 else f"{v:.1f}" if a >= 10 else f"{v:.2f}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text.replace("/", "_")).strip("_") or "eval"


def _new_figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w_in, h_in), dpi=100, layout="constrained")


def _save(fig, path: Path, dpi: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, facecolor="white")
    return path


def _protocol_note(evals: list[Evaluation]) -> str:
    ps = {json.dumps(e.metrics.get("protocol") or {}, sort_keys=True) for e in evals}
    if len(ps) != 1:
        return "protocols differ between evaluations"
    p = json.loads(ps.pop())
    if not p:
        return ""
    return f"{p.get('rollouts', '?')} rollouts x {p.get('minutes', '?'):g} min per location" \
        if isinstance(p.get("minutes"), (int, float)) else ""


# ========================================================================= Fig. 5: bars
def plot_performance(evals: list[Evaluation], path: Path, dpi: int = 150) -> Path:
    """The paper's Fig. 5: the three driving metrics with 95% intervals, urban and highway side by side."""
    from matplotlib.patches import Patch

    scenes = _scene_order({k for e in evals for k in e.metrics.get("per_scene", {})})
    if not scenes or any(not e.metrics.get("per_scene") for e in evals):
        scenes.append("overall")              # an evaluation without a per-scene split shows in "all locations"
    groups = list(dict.fromkeys(e.group for e in evals))
    box_kinds = list(dict.fromkeys(e.boxes for e in evals))
    both = {"gt", "noisy"} <= set(box_kinds)
    others: dict[str, str] = {}
    fig_w = max(7.5, 1.0 + (1.3 + 0.45 * len(evals)) * len(scenes) * 1.35)
    fig = _new_figure(fig_w, 9.0)
    axes = fig.subplots(len(PERFORMANCE_METRICS), len(scenes), squeeze=False, sharex=True, sharey="row")
    # bars of one group (same model label) side by side, one per box stream
    slots: dict[str, list[Evaluation]] = {g: [e for e in evals if e.group == g] for g in groups}
    width = min(0.5, 0.8 / max(len(v) for v in slots.values()))
    for r, (key, ylabel) in enumerate(PERFORMANCE_METRICS):
        row_max = 0.0
        for c, scene in enumerate(scenes):
            ax = axes[r, c]
            for gi, g in enumerate(groups):
                members = slots[g]
                for j, e in enumerate(members):
                    m = e.metrics["overall"] if scene == "overall" else e.metrics["per_scene"].get(scene)
                    x = gi + (j - (len(members) - 1) / 2) * width
                    if m is None:
                        ax.text(x, 0, "not\nrun", ha="center", va="bottom", fontsize=7, color="#777777")
                        continue
                    st = m[key]
                    mean, lo, hi = st["mean"], st["ci_low"], st["ci_high"]
                    if not np.isfinite(mean):
                        ax.text(x, 0, "n/a", ha="center", va="bottom", fontsize=7, color="#777777")
                        continue
                    err = None
                    if np.isfinite(lo) and np.isfinite(hi):
                        err = [[max(mean - lo, 0.0)], [max(hi - mean, 0.0)]]
                        row_max = max(row_max, hi)
                    row_max = max(row_max, mean)
                    ax.bar(x, mean, width * 0.92, yerr=err, capsize=3, color=_model_color(e.model, others),
                           hatch=NOISY_HATCH if e.boxes == "noisy" else None, edgecolor="white" if e.boxes ==
                           "noisy" else "none", linewidth=0.0, error_kw={"elinewidth": 1.0, "ecolor": "#222222"})
                    top = hi if err is not None else mean
                    ax.annotate(_fmt(mean), (x, top), xytext=(0, 2), textcoords="offset points", ha="center",
                                va="bottom", fontsize=7, color="#333333")
            ax.set_xticks(range(len(groups)), groups, rotation=25, ha="right")
            ax.set_xlim(-0.6, len(groups) - 0.4)
            ax.grid(axis="y", alpha=0.3)
            ax.set_axisbelow(True)
            ax.spines[["top", "right"]].set_visible(False)
            if r == 0:
                ax.set_title(scene.capitalize() if scene != "overall" else "All locations", fontsize=12)
            if c == 0:
                ax.set_ylabel(ylabel)
        axes[r, 0].set_ylim(0, row_max * 1.18 if row_max > 0 else 1.0)
    handles = [Patch(color=col, label=name) for name, models, col in FAMILIES if any(e.model in models for e in evals)]
    handles += [Patch(color=col, label=model) for model, col in others.items()]
    if both or "noisy" in box_kinds:
        handles += [Patch(facecolor="#bbbbbb", label="ground-truth boxes"),
                    Patch(facecolor="#bbbbbb", hatch=NOISY_HATCH, edgecolor="white", label="noisy-detector boxes")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 3 if len(scenes) < 2 else 5),
               frameon=False)
    note = _protocol_note(evals)
    sub = f"mean over rollouts with its 95% bootstrap interval{'; ' + note if note else ''}"
    fig.suptitle("Closed-loop driving performance\n" + textwrap.fill(sub, int(fig_w * 12)), fontsize=12)
    return _save(fig, path, dpi)


# ============================================================ Fig. 6: causes and histograms
def plot_interventions(evals: list[Evaluation], path: Path, dpi: int = 150) -> Path:
    """The paper's Fig. 6: share of interventions by cause, and the distance between interventions."""
    from matplotlib.patches import Patch

    scenes = _scene_order({k for e in evals for k in e.metrics.get("per_scene", {})})
    rows = [(e, s, e.metrics["per_scene"][s]) for s in scenes for e in evals if s in e.metrics["per_scene"]]
    flat = [(e, "overall", e.metrics["overall"]) for e in evals if not e.metrics.get("per_scene")]
    if flat:                                  # evaluations without a per-scene split: "all locations"
        rows += flat
        scenes.append("overall")
    others: dict[str, str] = {}
    n_e = len(evals)
    fig = _new_figure(5.6 + 4.6 * len(scenes), max(4.6, 1.7 + max(0.4 * len(rows), 0.95 * n_e)))
    gs = fig.add_gridspec(n_e, 1 + len(scenes), width_ratios=[1.3] + [1.0] * len(scenes))
    ax = fig.add_subplot(gs[:, 0])
    ylabels = []
    for y, (e, scene, m) in enumerate(rows):
        counts = m["interventions_by_cause"]
        total = sum(counts.get(c, 0) for c in CAUSES)
        left = 0.0
        for c in CAUSES:
            share = counts.get(c, 0) / total if total else 0.0
            if share > 0:
                ax.barh(y, share, left=left, color=CAUSE_COLORS[c], height=0.72, edgecolor="white", linewidth=0.5)
                if share >= 0.12:
                    ax.text(left + share / 2, y, f"{100 * share:.0f}%", ha="center", va="center", fontsize=7,
                            color="white" if c != "stuck" else "#222222")
            left += share
        if total:
            ax.text(1.02, y, f"n={total}", va="center", fontsize=8, color="#333333")
        else:
            ax.text(0.02, y, "no interventions", va="center", fontsize=8, color="#666666")
        ylabels.append(f"{e.name} · {scene if scene != 'overall' else 'all'}")
    ax.set_yticks(range(len(rows)), ylabels, fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(0, 1.15)
    ax.set_xticks([0, 0.25, 0.5, 0.75, 1.0], ["0", "25", "50", "75", "100"])
    ax.set_xlabel("share of interventions (%)")
    ax.set_title("Interventions by cause")
    ax.spines[["top", "right"]].set_visible(False)
    ax.legend(handles=[Patch(color=CAUSE_COLORS[c], label=CAUSE_NAMES[c]) for c in CAUSES], loc="lower center",
              bbox_to_anchor=(0.45, 1.02 + 0.25 / max(len(rows), 1)), ncol=3, frameon=False, fontsize=8)

    # small multiples: one histogram per evaluation (rows) and scene (columns), shared bins per scene
    for j, scene in enumerate(scenes, start=1):
        lists = {id(e): np.asarray(m["distance_between_interventions_list"], float) for e, s, m in rows if s == scene}
        lists = {k: v[np.isfinite(v)] for k, v in lists.items()}
        allv = np.concatenate(list(lists.values())) if lists else np.zeros(0)
        hi = float(allv.max()) if len(allv) and allv.max() > 0 else 1.0
        bins = np.linspace(0.0, hi * 1.0001, min(16, max(6, int(np.sqrt(len(allv))) + 4)))
        first = None
        for i, e in enumerate(evals):
            hax = fig.add_subplot(gs[i, j], sharex=first)
            first = first or hax
            v = lists.get(id(e))
            if v is None:
                hax.text(0.5, 0.5, "not run", ha="center", va="center", transform=hax.transAxes, color="#888888",
                         fontsize=8)
                hax.set_yticks([])
            elif len(v) == 0:
                hax.text(0.5, 0.5, "no completed stretch between two interventions", ha="center", va="center",
                         transform=hax.transAxes, color="#888888", fontsize=8)
                hax.set_yticks([])
            else:
                noisy = e.boxes == "noisy"
                hax.hist(v, bins=bins, color=_model_color(e.model, others), rwidth=0.9,
                         hatch=NOISY_HATCH if noisy else None, edgecolor="white" if noisy else None, linewidth=0.0)
                hax.axvline(float(np.median(v)), color="#222222", linewidth=1.0, linestyle="--")
                hax.yaxis.get_major_locator().set_params(integer=True, nbins=3)
                hax.tick_params(axis="y", labelsize=7)
                hax.set_ylim(0, hax.get_ylim()[1] * 1.35)
            hax.text(0.99, 0.95, f"{e.name}" + (f"\nn={len(v)}, median {_fmt(float(np.median(v)))} m"
                                                 if v is not None and len(v) else ""),
                     ha="right", va="top", transform=hax.transAxes, fontsize=7, color="#222222")
            hax.spines[["top", "right"]].set_visible(False)
            hax.grid(axis="x", alpha=0.3)
            if i == 0:
                hax.set_title(f"{scene.capitalize() if scene != 'overall' else 'All locations'}: "
                              "distance between interventions", fontsize=10)
            if i == n_e - 1:
                hax.set_xlabel("distance between interventions (m)")
            else:
                hax.tick_params(axis="x", labelbottom=False)
            if i == n_e // 2 and j == 1:
                hax.set_ylabel("stretches")
        first.set_xlim(0, bins[-1])
    fig.suptitle("Analysis of interventions (histograms: the dashed line is the median stretch)", fontsize=12)
    return _save(fig, path, dpi)


# ================================================================== Fig. 7: trajectory maps
EXPERT_DASH = (0, (1.2, 1.6))
_ROLLOUT_COLORS = ("#00d5ff", "#ff4fd8", "#7dff4f", "#ff9a1f", "#b58cff", "#ffffff", "#4f8bff", "#c8ff00",
                   "#ff6f91", "#00ffa2")


def _world_scene(location: str):
    """The static scene of a location name such as ``"urban/test-0"``, or None when it cannot be rebuilt."""
    from ocdrive_env.config import WorldConfig
    from ocdrive_env.locations import parse_location
    from ocdrive_env.world.sim import World

    scene, _, name = location.partition("/")
    m = re.fullmatch(r"seed-(\d+)", name)
    try:
        loc = parse_location(scene, int(m.group(1)) if m else name)
        w = World(WorldConfig(scene=scene), loc)
        w.reset(0)
    except OCDriveError:
        return None
    return w.scene


def _crop(points: np.ndarray, bounds, margin: float = 25.0, min_size: float = 80.0, max_aspect: float = 1.8):
    """The window ``(x0, y0, x1, y1)`` shown: the points plus a margin, not too small or elongated, kept
    inside the scene's ``bounds`` where it fits."""
    bx0, by0, bx1, by1 = bounds
    if len(points) == 0:
        x0, y0, x1, y1 = bounds
    else:
        (x0, y0), (x1, y1) = points.min(0) - margin, points.max(0) + margin
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w, h = max(x1 - x0, min_size), max(y1 - y0, min_size)
    w, h = max(w, h / max_aspect), max(h, w / max_aspect)
    cx = float(np.clip(cx, bx0 + w / 2, bx1 - w / 2)) if bx1 - bx0 >= w else (bx0 + bx1) / 2
    cy = float(np.clip(cy, by0 + h / 2, by1 - h / 2)) if by1 - by0 >= h else (by0 + by1) / 2
    return cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2


def _runs(flags: np.ndarray) -> list[tuple[int, int, bool]]:
    """Maximal runs ``(start, stop, flag)`` of equal flags; ``stop`` is inclusive of the next point's join."""
    out, i, n = [], 0, len(flags)
    while i < n:
        j = i
        while j + 1 < n and flags[j + 1] == flags[i]:
            j += 1
        out.append((i, min(j + 1, n - 1) + 1, bool(flags[i])))
        i = j + 1
    return out


def plot_location_map(location: str, panels: list[tuple[str, list[dict]]], path: Path, dpi: int = 150) -> Path:
    """The paper's Fig. 7 for one location: the map with every rollout's path and incidents, one panel per evaluation.

    Args:
        location: e.g. ``"urban/test-0"``.
        panels: ``(title, rollouts)`` per evaluation, each rollout a record with ``trajectory`` and ``incidents``.
    """
    import matplotlib.patheffects as pe
    from matplotlib.lines import Line2D

    from ocdrive_env.topdown import GROUND_RGB, TopDownMap

    pts = []
    for _, rs in panels:
        for r in rs:
            t = r.get("trajectory") or {}
            if t.get("x"):
                pts.append(np.column_stack([t["x"], t["y"]]))
            pts += [np.array([[i["x"], i["y"]]]) for i in r.get("incidents", []) if "x" in i and "y" in i]
    pts = np.concatenate(pts).astype(float) if pts else np.zeros((0, 2))
    pts = pts[np.isfinite(pts).all(1)]
    scene = _world_scene(location)
    if scene is None:
        warnings.warn(f"{location}: the location cannot be rebuilt; its map is drawn without the roads", stacklevel=2)
    bounds = scene.bounds if scene is not None else ((*pts.min(0), *pts.max(0)) if len(pts) else (0, 0, 100, 100))
    x0, y0, x1, y1 = _crop(pts, bounds)
    n = len(panels)
    ncol = min(n, 3)
    nrow = int(np.ceil(n / ncol))
    aspect = (y1 - y0) / (x1 - x0)
    pw = 5.2 if ncol > 1 else 7.0
    fig = _new_figure(pw * ncol, ((pw - 0.9) * aspect + 0.75) * nrow + (0.6 if ncol > 1 else 0.9))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    if scene is not None:
        k = float(np.clip(1100.0 / max(x1 - x0, y1 - y0), 1.0, 5.0))
        tdm = TopDownMap(scene, px_per_m=k)
        (c0, r0), (c1, r1) = tdm.to_px(np.array([[x0, y1], [x1, y0]]))
        Hb, Wb = tdm.base.shape[:2]
        c0, r0 = max(int(c0), 0), max(int(r0), 0)
        c1, r1 = min(int(c1) + 1, Wb), min(int(r1) + 1, Hb)
        crop = tdm.base[r0:r1, c0:c1]
        ox, oy = tdm.origin
        extent = (ox + (c0 - 0.5) / k, ox + (c1 - 0.5) / k, oy - (r1 - 0.5) / k, oy - (r0 - 0.5) / k)
    outline = [pe.Stroke(linewidth=3.6, foreground="#111111"), pe.Normal()]
    for ax, (title, rs) in zip(axes, panels):
        if scene is not None:
            ax.set_facecolor(np.array(GROUND_RGB["grass"]) / 255)
            ax.imshow(crop, extent=extent, origin="upper", interpolation="bilinear")
        else:
            ax.set_facecolor("#606060")
        handles = []
        for ri, r in enumerate(rs):
            col = _ROLLOUT_COLORS[ri % len(_ROLLOUT_COLORS)]
            t = r.get("trajectory") or {}
            xy = np.column_stack([t.get("x") or [], t.get("y") or []]).astype(float).reshape(-1, 2)
            iv = np.asarray(t.get("intervened") or np.zeros(len(xy)), bool)
            for a, b, flag in _runs(iv):
                seg = xy[a:b]
                if len(seg) < 2:
                    continue
                if flag:
                    ax.plot(seg[:, 0], seg[:, 1], color=col, linewidth=1.8, linestyle=EXPERT_DASH,
                            path_effects=[pe.Stroke(linewidth=2.8, foreground="#111111"), pe.Normal()])
                else:
                    ax.plot(seg[:, 0], seg[:, 1], color=col, linewidth=2.2, path_effects=outline,
                            solid_capstyle="round")
            if len(xy):
                ax.plot(*xy[0], marker="s", markersize=7, color=col, markeredgecolor="#111111", zorder=5)
            handles.append(Line2D([], [], color=col, linewidth=2.2,
                                  label=f"rollout {r.get('rollout', ri)}: {float(r.get('distance_m', 0.0)):.0f} m"))
            for inc in r.get("incidents", []):
                if "x" not in inc or "y" not in inc:
                    continue
                if inc.get("cause") == "collision":
                    ax.plot(inc["x"], inc["y"], "o", markersize=8, color="#ff1a1a", markeredgecolor="white",
                            markeredgewidth=1.2, zorder=6)
                else:
                    ax.plot(inc["x"], inc["y"], "^" if inc.get("cause") == "offroad" else "o", markersize=8,
                            color="#ffd400", markeredgecolor="#111111", markeredgewidth=1.0, zorder=6)
        if not rs:
            ax.text(0.5, 0.5, "no rollout here", transform=ax.transAxes, ha="center", color="white")
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=11)
        ax.set_xlabel("x (m, east)")
        ax.set_ylabel("y (m, north)")
        if handles:
            ax.legend(handles=handles, fontsize=7, loc="best", framealpha=0.85)
    for ax in axes[n:]:
        ax.set_visible(False)
    keys = [Line2D([], [], color="#888888", linewidth=2.2, label="agent driving"),
            Line2D([], [], color="#888888", linewidth=1.8, linestyle=EXPERT_DASH, label="expert took over"),
            Line2D([], [], marker="s", linestyle="none", color="#888888", markeredgecolor="#111111", label="start"),
            Line2D([], [], marker="o", linestyle="none", color="#ff1a1a", markeredgecolor="#444444", markersize=8,
                   label="collision"),
            Line2D([], [], marker="o", linestyle="none", color="#ffd400", markeredgecolor="#111111", markersize=8,
                   label="intervention: stuck"),
            Line2D([], [], marker="^", linestyle="none", color="#ffd400", markeredgecolor="#111111", markersize=8,
                   label="intervention: off-road")]
    fig.legend(handles=keys, loc="outside lower center", ncol=6 if ncol > 1 else 3, frameon=False, fontsize=9)
    fig.suptitle(f"Rollouts on {location}", fontsize=12)
    return _save(fig, path, dpi)


def plot_maps(evals: list[Evaluation], out: Path, dpi: int = 150) -> list[Path]:
    """One :func:`plot_location_map` per location any evaluation drove, ``fig7_map_<location>.png``."""
    locations = sorted({r["location"] for e in evals for r in e.rollouts},
                       key=lambda s: (SCENES.index(s.split("/")[0]) if s.split("/")[0] in SCENES else 9, s))
    paths = []
    for loc in locations:
        panels = [(e.name, [r for r in e.rollouts if r["location"] == loc]) for e in evals
                  if any(r["location"] == loc for r in e.rollouts)]
        paths.append(plot_location_map(loc, panels, out / f"fig7_map_{_slug(loc)}.png", dpi))
    return paths


# ================================================================= Figs. 4 and 8: frames
def _frame_title(p: Path) -> str:
    m = re.fullmatch(r"(urban|highway)_(.+)_(\d+)", p.stem)
    return f"{m.group(1)}/{m.group(2)} · frame {int(m.group(3))}" if m else p.stem


def plot_frames(ev: Evaluation, path: Path, max_frames: int = 12, columns: int = 3, dpi: int = 150) -> Path | None:
    """Figs. 4 and 8: up to ``max_frames`` saved frames of one evaluation through :func:`draw_attention_frame`.

    Returns None when the evaluation saved no frames.
    """
    files = ev.frames
    if not files:
        return None
    if len(files) > max_frames:
        files = [files[i] for i in np.linspace(0, len(files) - 1, max_frames).round().astype(int)]
    tiles = [draw_attention_frame(**load_frame(f)) for f in files]
    ncol = min(columns, len(tiles))
    nrow = int(np.ceil(len(tiles) / ncol))
    th, tw = tiles[0].shape[:2]
    fig = _new_figure(4.8 * ncol, (4.8 * th / tw + 0.3) * nrow + (0.65 if ncol == 3 else 1.1))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, f, tile in zip(axes, files, tiles):
        ax.imshow(tile, interpolation="antialiased")
        ax.set_title(_frame_title(f), fontsize=9)
        ax.set_axis_off()
    for ax in axes[len(tiles):]:
        ax.set_visible(False)
    width = int(4.8 * ncol * 13)            # characters of a 10 pt line across the figure
    caption = [f"{ev.name}: box colour = selector weight relative to the frame's largest (blue low, red high), "
               "thick = kept, dashed = dropped; heat map = pixel attention.",
               "Footer: the chosen action (grid columns left / straight / right, rows fast / slow / stop) and the speed."]
    fig.suptitle("\n".join(textwrap.fill(c, width) for c in caption), fontsize=10)
    return _save(fig, path, dpi)


# ==================================================================================== table
TABLE_COLUMNS = (
    ("distance_m", "distance (m)"),
    ("collisions", "collisions"),
    ("interventions", "interventions"),
    ("collisions_per_100m", "collisions / 100 m"),
    ("interventions_per_100m", "interventions / 100 m"),
    ("distance_between_interventions_m", "distance between interventions (m)"),
)


def metrics_rows(evals: list[Evaluation]) -> list[dict]:
    """One row per evaluation and scope (overall, each scene, each location), every statistic as a float."""
    rows = []
    for e in evals:
        for scope, m in e.scopes():
            row = {"evaluation": e.name, "model": e.model, "boxes": e.boxes or "", "scope": scope,
                   "n_rollouts": m["n_rollouts"]}
            for key, _ in TABLE_COLUMNS:
                for part in ("mean", "ci_low", "ci_high"):
                    row[f"{key}_{part}"] = m[key][part]
            for kind in KINDS:
                row[f"collisions_{kind}"] = m["collisions_by_kind"].get(kind, 0)
            for cause in CAUSES:
                row[f"interventions_{cause}"] = m["interventions_by_cause"].get(cause, 0)
            row["eval_dir"] = str(e.path)
            rows.append(row)
    return rows


def _cell(row: dict, key: str) -> str:
    mean, lo, hi = row[f"{key}_mean"], row[f"{key}_ci_low"], row[f"{key}_ci_high"]
    if not np.isfinite(mean):
        return "n/a"
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return _fmt(mean)
    return f"{_fmt(mean)} [{_fmt(lo)}, {_fmt(hi)}]"


def markdown_table(rows: list[dict]) -> str:
    """A GitHub markdown table of ``rows`` (means with their 95% intervals)."""
    head = ["evaluation", "scope", "rollouts"] + [name for _, name in TABLE_COLUMNS] + \
        ["collisions by kind (veh/ped/static)", "interventions by cause (coll/stuck/off-road)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + "|"]
    for r in rows:
        cells = [r["evaluation"], r["scope"], str(r["n_rollouts"])] + [_cell(r, k) for k, _ in TABLE_COLUMNS]
        cells.append("/".join(str(r[f"collisions_{k}"]) for k in KINDS))
        cells.append("/".join(str(r[f"interventions_{c}"]) for c in CAUSES))
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


def write_tables(evals: list[Evaluation], out: Path) -> tuple[Path, Path, str]:
    """``table.csv`` (every scope, full precision) and ``table.md``; returns both paths and the printed table."""
    rows = metrics_rows(evals)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "table.csv"
    with csv_path.open("w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    main_rows = [r for r in rows if "/" not in r["scope"]]
    loc_rows = [r for r in rows if "/" in r["scope"]]
    printed = markdown_table(main_rows)
    note = _protocol_note(evals)
    md = ["# Closed-loop evaluation", "",
          "Mean over rollouts [95% bootstrap interval]" + (f"; {note}." if note else "."), "", printed, ""]
    if loc_rows:
        md += ["## Per location", "", markdown_table(loc_rows), ""]
    md_path = out / "table.md"
    md_path.write_text("\n".join(md))
    return md_path, csv_path, printed


# =================================================================================== report
def write_report(eval_dirs: list[str | Path], out: str | Path, max_frames: int = 12, dpi: int = 150) -> dict:
    """Every figure and table of the given evaluation directories, written into ``out``.

    Returns:
        ``{"evaluations": [Evaluation], "figures": [Path], "tables": [Path], "table": str}``.
    Raises:
        ReportError: an evaluation directory cannot be read (nothing is written then).
    """
    if not eval_dirs:
        raise ReportError("no evaluation directory given; give at least one written by python -m ocdrive_agents.rollout")
    evals = [load_evaluation(d) for d in eval_dirs]
    _unique_names(evals)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} exists and is not a directory; give a directory to write the report into")
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path, printed = write_tables(evals, out)
    figures = [plot_performance(evals, out / "fig5_driving_performance.png", dpi),
               plot_interventions(evals, out / "fig6_interventions.png", dpi)]
    figures += plot_maps(evals, out, dpi)
    used: set[str] = set()
    for e in evals:
        slug = _slug(e.name)
        while slug in used:
            slug += "_"
        used.add(slug)
        p = plot_frames(e, out / f"fig4_frames_{slug}.png", max_frames=max_frames, dpi=dpi)
        if p is not None:
            figures.append(p)
    return {"evaluations": evals, "figures": figures, "tables": [md, csv_path], "table": printed}


def _parser() -> argparse.ArgumentParser:
    doc = re.sub(r":func:`([^`]+)`", r"\1", __doc__).replace("``", "")
    ap = argparse.ArgumentParser(
        prog="python -m ocdrive_agents.report", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=doc.split("\n\n")[0].split(": ", 1)[0] + ".\n\n" + "\n\n".join(doc.split("\n\n")[1:]),
        epilog="Exit codes: 0 done, 1 an evaluation directory cannot be read (one line on stderr), 2 bad arguments.")
    ap.add_argument("evals", nargs="+", metavar="EVAL",
                    help="evaluation directories written by python -m ocdrive_agents.rollout --out "
                         "(each with metrics.json; rollouts/ and frames/ are used when present)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="directory for the figures and tables, created if missing (default: EVAL/report of the "
                         "first EVAL)")
    ap.add_argument("--max-frames", type=int, default=12, metavar="N",
                    help="most frames per contact sheet, evenly spaced over the saved ones (default: 12)")
    ap.add_argument("--dpi", type=int, default=150, help="resolution of the PNG figures in dots per inch (default: 150)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:          # --help (0) or a usage error (2, already printed)
        return int(exc.code or 0)
    if args.max_frames < 1 or not 30 <= args.dpi <= 600:
        print(f"error: --max-frames must be >= 1 and --dpi in [30, 600]; got {args.max_frames} and {args.dpi}",
              file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path(args.evals[0]) / "report"
    try:
        res = write_report(args.evals, out, max_frames=args.max_frames, dpi=args.dpi)
    except OCDriveError as exc:        # ReportError included
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(res["table"])
    print(f"\nwrote {len(res['figures'])} figures and table.md, table.csv to {out}")
    return 0
