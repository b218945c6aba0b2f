"""Paired comparisons of closed-loop rollouts, and what a study of a given size can detect.

Every agent of the study drives the same starts: a start is one (held-out location, rollout
index), and its seed follows from the study's seed alone, so two models meet the same town, the
same traffic and the same route. A claim "A drives better than B" is decided on the difference of
their rates over the starts both drove, not on whether two separate intervals overlap.

A *group* is what one side of a comparison pools: ``{model: [evaluation of training seed 0,
seed 1, ...]}`` (one model, or a family such as the four object models). Its rate over a set of
starts is ``100 * (events over every member and start) / (metres over the same)``: interventions
(or collisions) per 100 m. :func:`paired_rate` bootstraps the difference of two groups' rates at
two levels: the starts (shared by both sides, so the pairing is kept) and the training seeds (so
the interval also covers what another training run would have done). Training seed k of every
model draws the same validation split and starts from the same seed, so when every model of both
sides has the same seeds they are paired too (one draw of seeds for all); otherwise each model's
seeds are drawn on their own.

:func:`detectable` is the smallest true difference a comparison of that standard error finds at
80 % power with a two-sided 5 % test, ``(z_0.975 + z_0.8) * se``; :func:`power_table` scales the
standard error the study measured to other scales (it falls as the square root of the driving
each side does: starts x seeds x minutes).
"""

from __future__ import annotations

import numpy as np

Z_POWER = 1.959964 + 0.841621
"""``z_0.975 + z_0.8``: a true difference this many standard errors away is found 80 % of the time."""
N_BOOT = 2000
EVENTS = {"interventions": "interventions", "collisions": "collisions"}
"""The events a rate may count (keys of a rollout record, each a ``{cause: count}``)."""


def start_key(record: dict) -> str:
    """The start of a rollout record: ``<location>#<rollout index>``."""
    return f"{record['location']}#{record.get('rollout', 0)}"


def start_values(evaluation, scene: str, events: str = "interventions") -> dict[str, tuple[float, float]]:
    """``{start: (events, metres)}`` of one evaluation's rollouts in ``scene``."""
    key = EVENTS[events]
    return {start_key(r): (float(sum(r[key].values())), float(r["distance_m"]))
            for r in evaluation.rollouts if r["scene"] == scene}


def _arrays(group: dict, scene: str, events: str) -> tuple[list[str], list[np.ndarray]]:
    """The starts every member of ``group`` drove and, per model, ``float[seeds, starts, 2]``."""
    tables = {m: [start_values(e, scene, events) for e in evals] for m, evals in group.items()}
    common = None
    for per_seed in tables.values():
        for t in per_seed:
            common = set(t) if common is None else common & set(t)
    starts = sorted(common or ())
    return starts, [np.array([[t[s] for s in starts] for t in per_seed], float).reshape(len(per_seed), len(starts), 2)
                    for per_seed in tables.values()]


def _boot_totals(arrays: list[np.ndarray], start_idx: np.ndarray, rng: np.random.Generator,
                 seed_picks: np.ndarray | None = None) -> np.ndarray:
    """``float[B, 2]``: events and metres of a group over resampled starts and resampled seeds
    (``seed_picks [B, seeds]``, shared by every model, or drawn per model when None)."""
    total = np.zeros((start_idx.shape[0], 2))
    for a in arrays:                                   # a: [seeds, starts, 2]
        picks = seed_picks if seed_picks is not None else \
            rng.integers(0, a.shape[0], size=(start_idx.shape[0], a.shape[0]))   # [B, seeds]
        per_start = a[picks]                           # [B, seeds, starts, 2]
        chosen = np.take_along_axis(per_start, start_idx[:, None, :, None], axis=2)
        total += chosen.sum(axis=(1, 2))
    return total


def _rate(events: np.ndarray, metres: np.ndarray) -> np.ndarray:
    return 100.0 * events / np.maximum(metres, 1e-9)


def paired_rate(a: dict, b: dict, scene: str = "urban", events: str = "interventions", n_boot: int = N_BOOT,
                seed: int = 0) -> dict | None:
    """Rate of group ``a`` minus rate of group ``b`` (per 100 m) over the starts every member of
    both drove in ``scene``, with a 95 % interval from the two-level bootstrap (starts, then
    each model's seeds). None when they share no start.

    Returns:
        ``{"mean", "ci_low", "ci_high", "se", "detectable", "a", "b", "starts", "seeds"}``:
        the difference, its interval and bootstrap standard error, the smallest difference
        detectable at that standard error (:func:`detectable`), both rates, the number of
        shared starts and of evaluations on each side.
    """
    starts_a, arrays_a = _arrays(a, scene, events)
    starts_b, arrays_b = _arrays(b, scene, events)
    common = sorted(set(starts_a) & set(starts_b))
    if not common:
        return None
    xa = [_restrict(arr, starts_a, common) for arr in arrays_a]
    xb = [_restrict(arr, starts_b, common) for arr in arrays_b]
    ta = sum(arr.sum(axis=(0, 1)) for arr in xa)
    tb = sum(arr.sum(axis=(0, 1)) for arr in xb)
    ra, rb = float(_rate(ta[0], ta[1])), float(_rate(tb[0], tb[1]))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(common), size=(n_boot, len(common)))
    counts = {x.shape[0] for x in xa + xb}
    # every model trained with the same seeds: seed k of each shares the data split and the seed,
    # so the seeds are paired like the starts (one draw for all); otherwise each model draws its own
    picks = rng.integers(0, counts.pop(), size=(n_boot, xa[0].shape[0])) if len(counts) == 1 else None
    ba, bb = _boot_totals(xa, idx, rng, picks), _boot_totals(xb, idx, rng, picks)
    diff = _rate(ba[:, 0], ba[:, 1]) - _rate(bb[:, 0], bb[:, 1])
    lo, hi = np.percentile(diff, [2.5, 97.5])
    se = float(diff.std(ddof=1)) if n_boot > 1 else float("nan")
    return {"mean": ra - rb, "ci_low": float(lo), "ci_high": float(hi), "se": se, "detectable": detectable(se),
            "a": ra, "b": rb, "starts": len(common), "seeds": (sum(x.shape[0] for x in xa), sum(x.shape[0] for x in xb))}


def _restrict(arr: np.ndarray, starts: list[str], keep: list[str]) -> np.ndarray:
    pos = {s: i for i, s in enumerate(starts)}
    return arr[:, [pos[s] for s in keep]]


def detectable(se: float) -> float:
    """The smallest true difference found at 80 % power by a two-sided 5 % test of standard error ``se``."""
    return Z_POWER * float(se)


def verdict(d: dict | None, better: str = "lower") -> str:
    """``holds`` when the interval of ``a - b`` lies wholly on the ``better`` side of 0 (``lower``:
    a has fewer events), ``does not hold`` when wholly on the other, else ``inconclusive``."""
    if d is None:
        return "inconclusive"
    below, above = d["ci_high"] < 0, d["ci_low"] > 0
    if better == "lower":
        return "holds" if below else "does not hold" if above else "inconclusive"
    return "holds" if above else "does not hold" if below else "inconclusive"


NONINFERIORITY_MARGIN = 0.25
"""The margin of the study's non-inferiority claims, fixed before any result is seen: ``a`` is no
worse than ``b`` when the 95 % interval of ``a - b`` lies below a quarter of ``b``'s rate."""


def noninferior(d: dict | None, margin: float = NONINFERIORITY_MARGIN) -> str:
    """A non-inferiority test of ``a`` against ``b`` (fewer events are better) with the margin
    ``margin x b``'s rate: ``holds`` when the upper end of the interval of ``a - b`` is below the
    margin, ``does not hold`` when the lower end is above it (``a`` worse by more than the margin),
    else ``inconclusive``. Unlike "no worse on the paired mean", this does not call a claim held
    for lack of evidence: an interval too wide to rule the margin out is inconclusive."""
    if d is None:
        return "inconclusive"
    delta = margin * d["b"]
    return "holds" if d["ci_high"] < delta else "does not hold" if d["ci_low"] > delta else "inconclusive"


def fmt_diff(d: dict | None) -> str:
    """``-0.31 [-0.52, -0.10]`` (per 100 m), or ``n/a``."""
    if d is None:
        return "n/a"
    return f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"


def driving(scale) -> float:
    """Minutes of town driving one model does at ``scale``: starts x training seeds x minutes."""
    return 6 * scale.rollouts * max(scale.seeds, 1) * scale.minutes


def power_table(d: dict, measured_scale, scales: dict) -> list[dict]:
    """What each scale can detect, from the paired comparison ``d`` measured at ``measured_scale``
    (its standard error scaled by the square root of the town driving per model, :func:`driving`).

    Returns one row per scale: ``{"scale", "town_starts", "seeds", "minutes", "se", "detectable",
    "detectable_share"}`` (the detectable difference, and as a share of the mean of both rates).
    """
    base = (d["a"] + d["b"]) / 2
    rows = []
    for name, s in scales.items():
        se = d["se"] * np.sqrt(driving(measured_scale) / driving(s))
        mde = detectable(se)
        rows.append({"scale": name, "town_starts": 6 * s.rollouts, "seeds": s.seeds, "minutes": s.minutes,
                     "se": float(se), "detectable": float(mde), "detectable_share": float(mde / max(base, 1e-9)),
                     "measured": name == measured_scale.name})
    return rows


def seed_spread(evals: list, scene: str = "urban", events: str = "interventions") -> dict:
    """Per training seed, the rate over the starts every seed drove; their mean, standard
    deviation and range (the spread between seeds) beside the mean width of the per-seed
    bootstrap intervals over starts (the spread between rollouts)."""
    starts, arrays = _arrays({"m": evals}, scene, events)
    a = arrays[0]                                     # [seeds, starts, 2]
    per_seed = _rate(a[..., 0].sum(1), a[..., 1].sum(1))
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(starts), size=(N_BOOT, len(starts)))
    widths = []
    for s in range(a.shape[0]):
        boot = _rate(a[s, :, 0][idx].sum(1), a[s, :, 1][idx].sum(1))
        lo, hi = np.percentile(boot, [2.5, 97.5])
        widths.append(hi - lo)
    return {"per_seed": [float(x) for x in per_seed], "mean": float(per_seed.mean()),
            "sd": float(per_seed.std(ddof=1)) if len(per_seed) > 1 else 0.0,
            "min": float(per_seed.min()), "max": float(per_seed.max()),
            "rollout_ci_width": float(np.mean(widths)), "starts": len(starts)}
