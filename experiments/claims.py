"""The paper's claims, checked on the study's own rollouts by paired differences.

Each claim compares two groups of models over the same starts (:mod:`experiments.paired`) and
names its test (``"test"``):

* a **superiority** claim ("beats", "is the best") holds when the 95 % interval of the paired
  difference lies on the claimed side of 0, does not hold when it lies on the other side, and is
  inconclusive otherwise;
* a **non-inferiority** claim ("at least as good", "cost little") holds when the interval lies
  below the margin :data:`~experiments.paired.NONINFERIORITY_MARGIN` (a quarter of the reference's
  rate, fixed in advance), does not hold when it lies above it, and is inconclusive otherwise
  (:func:`~experiments.paired.noninferior`): lack of evidence is never a claim held.

The evidence gives the difference, its interval, and the smallest difference that comparison
could detect. Town comparisons on GT boxes pool every training seed of each model.

``evals`` below is the study's :class:`Evaluations`: the first seed's evaluation of every agent
and box stream, plus each town model's further seeds on GT boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ocdrive_env.spec import RECORDED_BOX_STREAMS

from ocdrive_agents.names import LABELS, MODEL_NAMES, OBJECT_AGNOSTIC, OBJECT_MODELS

from .paired import NONINFERIORITY_MARGIN, fmt_diff, noninferior, paired_rate, verdict

SUPERIORITY = "paired superiority: the 95 % interval of the difference excludes 0"
NONINFERIORITY = (f"paired non-inferiority: the 95 % interval lies below a margin of {NONINFERIORITY_MARGIN:.0%} of "
                  "the reference's rate, fixed in advance")


@dataclass
class Evaluations:
    """The study's evaluations: ``first[(agent, boxes)]`` (the first training seed; references
    under ``"gt"``), ``seeds[model]`` (every seed's evaluation of the town model on GT boxes,
    the first included) and ``dropped[k]`` (the counterfactual model without its top ``k`` boxes)."""

    first: dict
    seeds: dict = field(default_factory=dict)
    dropped: dict = field(default_factory=dict)
    streams: tuple = RECORDED_BOX_STREAMS      # ground truth and the study's second box stream

    def group(self, models, boxes: str, scene: str = "urban") -> dict:
        """``{model: [evaluations]}`` for a paired comparison: every seed on GT boxes in the town."""
        if boxes == "gt" and scene == "urban":
            return {m: self.seeds.get(m) or [self.first[(m, boxes)]] for m in models}
        return {m: [self.first[(m, boxes)]] for m in models}


def _evidence(name_a: str, name_b: str, d: dict | None) -> str:
    if d is None:
        return f"{name_a} vs {name_b}: no shared starts"
    return (f"{name_a} minus {name_b}: {fmt_diff(d)} interventions/100 m ({d['a']:.2f} vs {d['b']:.2f}; "
            f"{d['starts']} starts, {d['seeds'][0]} vs {d['seeds'][1]} runs; detectable {d['detectable']:.2f})")


def _join(verdicts: list[str]) -> str:
    u = list(dict.fromkeys(verdicts))
    return u[0] if len(u) == 1 else "mixed (" + ", ".join(verdicts) + ")"


def _claim_object_centric(ev: Evaluations) -> dict:
    parts, verdicts = [], []
    for boxes in ev.streams:
        d = paired_rate(ev.group(OBJECT_MODELS, boxes), ev.group(OBJECT_AGNOSTIC, boxes))
        verdicts.append(verdict(d))
        parts.append(f"{boxes}: " + _evidence("object-centric", "object-agnostic", d))
    return {"claim": "Object-centric models beat object-agnostic ones in the town", "verdict": _join(verdicts),
            "evidence": "; ".join(parts), "paired": True, "test": SUPERIORITY}


def _claim_sparse_best(ev: Evaluations) -> dict:
    parts, verdicts = [], []
    for boxes in ev.streams:
        sparse = ev.group(["sparse"], boxes)
        diffs = {m: paired_rate(sparse, ev.group([m], boxes)) for m in MODEL_NAMES if m != "sparse"}
        vs = [verdict(d) for d in diffs.values()]
        verdicts.append("holds" if all(v == "holds" for v in vs) else
                        "does not hold" if "does not hold" in vs else "inconclusive")
        best = min(diffs, key=lambda m: diffs[m]["mean"] if diffs[m] else 0.0)
        parts.append(f"{boxes}: sparse minus each other model " + ", ".join(
            f"{LABELS[m]} {fmt_diff(d)}" for m, d in diffs.items()) + f" (closest: {LABELS[best]})")
    return {"claim": "The sparse object model is the best (town, interventions/100 m)", "verdict": _join(verdicts),
            "evidence": "; ".join(parts), "paired": True, "test": SUPERIORITY + ", against each other model"}


def _claim_learned_selector(ev: Evaluations) -> dict:
    """Non-inferiority of the sparse model to the heuristic selector (see the module)."""
    parts, verdicts = [], []
    for boxes in ev.streams:
        d = paired_rate(ev.group(["sparse"], boxes), ev.group(["heuristic"], boxes))
        verdicts.append(noninferior(d))
        parts.append(f"{boxes}: " + _evidence("sparse", "heuristic", d) + _margin(d))
    return {"claim": "A learned selector is at least as good as the size heuristic (town, interventions/100 m)",
            "verdict": _join(verdicts), "evidence": "; ".join(parts), "paired": True, "test": NONINFERIORITY}


def _margin(d: dict | None) -> str:
    return "" if d is None else f"; margin +{NONINFERIORITY_MARGIN * d['b']:.2f}"


def _claim_noisy_boxes(ev: Evaluations) -> dict:
    """Detector boxes cost little: non-inferiority of the object models on the study's second box
    stream (the noisy detector, or the learned one) to the same models on ground truth (see the module)."""
    second = ev.streams[1]
    first = {m: [ev.first[(m, "gt")]] for m in OBJECT_MODELS}     # one seed each side: the same training budget
    d = paired_rate(ev.group(OBJECT_MODELS, second), first)
    name = "Noisy detector boxes" if second == "noisy" else "The learned detector's boxes"
    return {"claim": f"{name} cost little (object-centric models, town)", "verdict": noninferior(d),
            "evidence": _evidence(second, "ground truth", d) + _margin(d) + " (first training seed on both)",
            "paired": True, "test": NONINFERIORITY}


def _claim_highway(ev: Evaluations) -> dict:
    """The highway is easier than the town for every model (different locations: not paired)."""
    from ocdrive_agents.evaluation.protocol import format_stat, summarize

    def town(agent, boxes, scene):
        return ev.first[(agent, boxes)].metrics["per_scene"][scene]["interventions_per_100m"]

    # a scene a model drove no distance in has no rate (None): that pair is left out
    pairs = [(town(x, b, "highway")["mean"], town(x, b, "urban")["mean"]) for x in MODEL_NAMES for b in ev.streams]
    easier = [h <= u for h, u in pairs if h is not None and u is not None and math.isfinite(h) and math.isfinite(u)]
    rs = {sc: [r for x in MODEL_NAMES for b in ev.streams for r in ev.first[(x, b)].rollouts if r["scene"] == sc]
          for sc in ("highway", "urban")}
    hw, ur = (summarize(rs[sc], 2000)["interventions_per_100m"] for sc in ("highway", "urban"))
    return {"claim": "The highway is easier than the town, for every model",
            "verdict": ("holds" if all(easier) else "does not hold") if easier else "inconclusive",
            "evidence": f"{sum(easier)} of {len(easier)} model/box pairs have no more interventions per 100 m on the "
                        f"highway; all models pooled: highway {format_stat(hw)} vs town {format_stat(ur)} "
                        "(other locations: not a paired comparison)", "paired": False,
            "test": "a count: every model's highway rate at most its town rate (point estimates; not paired)"}


def _claim_offline(offline_doc: dict) -> dict:
    """Offline, the sparse model has the lowest mean test loss (over seeds) at the small fractions."""
    res = offline_doc["results"]
    fr = [f"{f:g}" for f in offline_doc["fractions"]]
    small = [f for f in fr if float(f) <= 0.1] or fr[:1]
    ranks = {f: sorted(res, key=lambda x: res[x][f]["test_loss"]).index("sparse") + 1 for f in small}
    best = {f: min(res, key=lambda x: res[x][f]["test_loss"]) for f in small}

    def spread(m, f):
        r = res[m][f]
        lo, hi = r.get("test_loss_low"), r.get("test_loss_high")
        return f" [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None and len(r.get("test_losses", ())) > 1 else ""

    return {"claim": "Offline, the sparse model models the data best when data is scarce (Table I, 5-10%)",
            "verdict": "holds" if all(r == 1 for r in ranks.values()) else "does not hold",
            "evidence": "; ".join(f"{float(f):.0%}: sparse {res['sparse'][f]['test_loss']:.2f}{spread('sparse', f)} "
                                  f"ranks {ranks[f]} of {len(res)}, best {LABELS.get(best[f], best[f])} "
                                  f"{res[best[f]][f]['test_loss']:.2f}{spread(best[f], f)}" for f in small)
            + " (mean test loss over training seeds [range])", "paired": False,
            "test": "a rank: sparse has the lowest mean test loss over training seeds at each small fraction"}


def claims(ev: Evaluations, offline_doc: dict | None) -> list[dict]:
    """Each of the paper's claims: ``{"claim", "verdict", "evidence", "paired", "test"}`` (see the module)."""
    out = [_claim_object_centric(ev), _claim_sparse_best(ev), _claim_learned_selector(ev), _claim_noisy_boxes(ev),
           _claim_highway(ev)]
    if offline_doc:
        out.append(_claim_offline(offline_doc))
    return out
