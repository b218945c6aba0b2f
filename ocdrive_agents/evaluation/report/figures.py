"""The paper's Fig. 5 (driving performance with 95% intervals) and Fig. 6 (interventions by cause,
and the distance driven between them), drawn from checked :class:`~.load.Evaluation` objects."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from ocdrive_agents.names import CAUSE_LABELS, INCIDENT_CAUSES

from .load import Evaluation, protocol_note, scene_order
from .style import CAUSE_COLORS, FAMILIES, NOISY_HATCH, box_style, fmt, model_color, new_figure, save, scope_title

#: Fig. 5's three panels, in the paper's order: key, axis label (with units).
PERFORMANCE_METRICS = (
    ("distance_between_interventions_m", "distance between\ninterventions (m, log)"),
    ("interventions_per_100m", "interventions per 100 m"),
    ("collisions_per_100m", "collisions per 100 m"),
)
LOG_METRICS = frozenset({"distance_between_interventions_m"})
"""Fig. 5's panels on a log axis: the expert drives kilometres between interventions, the models tens of metres."""
_MUTED = "#777777"


# ========================================================================= Fig. 5: bars
def _bar(ax, x: float, width: float, e: Evaluation, m: dict | None, key: str, others: dict[str, str],
         base: float = 0.0) -> float:
    """One evaluation's bar of ``key`` at ``x`` with its interval and value, rising from ``base``
    (0, or the floor of a log axis, where an interval's low end is clipped); returns the height it
    needs (0 for "not run" and "n/a")."""
    if m is None:
        ax.text(x, base, "not\nrun", ha="center", va="bottom", fontsize=7, color=_MUTED)
        return 0.0
    st = m[key]
    mean, lo, hi = st["mean"], st["ci_low"], st["ci_high"]
    if not np.isfinite(mean) or (base > 0 and mean <= 0):     # nothing to draw (or no bar on a log axis)
        ax.text(x, base, "n/a" if not np.isfinite(mean) else fmt(mean), ha="center", va="bottom", fontsize=7,
                color=_MUTED)
        return 0.0
    err, top = None, mean
    if np.isfinite(lo) and np.isfinite(hi):
        err = [[max(mean - max(lo, base), 0.0)], [max(hi - mean, 0.0)]]
        top = hi
    ax.bar(x, mean - base, width * 0.92, bottom=base, yerr=err, capsize=3, color=model_color(e.model, others),
           **box_style(e.boxes, "none"), linewidth=0.0, error_kw={"elinewidth": 1.0, "ecolor": "#222222"})
    ax.annotate(fmt(mean), (x, top), xytext=(0, 2), textcoords="offset points", ha="center",
                va="bottom", fontsize=7, color="#333333")
    return max(top, mean)


def _performance_panel(ax, slots: dict[str, list[Evaluation]], width: float, scene: str, key: str,
                       others: dict[str, str], base: float = 0.0) -> float:
    """The bars of ``key`` in ``scene`` from ``base``, one group of bars per label group; returns the tallest."""
    row_max = 0.0
    for gi, members in enumerate(slots.values()):
        for j, e in enumerate(members):
            m = e.metrics["overall"] if scene == "overall" else e.metrics["per_scene"].get(scene)
            x = gi + (j - (len(members) - 1) / 2) * width
            row_max = max(row_max, _bar(ax, x, width, e, m, key, others, base))
    n = len(slots)
    ax.set_xticks(range(n), list(slots), rotation=25, ha="right")
    ax.set_xlim(-0.6, n - 0.4)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    ax.spines[["top", "right"]].set_visible(False)
    return row_max


def log_floor(evals: list[Evaluation], scenes: list[str], key: str) -> float:
    """The bottom of ``key``'s log axis: the power of ten at or below the smallest positive mean or
    interval low end of ``evals`` in ``scenes`` (1 when there is none)."""
    vals = []
    for e in evals:
        for scene in scenes:
            m = e.metrics["overall"] if scene == "overall" else e.metrics.get("per_scene", {}).get(scene)
            if m is not None:
                vals += [m[key][k] for k in ("mean", "ci_low")]
    pos = [v for v in vals if np.isfinite(v) and v > 0]
    return float(10.0 ** np.floor(np.log10(min(pos)))) if pos else 1.0


def _log_axis(ax) -> None:
    """Plain numbers on a log axis ("10", "100", "1,000"), fainter lines at the minor ticks."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:,.0f}" if v >= 1 else f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.grid(axis="y", which="minor", alpha=0.12)


def _performance_legend(fig, evals: list[Evaluation], others: dict[str, str], n_scenes: int) -> None:
    """The families present, models outside them, and the box-stream key when noisy boxes appear."""
    from matplotlib.patches import Patch

    handles = [Patch(color=col, label=name) for name, models, col in FAMILIES if any(e.model in models for e in evals)]
    handles += [Patch(color=col, label=model) for model, col in others.items()]
    if any(e.boxes == "noisy" for e in evals):
        handles += [Patch(facecolor="#bbbbbb", label="ground-truth boxes"),
                    Patch(facecolor="#bbbbbb", hatch=NOISY_HATCH, edgecolor="white", label="noisy-detector boxes")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 3 if n_scenes < 2 else 5),
               frameon=False)


def performance_figure(evals: list[Evaluation]):
    """The paper's Fig. 5 as a matplotlib ``Figure``: a row per metric of :data:`PERFORMANCE_METRICS`
    (those of :data:`LOG_METRICS` on a log axis), a column per scene, a bar per evaluation with its
    95% interval."""
    scenes = scene_order({k for e in evals for k in e.metrics.get("per_scene", {})})
    if not scenes or any(not e.metrics.get("per_scene") for e in evals):
        scenes.append("overall")              # an evaluation without a per-scene split shows in "all locations"
    # bars of one group (same model label) side by side, one per box stream
    slots: dict[str, list[Evaluation]] = {g: [e for e in evals if e.group == g]
                                          for g in dict.fromkeys(e.group for e in evals)}
    width = min(0.5, 0.8 / max(len(v) for v in slots.values()))
    others: dict[str, str] = {}
    fig_w = max(7.5, 1.0 + (1.3 + 0.45 * len(evals)) * len(scenes) * 1.35)
    fig = new_figure(fig_w, 9.0)
    axes = fig.subplots(len(PERFORMANCE_METRICS), len(scenes), squeeze=False, sharex=True, sharey="row")
    for r, (key, ylabel) in enumerate(PERFORMANCE_METRICS):
        log = key in LOG_METRICS
        base = log_floor(evals, scenes, key) if log else 0.0
        row_max = 0.0
        for c, scene in enumerate(scenes):
            if log:
                _log_axis(axes[r, c])
            row_max = max(row_max, _performance_panel(axes[r, c], slots, width, scene, key, others, base))
            if r == 0:
                axes[r, c].set_title(scope_title(scene), fontsize=12)
            if c == 0:
                axes[r, c].set_ylabel(ylabel)
        if log:                               # room for the value labels: a third of a decade above the tallest
            axes[r, 0].set_ylim(base, max(row_max, base * 10) * 10 ** 0.35)
        else:
            axes[r, 0].set_ylim(0, row_max * 1.18 if row_max > 0 else 1.0)
    _performance_legend(fig, evals, others, len(scenes))
    note = protocol_note(evals)
    sub = f"mean over rollouts with its 95% bootstrap interval{'; ' + note if note else ''}"
    fig.suptitle("Closed-loop driving performance\n" + textwrap.fill(sub, int(fig_w * 12)), fontsize=12)
    return fig


def plot_performance(evals: list[Evaluation], path: Path, dpi: int = 150) -> Path:
    """The paper's Fig. 5 (:func:`performance_figure`) written to ``path`` as a PNG; returns ``path``."""
    return save(performance_figure(evals), path, dpi)


# ============================================================ Fig. 6: causes and histograms
def _cause_row(ax, y: int, counts: dict[str, int]) -> None:
    """Row ``y`` of the cause panel: the shares of ``counts`` as stacked bars, and their total."""
    total = sum(counts.get(c, 0) for c in INCIDENT_CAUSES)
    left = 0.0
    for c in INCIDENT_CAUSES:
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


def _cause_panel(ax, rows: list[tuple[Evaluation, str, dict]]) -> None:
    """Fig. 6's left panel: one row of cause shares per evaluation and scene."""
    from matplotlib.patches import Patch

    for y, (_, _, m) in enumerate(rows):
        _cause_row(ax, y, m["interventions_by_cause"])
    ylabels = [f"{e.name} · {scene if scene != 'overall' else 'all'}" for e, scene, _ in rows]
    ax.set_yticks(range(len(rows)), ylabels, fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(0, 1.15)
    ax.set_xticks([0, 0.25, 0.5, 0.75, 1.0], ["0", "25", "50", "75", "100"])
    ax.set_xlabel("share of interventions (%)")
    ax.set_title("Interventions by cause")
    ax.spines[["top", "right"]].set_visible(False)
    ax.legend(handles=[Patch(color=CAUSE_COLORS[c], label=CAUSE_LABELS[c]) for c in INCIDENT_CAUSES],
              loc="lower center", bbox_to_anchor=(0.45, 1.02 + 0.25 / max(len(rows), 1)), ncol=3, frameon=False,
              fontsize=8)


def _histogram(hax, v: np.ndarray | None, bins: np.ndarray, e: Evaluation, others: dict[str, str]) -> None:
    """One evaluation's stretches ``v`` (metres; None: not run in this scene) with the median dashed."""
    if v is None or len(v) == 0:
        text = "not run" if v is None else "no completed stretch between two interventions"
        hax.text(0.5, 0.5, text, ha="center", va="center", transform=hax.transAxes, color="#888888", fontsize=8)
        hax.set_yticks([])
    else:
        hax.hist(v, bins=bins, color=model_color(e.model, others), rwidth=0.9, **box_style(e.boxes),
                 linewidth=0.0)
        hax.axvline(float(np.median(v)), color="#222222", linewidth=1.0, linestyle="--")
        hax.yaxis.get_major_locator().set_params(integer=True, nbins=3)
        hax.tick_params(axis="y", labelsize=7)
        hax.set_ylim(0, hax.get_ylim()[1] * 1.35)
    hax.text(0.99, 0.95, f"{e.name}" + (f"\nn={len(v)}, median {fmt(float(np.median(v)))} m"
                                         if v is not None and len(v) else ""),
             ha="right", va="top", transform=hax.transAxes, fontsize=7, color="#222222")
    hax.spines[["top", "right"]].set_visible(False)
    hax.grid(axis="x", alpha=0.3)


def _histogram_column(fig, gs, j: int, scene: str, rows: list[tuple[Evaluation, str, dict]],
                      evals: list[Evaluation], others: dict[str, str]) -> None:
    """Column ``j``: one histogram per evaluation of the distances between interventions in
    ``scene``, on bins shared by the column."""
    lists = {id(e): np.asarray(m["distance_between_interventions_list"], float) for e, s, m in rows if s == scene}
    lists = {k: v[np.isfinite(v)] for k, v in lists.items()}
    allv = np.concatenate(list(lists.values())) if lists else np.zeros(0)
    hi = float(allv.max()) if len(allv) and allv.max() > 0 else 1.0
    bins = np.linspace(0.0, hi * 1.0001, min(16, max(6, int(np.sqrt(len(allv))) + 4)))
    n_e = len(evals)
    first = None
    for i, e in enumerate(evals):
        hax = fig.add_subplot(gs[i, j], sharex=first)
        first = first or hax
        _histogram(hax, lists.get(id(e)), bins, e, others)
        if i == 0:
            hax.set_title(f"{scope_title(scene)}: distance between interventions", fontsize=10)
        if i == n_e - 1:
            hax.set_xlabel("distance between interventions (m)")
        else:
            hax.tick_params(axis="x", labelbottom=False)
        if i == n_e // 2 and j == 1:
            hax.set_ylabel("stretches")
    first.set_xlim(0, bins[-1])


def plot_interventions(evals: list[Evaluation], path: Path, dpi: int = 150) -> Path:
    """The paper's Fig. 6: share of interventions by cause, and the distance between interventions."""
    scenes = scene_order({k for e in evals for k in e.metrics.get("per_scene", {})})
    rows = [(e, s, e.metrics["per_scene"][s]) for s in scenes for e in evals if s in e.metrics["per_scene"]]
    flat = [(e, "overall", e.metrics["overall"]) for e in evals if not e.metrics.get("per_scene")]
    if flat:                                  # evaluations without a per-scene split: "all locations"
        rows += flat
        scenes.append("overall")
    others: dict[str, str] = {}
    n_e = len(evals)
    fig = new_figure(5.6 + 4.6 * len(scenes), max(4.6, 1.7 + max(0.4 * len(rows), 0.95 * n_e)))
    gs = fig.add_gridspec(n_e, 1 + len(scenes), width_ratios=[1.3] + [1.0] * len(scenes))
    _cause_panel(fig.add_subplot(gs[:, 0]), rows)
    # small multiples: one histogram per evaluation (rows) and scene (columns), shared bins per scene
    for j, scene in enumerate(scenes, start=1):
        _histogram_column(fig, gs, j, scene, rows, evals, others)
    fig.suptitle("Analysis of interventions (histograms: the dashed line is the median stretch)", fontsize=12)
    return save(fig, path, dpi)
