"""The last stage of :mod:`experiments.paper`: tables, figures and the check of the paper's claims.

Everything here is computed from the study's own outputs (evaluation directories, the offline
study, the DAgger runs); nothing is typed in except the paper's Table I
(:data:`experiments.study.PAPER_TABLE_I`). :func:`write` takes the scale, the work folder, the
results folder and the study's state; :func:`update_readme` copies the results into README.md.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np

from ocdrive_agents.evaluation.protocol import format_stat
from ocdrive_agents.files import atomic_write, atomic_write_text
from ocdrive_env.spec import RECORDED_BOX_STREAMS, SCENES
from ocdrive_agents.names import LABELS, MODEL_NAMES

from .claims import Evaluations, claims
from .study_tables import power_section, seeds_section, selection_section
from .study import (DAGGER_MODELS, DROP_MODEL, PAPER_FRACTIONS, PAPER_TABLE_I, REFERENCE, STAGES, Scale, dagger_dir,
                    drop_agent, eval_dir, git_commit, offline_dir, own_stream, settings_streams)

METRICS = (("distance_between_interventions_m", "m between interventions", 0),
           ("interventions_per_100m", "interventions / 100 m", 2),
           ("collisions_per_100m", "collisions / 100 m", 2))
"""The closed-loop tables' statistics: key, column title, decimals."""
IPM = "interventions_per_100m"
"""The statistic the DAgger plot shows."""


def fmt(stat: dict, p: int = 2) -> str:
    return format_stat(stat, p)           # n/a for a rate of no distance driven


# ------------------------------------------------------------------------------ tables
def progress_share(e, expert, scene: str) -> float | None:
    """How far ``e`` drove itself as a share of how far ``expert`` drove on the same starts of
    ``scene`` (every start both drove; distance under an intervention does not count): a policy
    that stands still or is taken over makes little of it, whatever its intervention rate (the role
    of CARLA's route completion). None without shared starts or expert distance."""
    def by_start(ev):
        return {(r["location"], r.get("rollout", 0)): r["distance_m"] for r in ev.rollouts if r["scene"] == scene}

    mine, ref = by_start(e), by_start(expert)
    common = mine.keys() & ref.keys()
    total = sum(ref[k] for k in common)
    return sum(mine[k] for k in common) / total if common and total > 0 else None


def scene_table(ev: dict, scene: str, streams: tuple = RECORDED_BOX_STREAMS) -> str:
    """The closed-loop table of ``scene``: one row per reference and model, both box streams
    (``streams``) side by side, each with its progress as a share of the expert's on the same starts."""
    head = ["model"] + [f"{b.upper() if b == 'gt' else b}: {name}" for b in streams
                        for name in [n for _, n, _ in METRICS] + ["progress (of the expert's)"]]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    expert = ev[("expert", "gt")]
    for agent in REFERENCE + MODEL_NAMES:
        cells = [LABELS[agent]]
        for boxes in streams:
            e = ev.get((agent, boxes)) or ev.get((agent, "gt"))
            ms = e.metrics["per_scene"][scene]
            share = progress_share(e, expert, scene)
            cells += [fmt(ms[k], p) for k, _, p in METRICS] + ["n/a" if share is None else f"{share:.0%}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def offline_table(doc: dict) -> str:
    """Table I's shape: test loss per model and data fraction (the mean over training seeds, the best in
    bold; with several seeds their spread in square brackets; the paper's in round brackets)."""
    fr = doc["fractions"]
    lines = ["| % data trained on | " + " | ".join(f"{f:.0%}" for f in fr) + " |", "|---|" + "---:|" * len(fr)]
    best = {f"{f:g}": min(v[f"{f:g}"]["test_loss"] for v in doc["results"].values()) for f in fr}
    for name in MODEL_NAMES:
        row = doc["results"].get(name)
        if row is None:
            continue
        cells = []
        for f in fr:
            r = row[f"{f:g}"]
            x = r["test_loss"]
            ours = f"**{x:.2f}**" if x == best[f"{f:g}"] else f"{x:.2f}"
            if len(r.get("test_losses", ())) > 1:
                ours += f" [{r['test_loss_low']:.2f}, {r['test_loss_high']:.2f}]"
            paper = ""
            if float(f) in PAPER_FRACTIONS:
                paper = f" ({PAPER_TABLE_I[name][PAPER_FRACTIONS.index(float(f))]:.2f})"
            cells.append(ours + paper)
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def dagger_rows(work: Path) -> dict:
    """``{model: rounds}`` of the DAgger runs that finished (their ``dagger.json``)."""
    rows = {}
    for model in DAGGER_MODELS:
        p = dagger_dir(work, model) / "dagger.json"
        if p.exists():
            rows[model] = json.loads(p.read_text())["rounds"]
    return rows


def dagger_table(rows: dict) -> str:
    """One row per model and DAgger round."""
    lines = ["| model | round | beta | aggregate frames | learner acted | val accuracy | interventions / 100 m | "
             "collisions / 100 m | m between interventions |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    def cell(r, key, p=2):
        return fmt(r[key], p) if r.get(key) else "n/a"

    for model, rs in rows.items():
        for r in rs:
            acc = r.get("val_accuracy")
            lines.append(f"| {LABELS[model]} | {r['round']} | {r['beta']:.2f} | {r['aggregate_frames']:,} | "
                         f"{r.get('learner_share') or 0.0:.0%} | {'n/a' if acc is None else f'{acc:.3f}'} | "
                         f"{cell(r, 'interventions_per_100m')} | {cell(r, 'collisions_per_100m')} | "
                         f"{cell(r, 'distance_between_interventions_m', 0)} |")
    return "\n".join(lines)


def plot_dagger(rows: dict, path: Path) -> Path:
    """Interventions per 100 m (town, 95% interval) by DAgger round, one line per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ocdrive_agents.evaluation.report import MODEL_COLORS

    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=150)
    for i, (model, rs) in enumerate(rows.items()):
        rs = [r for r in rs if r.get(IPM)]
        x = np.array([r["round"] for r in rs], float) + (i - 0.5) * 0.08
        y = np.array([r[IPM]["mean"] for r in rs])
        lo = y - np.array([r[IPM]["ci_low"] for r in rs])
        hi = np.array([r[IPM]["ci_high"] for r in rs]) - y
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, color=MODEL_COLORS.get(model), label=LABELS[model])
    ax.set_xlabel("DAgger round (0 = behavioural cloning)")
    ax.set_ylabel("interventions per 100 m (town, 95% CI)")
    ax.set_xticks(sorted({r["round"] for rs in rows.values() for r in rs}))
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("DAgger on the held-out towns")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def stage_times(state: dict) -> dict:
    """Wall seconds per stage of the finished tasks."""
    t = {s: 0.0 for s in STAGES}
    for key, v in state["tasks"].items():
        t[v["stage"]] = t.get(v["stage"], 0.0) + float(v.get("wall_s", 0.0))
    return t


def slowest_tasks(state: dict, n: int = 5) -> list[tuple[str, float]]:
    """The ``n`` slowest finished tasks, ``(key, wall seconds)``."""
    return sorted(((k, v["wall_s"]) for k, v in state["tasks"].items()), key=lambda kv: -kv[1])[:n]


# ------------------------------------------------------------------------------ the report
def load_evaluations(work: Path, scale: Scale, streams: tuple = RECORDED_BOX_STREAMS) -> Evaluations:
    """The study's evaluations (:class:`~experiments.claims.Evaluations`): the references on GT
    boxes and every model on both box streams (``streams``; first training seed), each named as the
    tables name it; every seed of the town models on GT boxes; the counterfactual evaluations."""
    from ocdrive_agents.evaluation.report import load_evaluation

    ev = {}
    for agent in REFERENCE:
        e = load_evaluation(eval_dir(work, agent, "gt"))
        e.name = LABELS[agent]
        ev[(agent, "gt")] = e
    for boxes in streams:
        for model in MODEL_NAMES:
            e = load_evaluation(eval_dir(work, model, boxes))
            e.name = f"{LABELS[model]} ({boxes})"
            ev[(model, boxes)] = e
    seeds = {m: [ev[(m, "gt")]] + [load_evaluation(eval_dir(work, m, "gt", k)) for k in range(1, scale.seeds)]
             for m in MODEL_NAMES}
    dropped = {k: load_evaluation(eval_dir(work, drop_agent(DROP_MODEL, k), "gt")) for k in scale.drop_top}
    return Evaluations(first=ev, seeds=seeds, dropped=dropped, streams=tuple(streams))


def _closed_loop_outputs(ev: dict, scale: Scale, out: Path, streams: tuple = RECORDED_BOX_STREAMS) -> list[Path]:
    """Figs. 4-7 and ``table.md``/``table.csv`` of every evaluation, written into ``out``; returns the figures."""
    from ocdrive_agents.evaluation.report import (plot_frames, plot_interventions, plot_maps, plot_performance,
                                                  write_tables)

    order = [ev[(a, "gt")] for a in REFERENCE] + [ev[(m, b)] for m in MODEL_NAMES for b in streams]
    figures = [plot_performance(order, out / "fig5_driving_performance.png"),
               plot_interventions(order, out / "fig6_interventions.png")]
    figures += plot_maps([ev[(a, "gt")] for a in scale.maps], out)
    for model in scale.video:
        for boxes in dict.fromkeys(own_stream(model, b) for b in streams):   # box-agnostic: GT only
            p = plot_frames(ev[(model, boxes)], out / f"fig4_frames_{model}_{boxes}.png", max_frames=9)
            if p is not None:
                figures.append(p)
    write_tables(order, out)
    return figures


def _offline_outputs(work: Path, out: Path, figures: list[Path]) -> dict | None:
    """The offline study's ``offline.json`` (None when it did not run), its figure and table copied into ``out``."""
    off_dir = offline_dir(work)
    if not (off_dir / "offline.json").exists():
        return None
    offline_doc = json.loads((off_dir / "offline.json").read_text())
    if offline_doc:
        shutil.copy2(off_dir / "offline_loss.png", out / "table1_offline_loss.png")
        shutil.copy2(off_dir / "table.csv", out / "table1_offline.csv")
        figures.append(out / "table1_offline_loss.png")
    return offline_doc


def main_rows(ev: dict) -> list[dict]:
    """``main_table.csv``'s rows: one per evaluation and scene with the closed-loop statistics and causes."""
    rows = []
    for (agent, boxes), e in ev.items():
        for scene in SCENES:
            ms = e.metrics["per_scene"][scene]
            share = progress_share(e, ev[("expert", "gt")], scene)
            row = {"scene": scene, "boxes": boxes, "model": agent, "rollouts": ms["n_rollouts"],
                   "km": round(ms["distance_m"]["mean"] * ms["n_rollouts"] / 1000, 3),
                   "progress_of_expert": None if share is None else round(share, 4)}
            for k, _, _ in METRICS:
                # a rate of no distance driven is undefined: an empty cell, not a number
                row.update({f"{k}_{s}": None if ms[k][s] is None or not np.isfinite(ms[k][s]) else round(ms[k][s], 5)
                            for s in ("mean", "ci_low", "ci_high")})
            row.update({f"interventions_{c}": n for c, n in ms["interventions_by_cause"].items()})
            rows.append(row)
    return rows


def _write_csv(rows: list[dict], path: Path) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)

    atomic_write(path, write)


def _results_md(doc: dict, scale: Scale, ev: dict, state: dict, extra: list[str]) -> str:
    """``results.md``: the closed-loop tables, the claims, the seeds, the power, the selectors
    (``extra``), Table I, DAgger, the figures and the time spent."""
    md = [f"# Results: `python -m experiments.paper --scale {scale.name}`", "",
          f"Commit {doc['commit'] or '?'}, {doc['date']}. {doc['describe']}.", "",
          f"Recipe `{doc['recipe']}`, training `{doc['training']}`"
          + (" (this scale has no on-policy rounds: every model is BC)"
             if doc["training"] == "dagger" and not scale.on_policy_rounds else "")
          + f", box streams: ground truth and `{doc['streams'][1]}`.", "",
          "Means over rollouts with [95% bootstrap intervals over rollouts]; rates pool events over distance. "
          "Every model and reference drives the same starts (held-out location, rollout seed); the closed-loop "
          "tables show each model's first training seed. "
          "The expert does not look at boxes; its rows are one evaluation shown under both box streams. "
          "The paper prints Figs. 5-7 as plots without numbers, so only Table I has the paper's numbers beside "
          "ours.", ""]
    streams = settings_streams(state.get("settings", {}))
    for scene in SCENES:
        md += [f"## Closed loop, {'town' if scene == 'urban' else 'highway'} ({scene}, held-out locations)", "",
               scene_table(ev, scene, streams), "",
               "The models that see only pixels (baseline, pixel attention) were trained and driven once: their "
               f"{streams[1]}-box rows are their ground-truth runs (what they do does not depend on the boxes).", ""]
    md += ["## The paper's claims in our world", "",
           "Decided on paired differences over the same starts (model A minus model B, interventions per 100 m; 95 % "
           "interval from a bootstrap over starts and, in the town on GT boxes, over each model's training seeds): "
           "a superiority claim **holds** when the interval lies on the claimed side of 0, **does not hold** when on "
           "the other; a non-inferiority claim (\"at least as good\", \"cost little\") holds when the interval lies "
           "below a margin fixed in advance (a quarter of the reference's rate), does not hold when above it; "
           "**inconclusive** otherwise. Each row names its test. \"detectable\" is the smallest true difference "
           "that comparison finds at 80 % power.", "", "| claim | verdict | test | evidence |", "|---|---|---|---|"]
    md += [f"| {c['claim']} | **{c['verdict']}** | {c.get('test', '')} | {c['evidence']} |" for c in doc["claims"]]
    md += [""] + extra
    md += _offline_md(doc["offline"]) + _dagger_md(doc["dagger"]) + _figures_md(doc["figures"])
    md += _times_md(doc["stage_wall_s"], state)
    return "\n".join(md)


def _offline_md(offline_doc: dict | None) -> list[str]:
    if not offline_doc:
        return []
    return ["## Offline (Table I shape)", "",
            f"Test cross-entropy of the 900-way future-speed head on {offline_doc['test_frames']:,} frames from the "
            f"held-out towns (lower is better; ours, the mean over {offline_doc.get('seeds', 1)} training seed(s)"
            f"{_spread_words(offline_doc)}, and the paper's real dash-cam number in brackets); uniform "
            f"guessing {offline_doc['uniform_loss']:.2f}, the training bin frequencies "
            f"{offline_doc['prior_loss']:.2f}.", "", offline_table(offline_doc), "",
            "![Table I](table1_offline_loss.png)", ""]


def _spread_words(offline_doc: dict) -> str:
    kind = offline_doc.get("spread")
    if kind == "t95":
        return " [its 95% t-interval]"
    return " [the lowest and highest seed]" if kind == "min-max" else ""


def _dagger_md(drows: dict) -> list[str]:
    if not drows:
        return []
    return ["## DAgger (town, ground-truth boxes)", "", dagger_table(drows), "", "![DAgger](dagger_interventions.png)",
            ""]


def _figures_md(names: list[str]) -> list[str]:
    md = ["## Figures", ""]
    md += [f"![{Path(n).stem}]({n})" for n in names if n.startswith(("fig5", "fig6", "fig4"))]
    maps = [n for n in names if n.startswith("fig7")]
    if maps:
        md += ["", f"Fig. 7 maps ({len(maps)} locations): " + ", ".join(f"[{n}]({n})" for n in maps)]
        md += ["", f"![{maps[0]}]({maps[0]})"]
    return md


def _times_md(times: dict, state: dict) -> list[str]:
    total = sum(times.values())
    md = ["", "## Where the time went", "", "| stage | wall time (s) | share |", "|---|---:|---:|"]
    md += [f"| {s} | {t:.0f} | {t / max(total, 1e-9):.0%} |" for s, t in times.items()]
    md += [f"| total | {total:.0f} | |", "",
           "Slowest tasks: " + ", ".join(f"{k} {v:.0f} s" for k, v in slowest_tasks(state)), ""]
    return md


def write(scale: Scale, work: Path, out: Path, state: dict) -> dict:
    """Every table and figure of the study in ``work`` into ``out``: ``results.md``, ``results.json``,
    ``main_table.csv``, ``table.md``/``table.csv`` and the figures (earlier ``fig*.png`` are removed).

    Args:
        scale: the study's scale (its maps and video models, its description).
        work: the study's work folder (evaluations, offline study, DAgger runs).
        out: the results folder, created if missing.
        state: the study's bookkeeping (``study.json``: the finished tasks and their wall times).
    Returns:
        the ``results.json`` document.
    """
    work, out = Path(work), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("fig*.png"):
        old.unlink()
    streams = settings_streams(state.get("settings", {}))
    evs = load_evaluations(work, scale, streams)
    ev = evs.first
    figures = _closed_loop_outputs(ev, scale, out, streams)
    offline_doc = _offline_outputs(work, out, figures)
    drows = dagger_rows(work)
    if drows:
        figures.append(plot_dagger(drows, out / "dagger_interventions.png"))
    cl = claims(evs, offline_doc)
    seeds_md, spreads = seeds_section(evs)
    power_md, power = power_section(evs, scale)
    selection_md, selection = selection_section(work, evs)
    times = stage_times(state)
    rows = main_rows(ev)
    _write_csv(rows, out / "main_table.csv")
    settings = state.get("settings", {})
    on_policy = settings.get("training", "bc") == "dagger"
    doc = {"scale": scale.name, "describe": scale.describe(on_policy), "recipe": settings.get("recipe", "paper"),
           "training": settings.get("training", "bc"), "streams": list(streams), "commit": git_commit(),
           "date": _dt.date.today().isoformat(), "stage_wall_s": times, "main": rows, "claims": cl,
           "offline": offline_doc, "dagger": drows, "figures": [p.name for p in figures], "seed_spread": spreads,
           "power": power, **selection}
    atomic_write_text(out / "results.json", json.dumps(doc, indent=1))
    atomic_write_text(out / "results.md", _results_md(doc, scale, ev, state, seeds_md + power_md + selection_md))
    return doc


README_START = "<!-- results:start (written by python -m experiments.paper --readme; do not edit by hand) -->"
README_END = "<!-- results:end -->"


def update_readme(readme: Path, results_dir: Path, *, shift: int = 1) -> bool:
    """Replace the block between the page's result markers with ``results.md`` (headings
    ``shift`` levels down, figure paths relative to the page's folder). Returns False when there
    are no markers. The study writes ``docs/results.md`` (``shift=0``: its title is the page's)."""
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        return False
    md = (results_dir / "results.md").read_text()
    rel = Path(os.path.relpath(results_dir.resolve(), readme.parent.resolve())).as_posix()
    md = re.sub(r"\]\(((?:fig|table|dagger)[^)/]*\.(?:png|csv|md))\)", lambda m: f"]({rel}/{m.group(1)})", md)
    if shift:
        md = re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + shift) + " ", md, flags=re.M)
    md = md.split("\n", 1)[1].lstrip()          # its own title: the page has one
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    atomic_write_text(readme, head + README_START + "\n" + md.rstrip() + "\n" + README_END + tail)
    return True
