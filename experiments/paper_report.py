"""The last stage of :mod:`experiments.paper`: tables, figures and the check of the paper's claims.

Everything here is computed from the study's own outputs (evaluation directories, the offline
study, the DAgger runs); nothing is typed in except the paper's Table I.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import shutil
from pathlib import Path

import numpy as np

from ocdrive_agents.evaluation.protocol import summarize

from .paper import (BOXES, DAGGER_MODELS, LABELS, MODELS, OBJECT_AGNOSTIC, OBJECT_CENTRIC, PAPER_FRACTIONS,
                    PAPER_TABLE_I, REFERENCE, SCENES, STAGES, _git_commit)

METRICS = (("distance_between_interventions_m", "m between interventions", 0),
           ("interventions_per_100m", "interventions / 100 m", 2),
           ("collisions_per_100m", "collisions / 100 m", 2))
N_BOOT = 2000


def fmt(stat: dict, p: int = 2) -> str:
    m, lo, hi = stat["mean"], stat["ci_low"], stat["ci_high"]
    return f"{m:.{p}f} [{lo:.{p}f}, {hi:.{p}f}]"


def _rollouts(ev, scene: str) -> list[dict]:
    return [r for r in ev.rollouts if r["scene"] == scene]


def _pooled(evals: list, scene: str) -> dict:
    rs = [r for e in evals for r in _rollouts(e, scene)]
    return summarize(rs, N_BOOT) if rs else None


def _compare(a: dict, b: dict, key: str = "interventions_per_100m") -> str:
    """'lower' when a's interval lies below b's, 'higher' when above, else 'overlap'."""
    if a[key]["ci_high"] < b[key]["ci_low"]:
        return "lower"
    if a[key]["ci_low"] > b[key]["ci_high"]:
        return "higher"
    return "overlap"


def claims(ev: dict, offline_doc: dict | None) -> list[dict]:
    """Each of the paper's claims with what our numbers say: ``holds``, ``does not hold`` or
    ``inconclusive`` (95% intervals overlap), and the numbers behind it."""
    out = []
    ipm = "interventions_per_100m"

    def m(agent, boxes, scene):
        return ev[(agent, boxes)].metrics["per_scene"][scene]

    # 1. object-centric beats object-agnostic in the town
    parts, verdicts = [], []
    for boxes in BOXES:
        oc = _pooled([ev[(x, boxes)] for x in OBJECT_CENTRIC], "urban")
        oa = _pooled([ev[(x, boxes)] for x in OBJECT_AGNOSTIC], "urban")
        c = _compare(oc, oa)
        verdicts.append({"lower": "holds", "higher": "does not hold", "overlap": "inconclusive"}[c])
        parts.append(f"{boxes}: object-centric {fmt(oc[ipm])} vs object-agnostic {fmt(oa[ipm])} interventions/100 m")
    out.append({"claim": "Object-centric models beat object-agnostic ones in the town",
                "verdict": _join(verdicts), "evidence": "; ".join(parts) + " (rollouts of each family pooled)"})
    # 2. sparse is the best model
    parts, verdicts = [], []
    for boxes in BOXES:
        ranked = sorted(MODELS, key=lambda x: m(x, boxes, "urban")[ipm]["mean"])
        best = ranked[0]
        rank = ranked.index("sparse") + 1
        if best == "sparse":
            others = [x for x in MODELS if x != "sparse"]
            clear = all(_compare(m("sparse", boxes, "urban"), m(x, boxes, "urban")) == "lower" for x in others)
            verdicts.append("holds" if clear else "inconclusive")
        else:
            c = _compare(m("sparse", boxes, "urban"), m(best, boxes, "urban"))
            verdicts.append("does not hold" if c == "higher" else "inconclusive")
        parts.append(f"{boxes}: sparse ranks {rank} of 6 ({fmt(m('sparse', boxes, 'urban')[ipm])}); best "
                     f"{LABELS[best]} {fmt(m(best, boxes, 'urban')[ipm])}")
    out.append({"claim": "The sparse object model is the best (town, interventions/100 m)",
                "verdict": _join(verdicts), "evidence": "; ".join(parts)})
    # 3. the learned selector is at least as good as the heuristic one
    # (holds: sparse's mean is no worse; inconclusive: worse within the intervals; does not hold: worse beyond them)
    parts, verdicts = [], []
    for boxes in BOXES:
        a, b = m("sparse", boxes, "urban"), m("heuristic", boxes, "urban")
        if a[ipm]["mean"] <= b[ipm]["mean"]:
            verdicts.append("holds")
        else:
            verdicts.append("does not hold" if _compare(a, b) == "higher" else "inconclusive")
        parts.append(f"{boxes}: sparse {fmt(a[ipm])} vs heuristic {fmt(b[ipm])}")
    out.append({"claim": "A learned selector is at least as good as the size heuristic (town, interventions/100 m)",
                "verdict": _join(verdicts), "evidence": "; ".join(parts)})
    # 4. noisy boxes cost little
    gt = _pooled([ev[(x, "gt")] for x in OBJECT_CENTRIC], "urban")
    noisy = _pooled([ev[(x, "noisy")] for x in OBJECT_CENTRIC], "urban")
    c = _compare(noisy, gt)
    out.append({"claim": "Noisy detector boxes cost little (object-centric models, town)",
                "verdict": {"higher": "does not hold", "lower": "holds", "overlap": "holds"}[c],
                "evidence": f"noisy {fmt(noisy[ipm])} vs ground truth {fmt(gt[ipm])} interventions/100 m"})
    # 5. the highway is easy for all
    easier = []
    for x in MODELS:
        for boxes in BOXES:
            easier.append(m(x, boxes, "highway")[ipm]["mean"] <= m(x, boxes, "urban")[ipm]["mean"])
    hw = _pooled([ev[(x, b)] for x in MODELS for b in BOXES], "highway")
    ur = _pooled([ev[(x, b)] for x in MODELS for b in BOXES], "urban")
    out.append({"claim": "The highway is easier than the town, for every model",
                "verdict": "holds" if all(easier) else "does not hold",
                "evidence": f"{sum(easier)} of {len(easier)} model/box pairs have no more interventions per 100 m on the "
                            f"highway; all models pooled: highway {fmt(hw[ipm])} vs town {fmt(ur[ipm])}"})
    # 6. offline: sparse best with little data
    if offline_doc:
        res = offline_doc["results"]
        fr = [f"{f:g}" for f in offline_doc["fractions"]]
        small = [f for f in fr if float(f) <= 0.1] or fr[:1]
        ranks = {f: sorted(res, key=lambda x: res[x][f]["test_loss"]).index("sparse") + 1 for f in small}
        best = {f: min(res, key=lambda x: res[x][f]["test_loss"]) for f in small}
        out.append({"claim": "Offline, the sparse model models the data best when data is scarce (Table I, 5-10%)",
                    "verdict": "holds" if all(r == 1 for r in ranks.values()) else "does not hold",
                    "evidence": "; ".join(f"{float(f):.0%}: sparse {res['sparse'][f]['test_loss']:.2f} ranks "
                                          f"{ranks[f]} of {len(res)}, best {LABELS.get(best[f], best[f])} "
                                          f"{res[best[f]][f]['test_loss']:.2f}" for f in small)})
    return out


def _join(verdicts: list[str]) -> str:
    u = list(dict.fromkeys(verdicts))
    return u[0] if len(u) == 1 else "mixed (" + ", ".join(verdicts) + ")"


# ------------------------------------------------------------------------------ tables
def scene_table(ev: dict, scene: str) -> str:
    head = ["model"] + [f"{b.upper() if b == 'gt' else 'noisy'}: {name}" for b in BOXES for _, name, _ in METRICS]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for agent in REFERENCE + MODELS:
        cells = [LABELS[agent]]
        for boxes in BOXES:
            e = ev.get((agent, boxes)) or ev.get((agent, "gt"))
            ms = e.metrics["per_scene"][scene]
            cells += [fmt(ms[k], p) for k, _, p in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def offline_table(doc: dict) -> str:
    fr = doc["fractions"]
    lines = ["| % data trained on | " + " | ".join(f"{f:.0%}" for f in fr) + " |", "|---|" + "---:|" * len(fr)]
    best = {f"{f:g}": min(v[f"{f:g}"]["test_loss"] for v in doc["results"].values()) for f in fr}
    for name in MODELS:
        row = doc["results"].get(name)
        if row is None:
            continue
        cells = []
        for f in fr:
            x = row[f"{f:g}"]["test_loss"]
            ours = f"**{x:.2f}**" if x == best[f"{f:g}"] else f"{x:.2f}"
            paper = ""
            if float(f) in PAPER_FRACTIONS:
                paper = f" ({PAPER_TABLE_I[name][PAPER_FRACTIONS.index(float(f))]:.2f})"
            cells.append(ours + paper)
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def dagger_rows(work: Path) -> dict:
    rows = {}
    for model in DAGGER_MODELS:
        p = work / "dagger" / model / "dagger.json"
        if p.exists():
            rows[model] = json.loads(p.read_text())["rounds"]
    return rows


def dagger_table(rows: dict) -> str:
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ocdrive_agents.evaluation.report import MODEL_COLORS

    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=150)
    for i, (model, rs) in enumerate(rows.items()):
        rs = [r for r in rs if r.get("interventions_per_100m")]
        x = np.array([r["round"] for r in rs], float) + (i - 0.5) * 0.08
        y = np.array([r["interventions_per_100m"]["mean"] for r in rs])
        lo = y - np.array([r["interventions_per_100m"]["ci_low"] for r in rs])
        hi = np.array([r["interventions_per_100m"]["ci_high"] for r in rs]) - y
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
    t = {s: 0.0 for s in STAGES}
    for key, v in state["tasks"].items():
        t[v["stage"]] = t.get(v["stage"], 0.0) + float(v.get("wall_s", 0.0))
    return t


def slowest_tasks(state: dict, n: int = 5) -> list[tuple[str, float]]:
    return sorted(((k, v["wall_s"]) for k, v in state["tasks"].items()), key=lambda kv: -kv[1])[:n]


# ------------------------------------------------------------------------------ the report
def write(study) -> dict:
    from ocdrive_agents.evaluation.report import (load_evaluation, plot_frames, plot_interventions, plot_maps,
                                       plot_performance, write_tables)

    out = study.out
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("fig*.png"):
        old.unlink()
    ev = {}
    for agent in REFERENCE:
        e = load_evaluation(study.eval_dir(agent, "gt"))
        e.name = LABELS[agent]
        ev[(agent, "gt")] = e
    for boxes in BOXES:
        for model in MODELS:
            e = load_evaluation(study.eval_dir(model, boxes))
            e.name = f"{LABELS[model]} ({boxes})"
            ev[(model, boxes)] = e
    order = [ev[(a, "gt")] for a in REFERENCE] + [ev[(m, b)] for m in MODELS for b in BOXES]
    figures = [plot_performance(order, out / "fig5_driving_performance.png"),
               plot_interventions(order, out / "fig6_interventions.png")]
    figures += plot_maps([ev[(a, "gt")] for a in study.s.maps], out)
    for model in study.s.video:
        for boxes in BOXES:
            p = plot_frames(ev[(model, boxes)], out / f"fig4_frames_{model}_{boxes}.png", max_frames=9)
            if p is not None:
                figures.append(p)
    write_tables(order, out)
    off_dir = study.work / "offline"
    offline_doc = json.loads((off_dir / "offline.json").read_text()) if (off_dir / "offline.json").exists() else None
    if offline_doc:
        shutil.copy2(off_dir / "offline_loss.png", out / "table1_offline_loss.png")
        shutil.copy2(off_dir / "table.csv", out / "table1_offline.csv")
        figures.append(out / "table1_offline_loss.png")
    drows = dagger_rows(study.work)
    if drows:
        figures.append(plot_dagger(drows, out / "dagger_interventions.png"))
    cl = claims(ev, offline_doc)
    times = stage_times(study.state)
    # ---- machine-readable
    main_rows = []
    for (agent, boxes), e in ev.items():
        for scene in SCENES:
            ms = e.metrics["per_scene"][scene]
            row = {"scene": scene, "boxes": boxes, "model": agent, "rollouts": ms["n_rollouts"],
                   "km": round(ms["distance_m"]["mean"] * ms["n_rollouts"] / 1000, 3)}
            for k, _, _ in METRICS:
                row.update({f"{k}_{s}": round(ms[k][s], 5) for s in ("mean", "ci_low", "ci_high")})
            row.update({f"interventions_{c}": n for c, n in ms["interventions_by_cause"].items()})
            main_rows.append(row)
    with open(out / "main_table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(main_rows[0]))
        w.writeheader()
        w.writerows(main_rows)
    doc = {"scale": study.s.name, "describe": study.s.describe(), "commit": _git_commit(),
           "date": _dt.date.today().isoformat(), "stage_wall_s": times, "main": main_rows, "claims": cl,
           "offline": offline_doc, "dagger": drows, "figures": [p.name for p in figures]}
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    # ---- results.md
    md = [f"# Results: `python -m experiments.paper --scale {study.s.name}`", "",
          f"Commit {doc['commit'] or '?'}, {doc['date']}. {study.s.describe()}.", "",
          "Means over rollouts with [95% bootstrap intervals over rollouts]; rates pool events over distance. "
          "The expert does not look at boxes; its rows are one evaluation shown under both box streams. "
          "The paper prints Figs. 5-7 as plots without numbers, so only Table I has the paper's numbers beside "
          "ours.", ""]
    for scene in SCENES:
        md += [f"## Closed loop, {'town' if scene == 'urban' else 'highway'} ({scene}, held-out locations)", "",
               scene_table(ev, scene), ""]
    md += ["## The paper's claims in our world", "", "| claim | verdict | evidence |", "|---|---|---|"]
    md += [f"| {c['claim']} | **{c['verdict']}** | {c['evidence']} |" for c in cl]
    md += [""]
    if offline_doc:
        md += ["## Offline (Table I shape)", "",
               f"Test cross-entropy of the 900-way future-speed head on {offline_doc['test_frames']:,} frames from the "
               f"held-out towns (lower is better; ours, and the paper's real dash-cam number in brackets); uniform "
               f"guessing {offline_doc['uniform_loss']:.2f}, the training bin frequencies "
               f"{offline_doc['prior_loss']:.2f}.", "", offline_table(offline_doc), "",
               "![Table I](table1_offline_loss.png)", ""]
    if drows:
        md += ["## DAgger (town, ground-truth boxes)", "", dagger_table(drows), "",
               "![DAgger](dagger_interventions.png)", ""]
    md += ["## Figures", ""]
    md += [f"![{p.stem}]({p.name})" for p in figures if p.name.startswith(("fig5", "fig6", "fig4"))]
    maps = [p.name for p in figures if p.name.startswith("fig7")]
    if maps:
        md += ["", f"Fig. 7 maps ({len(maps)} locations): " + ", ".join(f"[{n}]({n})" for n in maps)]
        md += ["", f"![{maps[0]}]({maps[0]})"]
    total = sum(times.values())
    md += ["", "## Where the time went", "", "| stage | wall time (s) | share |", "|---|---:|---:|"]
    md += [f"| {s} | {t:.0f} | {t / max(total, 1e-9):.0%} |" for s, t in times.items()]
    md += [f"| total | {total:.0f} | |", "", "Slowest tasks: " + ", ".join(f"{k} {v:.0f} s" for k, v in slowest_tasks(study.state)), ""]
    (out / "results.md").write_text("\n".join(md))
    return doc


README_START = "<!-- results:start (written by python -m experiments.paper --readme; do not edit by hand) -->"
README_END = "<!-- results:end -->"


def update_readme(readme: Path, results_dir: Path) -> bool:
    """Replace the block between the README's result markers with ``results.md`` (headings one
    level down, figure paths from the repository root). Returns False when there are no markers."""
    import re

    text = readme.read_text()
    if README_START not in text or README_END not in text:
        return False
    md = (results_dir / "results.md").read_text()
    try:
        rel = results_dir.resolve().relative_to(readme.parent.resolve()).as_posix()
    except ValueError:
        rel = results_dir.as_posix()
    md = re.sub(r"\]\(((?:fig|table|dagger)[^)/]*\.(?:png|csv|md))\)", lambda m: f"]({rel}/{m.group(1)})", md)
    md = re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 1) + " ", md, flags=re.M)
    md = md.split("\n", 1)[1].lstrip()          # its own title: the README section has one
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    readme.write_text(head + README_START + "\n" + md.rstrip() + "\n" + README_END + tail)
    return True
