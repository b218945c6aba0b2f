"""The look every figure of the report shares: model and cause colours, the noisy-box hatch, number
formatting, file names, and the figure itself (constrained layout, white background)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ocdrive_agents.names import OBJECT_AGNOSTIC, OBJECT_MODELS, REFERENCE_DRIVERS

EXPERT_DRIVERS: tuple[str, ...] = tuple(d for d in REFERENCE_DRIVERS if d.startswith("expert"))
"""The expert and the expert through the PID: the grey references."""

#: Model colours as in the paper: object-centric green, object-agnostic blue; the expert grey.
MODEL_COLORS = {
    "baseline": "#1f5fa8", "pixel_attention": "#62a6dd",
    "dense": "#8ccf7e", "sparse": "#2e9e44", "sparse_concat": "#146b2b", "heuristic": "#b3c23a",
    "expert": "#4d4d4d", "expert-pid": "#9a9a9a", "expert-pid-soft": "#b8b8b8",
}
FAMILIES = (("object-centric", OBJECT_MODELS, "#2e9e44"),
            ("object-agnostic", OBJECT_AGNOSTIC, "#1f5fa8"),
            ("expert", EXPERT_DRIVERS, "#4d4d4d"))
"""Legend entries of the model families: name, models, colour."""
OTHER_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")
"""Colours of models outside :data:`MODEL_COLORS`, handed out in order of appearance."""
CAUSE_COLORS = {"collision": "#d62728", "stuck": "#f2b701", "offroad": "#8e6cc0"}
NOISY_HATCH = "///"
"""Bars and histograms of evaluations on the noisy detector's boxes are hatched."""


def model_color(model: str, others: dict[str, str]) -> str:
    """The colour of ``model``; one outside :data:`MODEL_COLORS` gets the next of :data:`OTHER_COLORS`,
    remembered in ``others`` (the figure's legend lists them)."""
    if model in MODEL_COLORS:
        return MODEL_COLORS[model]
    if model not in others:
        others[model] = OTHER_COLORS[len(others) % len(OTHER_COLORS)]
    return others[model]


def box_style(boxes: str | None, edge: str | None = None) -> dict:
    """Hatch and edge colour of a bar or histogram for evaluations on ``boxes``: noisy boxes hatched
    with white edges, others plain with edge colour ``edge``."""
    noisy = boxes == "noisy"
    return {"hatch": NOISY_HATCH if noisy else None, "edgecolor": "white" if noisy else edge}


def fmt(v: float) -> str:
    """A number with about three significant digits ("1234", "56.7", "0.89"), "n/a" when not finite."""
    if not np.isfinite(v):
        return "n/a"
    a = abs(v)
    return f"{v:.0f}" if a >= 100 else f"{v:.1f}" if a >= 10 else f"{v:.2f}"


def slug(text: str) -> str:
    """``text`` as a file-name part: "urban/test-0" -> "urban_test-0"."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text.replace("/", "_")).strip("_") or "eval"


def scope_title(scene: str) -> str:
    """How a panel names a scene: "Urban", "Highway", or "All locations" for the overall scope."""
    return scene.capitalize() if scene != "overall" else "All locations"


def new_figure(w_in: float, h_in: float):
    """A matplotlib ``Figure`` of ``w_in`` x ``h_in`` inches with constrained layout (no pyplot state)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(w_in, h_in), dpi=100, layout="constrained")


def save(fig, path: Path, dpi: int) -> Path:
    """Write ``fig`` as a PNG at ``dpi`` on white, creating the folder; returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, facecolor="white")
    return path
