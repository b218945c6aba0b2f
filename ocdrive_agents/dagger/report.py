"""What a DAgger run reports per round: the row of ``dagger.json``, its one-line summary, the
table ``dagger.csv`` and the figure ``dagger.png`` (interventions per 100 m against round)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ocdrive_agents.files import atomic_write

CSV_NAME = "dagger.csv"
PLOT_NAME = "dagger.png"
TENSORBOARD_DIR = "tb"
"""TensorBoard scalars of the rounds (:func:`write_tensorboard`)."""

METRICS = ("interventions_per_100m", "collisions_per_100m", "distance_between_interventions_m")
"""The closed-loop metrics of a round's row, each ``{"mean", "ci_low", "ci_high"}`` (95%)."""

_STATS = ("mean", "ci_low", "ci_high")


# ------------------------------------------------------------------------------ a round's row
def training_columns(summary: dict) -> dict:
    """A round's training results from its ``train.json``: the last epoch's validation loss and
    accuracy, and the frames it trained on (None where not recorded)."""
    hist = summary.get("history") or []
    v = (hist[-1].get("val") if hist else None) or {}
    return {"val_loss": v.get("loss"), "val_accuracy": v.get("accuracy"),
            "train_frames": (summary.get("split") or {}).get("train_frames")}


def evaluation_columns(metrics: dict | None) -> dict:
    """A round's closed-loop results from its ``metrics.json`` (None: not evaluated): each of
    :data:`METRICS` with its interval, the distance driven (m) and the rollouts."""
    if metrics is None:
        return {m: None for m in METRICS}
    o = metrics["overall"]
    # a rate of no distance driven is None (JSON null), not a number
    row = {m: None if o[m]["mean"] is None else {k: float(o[m][k]) for k in _STATS} for m in METRICS}
    row["eval_distance_m"] = float(o["distance_m"]["mean"]) * int(o["n_rollouts"])
    row["eval_rollouts"] = int(o["n_rollouts"])
    return row


def summary_line(row: dict) -> str:
    """One line saying how the round went (beta, frames, share the learner drove, validation,
    interventions, seconds spent collecting + training + evaluating)."""
    parts = [f"round {row['round']}: beta {row['beta']:.3f}, {row['frames_collected']} frames "
             f"({row['learner_share']:.0%} driven by the learner), aggregate {row['aggregate_frames']}"]
    if row.get("collection_interventions_per_100m") is not None:
        causes = ", ".join(f"{k} {v}" for k, v in row["collection_takeovers"].items() if v)
        parts.append(f"while collecting {row['collection_interventions_per_100m']:.2f} take-overs/100m"
                     f"{' (' + causes + ')' if causes else ''}")
    if row.get("val_loss") is not None:
        parts.append(f"val loss {row['val_loss']:.3f} acc {row['val_accuracy']:.3f}")
    iv = row.get("interventions_per_100m")
    if iv:
        parts.append(f"interventions/100m {iv['mean']:.3f} [{iv['ci_low']:.3f}, {iv['ci_high']:.3f}]")
    elif "interventions_per_100m" in row and row.get("eval_rollouts"):
        parts.append("interventions/100m n/a (no distance driven)")
    d = row.get("vs_round0")
    if d:
        parts.append(f"vs round 0 {d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}] (paired)")
    s = row["seconds"]
    parts.append(f"{s['collect'] or 0:.0f}+{s['train']:.0f}+{s['eval']:.0f} s")
    return ", ".join(parts)


# ------------------------------------------------------------------------------ table and figure
def _csv_row(r: dict) -> list:
    vals = [r["round"], f"{r['beta']:.6g}", r["frames_collected"], f"{r['learner_share']:.4f}",
            r["aggregate_frames"], r.get("train_frames", ""),
            "" if r.get("val_loss") is None else f"{r['val_loss']:.6f}",
            "" if r.get("val_accuracy") is None else f"{r['val_accuracy']:.6f}"]
    for m in METRICS:
        s = r.get(m)
        vals += ["", "", ""] if s is None else [f"{s[k]:.6g}" for k in _STATS]
    vals.append("" if r.get("eval_distance_m") is None else f"{r['eval_distance_m'] / 1000:.4f}")
    c = r.get("collection_interventions_per_100m")
    vals.append("" if c is None else f"{c:.6g}")
    d = r.get("vs_round0")
    vals += ["", "", ""] if d is None else [f"{d[k]:.6g}" for k in _STATS]
    return vals


def write_table(out: Path, doc: dict) -> None:
    """``dagger.csv`` and ``dagger.png`` in ``out`` from the rows of ``dagger.json`` (``doc``)."""
    cols = ["round", "beta", "frames_collected", "learner_share", "aggregate_frames", "train_frames", "val_loss",
            "val_accuracy"] + [f"{m}_{s}" for m in METRICS for s in _STATS] + ["eval_km",
            "collection_interventions_per_100m"] + [f"vs_round0_{s}" for s in _STATS]

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in doc["rounds"]:
                w.writerow(_csv_row(r))

    atomic_write(out / CSV_NAME, write)
    plot(out / PLOT_NAME, doc)
    write_tensorboard(out / TENSORBOARD_DIR, doc)


def write_tensorboard(tb: Path, doc: dict) -> None:
    """The rounds as TensorBoard scalars in ``tb`` (step = round): beta, the learner's share,
    the aggregate's size, validation loss and accuracy and the closed-loop metrics (means and
    interval ends). Rewritten whole from ``doc`` each time (a resumed run logs each round once)."""
    import shutil

    from torch.utils.tensorboard import SummaryWriter

    shutil.rmtree(tb, ignore_errors=True)
    w = SummaryWriter(str(tb))
    try:
        for r in doc["rounds"]:
            i = int(r["round"])
            for key in ("beta", "learner_share", "aggregate_frames", "val_loss", "val_accuracy"):
                if r.get(key) is not None:
                    w.add_scalar(f"dagger/{key}", float(r[key]), i)
            for m in METRICS:
                if r.get(m):
                    for k in _STATS:
                        w.add_scalar(f"closed_loop/{m}/{k}", float(r[m][k]), i)
    finally:
        w.close()


def plot(path: Path, doc: dict) -> None:
    """Interventions per 100 m against round, with the 95% intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    s = doc.get("settings", {})
    fig = Figure(figsize=(5.0, 3.4), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    pts = [(r["round"], r["interventions_per_100m"]) for r in doc["rounds"] if r.get("interventions_per_100m")]
    if pts:
        x = np.array([p[0] for p in pts])
        y = np.array([p[1]["mean"] for p in pts])
        lo = np.array([p[1]["ci_low"] for p in pts])
        hi = np.array([p[1]["ci_high"] for p in pts])
        ax.errorbar(x, y, yerr=[np.maximum(y - lo, 0), np.maximum(hi - y, 0)], marker="o", capsize=3,
                    label=f"{s.get('model', '')} ({s.get('boxes', '')} boxes)")
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, "no closed-loop evaluation yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("DAgger round (0 = behavioural cloning)")
    ax.set_ylabel("interventions per 100 m")
    ax.set_title(f"DAgger on {s.get('env_id', '')}, beta {s.get('beta', '')}", fontsize=9)
    rounds = s.get("rounds")
    if rounds is not None:
        ax.set_xticks(range(int(rounds) + 1))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


__all__ = ["CSV_NAME", "PLOT_NAME", "METRICS", "training_columns", "evaluation_columns", "summary_line",
           "write_table", "plot"]
