"""The paper's Fig. 7: a top-down map of each location with every rollout's path (dotted where the
expert had taken over), collisions as red dots and the other interventions as yellow markers, one
panel per evaluation."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from ocdrive_env.spec import SCENES
from ocdrive_env.errors import OCDriveError

from .load import Evaluation
from .style import new_figure, save, slug

EXPERT_DASH = (0, (1.2, 1.6))
"""Line style of the stretches the expert drove."""
_ROLLOUT_COLORS = ("#00d5ff", "#ff4fd8", "#7dff4f", "#ff9a1f", "#b58cff", "#ffffff", "#4f8bff", "#c8ff00",
                   "#ff6f91", "#00ffa2")
_EDGE = "#111111"
_COLLISION_RED = "#ff1a1a"
_INCIDENT_YELLOW = "#ffd400"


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


def _map_points(panels: list[tuple[str, list[dict]]]) -> np.ndarray:
    """``float[N, 2]``: every finite path point and incident position of the panels' rollouts."""
    pts = []
    for _, rs in panels:
        for r in rs:
            t = r.get("trajectory") or {}
            if t.get("x"):
                pts.append(np.column_stack([t["x"], t["y"]]))
            pts += [np.array([[i["x"], i["y"]]]) for i in r.get("incidents", []) if "x" in i and "y" in i]
    pts = np.concatenate(pts).astype(float) if pts else np.zeros((0, 2))
    return pts[np.isfinite(pts).all(1)]


def _background(scene, window: tuple[float, float, float, float]) -> tuple[np.ndarray, tuple]:
    """The top-down picture of ``scene`` cut to ``window`` (``uint8[h, w, 3]``) and its extent in metres,
    at up to 5 pixels per metre."""
    from ocdrive_env.sensors.topdown import TopDownMap

    x0, y0, x1, y1 = window
    k = float(np.clip(1100.0 / max(x1 - x0, y1 - y0), 1.0, 5.0))
    tdm = TopDownMap(scene, px_per_m=k)
    (c0, r0), (c1, r1) = tdm.to_px(np.array([[x0, y1], [x1, y0]]))
    Hb, Wb = tdm.base.shape[:2]
    c0, r0 = max(int(c0), 0), max(int(r0), 0)
    c1, r1 = min(int(c1) + 1, Wb), min(int(r1) + 1, Hb)
    crop = tdm.base[r0:r1, c0:c1]
    ox, oy = tdm.origin
    extent = (ox + (c0 - 0.5) / k, ox + (c1 - 0.5) / k, oy - (r1 - 0.5) / k, oy - (r0 - 0.5) / k)
    return crop, extent


def _draw_path(ax, xy: np.ndarray, iv: np.ndarray, col: str) -> None:
    """The path ``xy`` ``float[N, 2]``: solid (outlined) where the agent drove, dotted where the
    expert did (``iv`` ``bool[N]``)."""
    import matplotlib.patheffects as pe

    outline = [pe.Stroke(linewidth=3.6, foreground=_EDGE), pe.Normal()]
    for a, b, flag in _runs(iv):
        seg = xy[a:b]
        if len(seg) < 2:
            continue
        if flag:
            ax.plot(seg[:, 0], seg[:, 1], color=col, linewidth=1.8, linestyle=EXPERT_DASH,
                    path_effects=[pe.Stroke(linewidth=2.8, foreground=_EDGE), pe.Normal()])
        else:
            ax.plot(seg[:, 0], seg[:, 1], color=col, linewidth=2.2, path_effects=outline, solid_capstyle="round")


def _draw_incidents(ax, incidents: list[dict]) -> None:
    """Collisions as red dots, stuck as yellow dots, off-road as yellow triangles."""
    for inc in incidents:
        if "x" not in inc or "y" not in inc:
            continue
        if inc.get("cause") == "collision":
            ax.plot(inc["x"], inc["y"], "o", markersize=8, color=_COLLISION_RED, markeredgecolor="white",
                    markeredgewidth=1.2, zorder=6)
        else:
            ax.plot(inc["x"], inc["y"], "^" if inc.get("cause") == "offroad" else "o", markersize=8,
                    color=_INCIDENT_YELLOW, markeredgecolor=_EDGE, markeredgewidth=1.0, zorder=6)


def _draw_rollout(ax, r: dict, ri: int):
    """Rollout number ``ri`` of a panel: its path, start and incidents; returns its legend handle."""
    from matplotlib.lines import Line2D

    col = _ROLLOUT_COLORS[ri % len(_ROLLOUT_COLORS)]
    t = r.get("trajectory") or {}
    xy = np.column_stack([t.get("x") or [], t.get("y") or []]).astype(float).reshape(-1, 2)
    iv = np.asarray(t.get("intervened") or np.zeros(len(xy)), bool)
    _draw_path(ax, xy, iv, col)
    if len(xy):
        ax.plot(*xy[0], marker="s", markersize=7, color=col, markeredgecolor=_EDGE, zorder=5)
    handle = Line2D([], [], color=col, linewidth=2.2,
                    label=f"rollout {r.get('rollout', ri)}: {float(r.get('distance_m', 0.0)):.0f} m")
    _draw_incidents(ax, r.get("incidents", []))
    return handle


def _map_panel(ax, title: str, rs: list[dict], window: tuple, background) -> None:
    """One evaluation's panel: the map (``(crop, extent)``, or None for a grey ground) and its rollouts."""
    from ocdrive_env.sensors.topdown import GROUND_RGB

    if background is not None:
        crop, extent = background
        ax.set_facecolor(np.array(GROUND_RGB["grass"]) / 255)
        ax.imshow(crop, extent=extent, origin="upper", interpolation="bilinear")
    else:
        ax.set_facecolor("#606060")
    handles = [_draw_rollout(ax, r, ri) for ri, r in enumerate(rs)]
    if not rs:
        ax.text(0.5, 0.5, "no rollout here", transform=ax.transAxes, ha="center", color="white")
    x0, y0, x1, y1 = window
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=11)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    if handles:
        ax.legend(handles=handles, fontsize=7, loc="best", framealpha=0.85)


def _map_keys() -> list:
    """The figure's legend: the line styles and the incident markers."""
    from matplotlib.lines import Line2D

    grey = "#888888"
    return [Line2D([], [], color=grey, linewidth=2.2, label="agent driving"),
            Line2D([], [], color=grey, linewidth=1.8, linestyle=EXPERT_DASH, label="expert took over"),
            Line2D([], [], marker="s", linestyle="none", color=grey, markeredgecolor=_EDGE, label="start"),
            Line2D([], [], marker="o", linestyle="none", color=_COLLISION_RED, markeredgecolor="#444444",
                   markersize=8, label="collision"),
            Line2D([], [], marker="o", linestyle="none", color=_INCIDENT_YELLOW, markeredgecolor=_EDGE,
                   markersize=8, label="intervention: stuck"),
            Line2D([], [], marker="^", linestyle="none", color=_INCIDENT_YELLOW, markeredgecolor=_EDGE,
                   markersize=8, label="intervention: off-road")]


def plot_location_map(location: str, panels: list[tuple[str, list[dict]]], path: Path, dpi: int = 150) -> Path:
    """The paper's Fig. 7 for one location: the map with every rollout's path and incidents, one panel per evaluation.

    Args:
        location: e.g. ``"urban/test-0"``.
        panels: ``(title, rollouts)`` per evaluation, each rollout a record with ``trajectory`` and ``incidents``.
    """
    pts = _map_points(panels)
    scene = _world_scene(location)
    if scene is None:
        warnings.warn(f"{location}: the location cannot be rebuilt; its map is drawn without the roads", stacklevel=2)
    bounds = scene.bounds if scene is not None else ((*pts.min(0), *pts.max(0)) if len(pts) else (0, 0, 100, 100))
    window = x0, y0, x1, y1 = _crop(pts, bounds)
    n = len(panels)
    ncol = min(n, 3)
    nrow = int(np.ceil(n / ncol))
    aspect = (y1 - y0) / (x1 - x0)
    pw = 5.2 if ncol > 1 else 7.0
    fig = new_figure(pw * ncol, ((pw - 0.9) * aspect + 0.75) * nrow + (0.6 if ncol > 1 else 0.9))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    background = _background(scene, window) if scene is not None else None
    for ax, (title, rs) in zip(axes, panels):
        _map_panel(ax, title, rs, window, background)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.legend(handles=_map_keys(), loc="outside lower center", ncol=6 if ncol > 1 else 3, frameon=False, fontsize=9)
    fig.suptitle(f"Rollouts on {location}", fontsize=12)
    return save(fig, path, dpi)


def _location_key(location: str) -> tuple[int, str]:
    """Locations by scene (in :data:`~ocdrive_env.spec.SCENES` order, unknown scenes last), then by name."""
    scene = location.split("/")[0]
    return (SCENES.index(scene) if scene in SCENES else len(SCENES), location)


def plot_maps(evals: list[Evaluation], out: Path, dpi: int = 150) -> list[Path]:
    """One :func:`plot_location_map` per location any evaluation drove, ``fig7_map_<location>.png``."""
    locations = sorted({r["location"] for e in evals for r in e.rollouts}, key=_location_key)
    paths = []
    for loc in locations:
        panels = [(e.name, [r for r in e.rollouts if r["location"] == loc]) for e in evals
                  if any(r["location"] == loc for r in e.rollouts)]
        paths.append(plot_location_map(loc, panels, out / f"fig7_map_{slug(loc)}.png", dpi))
    return paths
