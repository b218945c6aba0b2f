"""The study report's sections beyond the paper's: the spread between training seeds, what the
study's size can detect, what the selectors select, and what removing it changes.

Each function returns the section as Markdown lines and its numbers (for ``results.json``).
"""

from __future__ import annotations

import json
from pathlib import Path

from ocdrive_agents.names import LABELS, MODEL_NAMES

from .claims import Evaluations
from .paired import fmt_diff, paired_rate, power_table, seed_spread
from .relevance import SELECTION_FILE, counterfactual_table, relevance_table
from .study import DROP_MODEL, SCALES, Scale, selection_dir

POWER_PAIR = ("sparse", "baseline")
"""The comparison whose measured standard error the power table scales."""


def seeds_section(ev: Evaluations) -> tuple[list[str], dict]:
    """Per town model on GT boxes: interventions per 100 m of each training seed over the same
    starts, the spread between seeds, and the mean width of one seed's interval over rollouts."""
    spreads = {m: seed_spread(ev.seeds[m]) for m in MODEL_NAMES if ev.seeds.get(m)}
    if not spreads or max(len(s["per_seed"]) for s in spreads.values()) < 2:
        return [], spreads
    md = ["## Training seeds (town, GT boxes)", "",
          "Interventions per 100 m of each training seed over the same starts; the spread between seeds (standard "
          "deviation and range) beside the width of one seed's 95 % interval over rollouts.", "",
          "| model | per seed | mean | sd between seeds | range | 95 % interval width over rollouts | starts |",
          "|---|---|---:|---:|---:|---:|---:|"]
    for m, s in spreads.items():
        md.append(f"| {LABELS[m]} | {', '.join(f'{x:.2f}' for x in s['per_seed'])} | {s['mean']:.2f} | {s['sd']:.2f} | "
                  f"{s['max'] - s['min']:.2f} | {s['rollout_ci_width']:.2f} | {s['starts']} |")
    return md + [""], spreads


def power_section(ev: Evaluations, scale: Scale) -> tuple[list[str], list[dict]]:
    """What difference each scale detects (80 % power, two-sided 5 %), scaled from this study's
    paired comparison of :data:`POWER_PAIR` in the town on GT boxes."""
    a, b = POWER_PAIR
    d = paired_rate(ev.group([a], "gt"), ev.group([b], "gt"))
    if d is None or not d["se"] > 0:
        return [], []
    rows = power_table(d, scale, {k: v for k, v in SCALES.items() if k != "paper"})
    md = ["## What this study can detect", "",
          f"The paired difference {LABELS[a]} minus {LABELS[b]} (town, GT boxes) measured here has a bootstrap standard "
          f"error of {d['se']:.2f} interventions per 100 m over {d['starts']} starts. A scale detects, at 80 % power "
          "with a two-sided 5 % test, a true difference of 2.8 standard errors. Assuming the standard error falls as "
          "the square root of the town driving per model (starts x seeds x minutes), each scale detects the "
          "difference below. The assumption is optimistic where training seeds disagree by more than their "
          "rollouts do (the table above): that part of the variance only more training seeds reduce.", "",
          "| scale | town starts | training seeds | minutes per start | detectable difference (/100 m) | "
          "share of the mean rate |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        mark = " (measured)" if r["measured"] else ""
        md.append(f"| {r['scale']}{mark} | {r['town_starts']} | {r['seeds']} | {r['minutes']:g} | {r['detectable']:.2f} | "
                  f"{r['detectable_share']:.0%} |")
    return md + [""], rows


def selection_section(work: Path, ev: Evaluations) -> tuple[list[str], dict | None]:
    """The relevance and counterfactual tables of the ``selection`` stage and the closed-loop
    counterfactual (the model driving without its top k boxes, paired with its own rollouts)."""
    path = selection_dir(work) / SELECTION_FILE
    doc = json.loads(path.read_text()) if path.exists() else None
    md = []
    if doc and doc.get("results"):
        md += ["## What the selectors select (held-out town frames)", "",
               "How often a model's top-1 and top-5 boxes (by its selector's weights) contain the object the expert "
               "reacts to in that frame (the leader it follows, the road user it yields to, the heads of the signal it "
               "obeys), on the frames where that object has a box; beside it chance (k boxes drawn at random among the "
               "frame's) and the size heuristic (the k largest). First training seed; 95 % intervals over frames.", "",
               relevance_table(doc), "", "### Removing what it selected", "",
               "How often the greedy action changes when the model's own top box (top k) is removed from the frame, "
               "against removing a random box (k random boxes), on frames with at least two boxes.", "",
               counterfactual_table(doc), ""]
    closed = {}
    for k, e in sorted(ev.dropped.items()):
        base = ev.group([DROP_MODEL], "gt")
        closed[k] = {ev_kind: paired_rate({DROP_MODEL: [e]}, {DROP_MODEL: base[DROP_MODEL][:1]}, events=ev_kind)
                     for ev_kind in ("interventions", "collisions")}
    if closed:
        md += ["### Driving without the top k boxes (closed loop, town, GT boxes)", "",
               f"{LABELS[DROP_MODEL]} (first seed) driving the same starts with its k highest-weight boxes removed from "
               "every frame, minus the same model driving normally (paired over starts).", "",
               "| k | interventions /100 m (dropped minus normal) | collisions /100 m (dropped minus normal) | starts |",
               "|---:|---|---|---:|"]
        for k, c in closed.items():
            n = (c["interventions"] or {}).get("starts", 0)
            md.append(f"| {k} | {fmt_diff(c['interventions'])} | {fmt_diff(c['collisions'])} | {n} |")
        md.append("")
    return md, {"selection": doc, "closed_loop": closed}
