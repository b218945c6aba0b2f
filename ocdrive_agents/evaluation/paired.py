"""The paired difference of two agents' interventions per 100 m over the starts both drove.

Every evaluation drives starts: a start is one (location, rollout index), and its seed follows
from the evaluation's seed, so two agents evaluated with the same seed meet the same town, the
same traffic and the same route. Comparing them start by start removes the spread between
starts from the comparison: :func:`paired_difference` bootstraps the difference of the two rates
(pooled: events over metres) over the shared starts. A DAgger round against the round it started
from, a recipe's row of the ablation against the ``drive`` row and ``experiments.compare`` all use
it; the study's claims add a second level, over training seeds (``experiments.paired``).
"""

from __future__ import annotations

import numpy as np

N_BOOT = 2000


def start_key(r: dict) -> str:
    """A rollout record's start, ``"<location>#<rollout>"``, and its length where the record says
    it (``"urban/test-0#1@5min"``): rollouts of another length from the same start (another
    protocol) are other starts, so they are never paired."""
    key = f"{r['location']}#{r.get('rollout', 0)}"
    return key if r.get("minutes") is None else f"{key}@{r['minutes']:g}min"


def start_table(rollouts: list[dict], scene: str | None = None) -> dict[str, list[float]]:
    """``{start: [interventions, metres]}`` of rollout records (of ``scene`` only when given),
    keyed by :func:`start_key`."""
    return {start_key(r): [float(sum(r["interventions"].values())), float(r["distance_m"])]
            for r in rollouts if scene is None or r["scene"] == scene}


def paired_difference(a: dict[str, list[float]], b: dict[str, list[float]], n_boot: int = N_BOOT,
                      seed: int = 0) -> dict | None:
    """Interventions per 100 m of ``a`` minus ``b`` (each a :func:`start_table`) over the starts
    both drove, with a 95 % percentile-bootstrap interval over those starts, and how many there
    were; None where they share none or, over them, either drove no metre (no rate exists)."""
    common = sorted(set(a) & set(b))
    if not common:
        return None
    x = np.array([a[k] for k in common], float)
    y = np.array([b[k] for k in common], float)
    if x[:, 1].sum() <= 0 or y[:, 1].sum() <= 0:
        return None

    def rate(v, idx):
        metres = v[idx, 1].sum(-1)
        return 100.0 * v[idx, 0].sum(-1) / np.where(metres > 0, metres, np.nan)

    everything = np.arange(len(common))
    idx = np.random.default_rng(seed).integers(0, len(common), size=(n_boot, len(common)))
    diff = rate(x, idx) - rate(y, idx)
    diff = diff[np.isfinite(diff)]
    lo, hi = np.percentile(diff, [2.5, 97.5])
    return {"mean": float(rate(x, everything) - rate(y, everything)), "ci_low": float(lo), "ci_high": float(hi),
            "starts": len(common)}


__all__ = ["start_key", "start_table", "paired_difference"]
