"""Paired comparisons over shared starts: the difference, its two-level bootstrap interval, the
verdicts, what a scale can detect, and the spread between training seeds."""

import numpy as np
import pytest

from experiments.paired import (NONINFERIORITY_MARGIN, detectable, noninferior, paired_rate, power_table, seed_spread,
                                start_values, verdict)
from experiments.study import SCALES


class Ev:
    """An evaluation made of rollout records: ``{start index: (interventions, metres)}``."""

    def __init__(self, starts: dict, scene: str = "urban", collisions: dict | None = None):
        self.rollouts = [{"scene": scene, "location": f"{scene}/test-{i % 6}", "rollout": i // 6, "distance_m": m,
                          "interventions": {"collision": n, "stuck": 0, "offroad": 0},
                          "collisions": {"vehicle": (collisions or {}).get(i, 0), "pedestrian": 0, "static": 0}}
                         for i, (n, m) in starts.items()]


def _random_starts(rng, n, rate):
    return {i: (int(rng.poisson(rate * 2)), 200.0) for i in range(n)}


def test_the_difference_is_of_the_rates_over_the_shared_starts():
    a = Ev({0: (1, 100.0), 1: (0, 300.0), 2: (4, 100.0)})
    b = Ev({0: (2, 100.0), 1: (2, 100.0), 3: (9, 10.0)})      # start 3 is b's alone, start 2 a's alone
    d = paired_rate({"a": [a]}, {"b": [b]})
    assert d["starts"] == 2
    assert d["a"] == pytest.approx(100 * 1 / 400) and d["b"] == pytest.approx(100 * 4 / 200)
    assert d["mean"] == pytest.approx(0.25 - 2.0)
    assert d["ci_low"] <= d["mean"] <= d["ci_high"]
    assert d["detectable"] == pytest.approx(detectable(d["se"])) and d["se"] > 0


def test_pairing_removes_what_the_starts_share():
    # b is a plus one intervention on every start: start-to-start variation is large, the paired
    # difference is exactly the same every time, so its interval is a point
    rng = np.random.default_rng(0)
    base = _random_starts(rng, 30, 3.0)
    a = Ev(base)
    b = Ev({i: (n + 1, m) for i, (n, m) in base.items()})
    d = paired_rate({"a": [a]}, {"b": [b]})
    assert d["mean"] == pytest.approx(-0.5) and d["ci_high"] < 0
    assert verdict(d) == "holds" and verdict(d, better="higher") == "does not hold"


def test_seeds_widen_the_interval_and_pool_into_the_rate():
    rng = np.random.default_rng(1)
    base = _random_starts(rng, 24, 2.0)
    same = [Ev(base), Ev(base)]
    spread = [Ev(base), Ev({i: (n + 3, m) for i, (n, m) in base.items()})]
    ref = {"r": [Ev(base)]}
    d_same = paired_rate({"m": same}, ref)
    d_spread = paired_rate({"m": spread}, ref)
    assert d_same["mean"] == pytest.approx(0.0) and d_same["ci_low"] == pytest.approx(0.0)
    assert d_spread["mean"] == pytest.approx(0.75)                        # (0 + 1.5) / 2 per 100 m
    assert d_spread["ci_high"] - d_spread["ci_low"] > 0.5                  # the seed draw is in the interval
    assert d_spread["seeds"] == (2, 1)


def test_no_shared_start_is_none_and_inconclusive():
    a, b = Ev({0: (1, 100.0)}), Ev({1: (1, 100.0)})
    assert paired_rate({"a": [a]}, {"b": [b]}) is None
    assert verdict(None) == "inconclusive"


def test_collisions_are_counted_as_their_own_events():
    a = Ev({0: (5, 100.0), 1: (5, 100.0)}, collisions={0: 1})
    b = Ev({0: (0, 100.0), 1: (0, 100.0)})
    d = paired_rate({"a": [a]}, {"b": [b]}, events="collisions")
    assert d["mean"] == pytest.approx(0.5)
    assert start_values(a, "urban", "collisions")["urban/test-0#0"] == (1.0, 100.0)


def test_power_shrinks_with_the_square_root_of_the_driving():
    d = {"a": 1.0, "b": 1.2, "se": 0.2}
    rows = {r["scale"]: r for r in power_table(d, SCALES["small"], SCALES)}
    s, m = SCALES["small"], SCALES["medium"]
    ratio = np.sqrt((6 * m.rollouts * m.seeds * m.minutes) / (6 * s.rollouts * s.seeds * s.minutes))
    assert rows["small"]["detectable"] == pytest.approx(detectable(0.2)) and rows["small"]["measured"]
    assert rows["medium"]["detectable"] == pytest.approx(rows["small"]["detectable"] / ratio)
    assert rows["medium"]["detectable_share"] == pytest.approx(rows["medium"]["detectable"] / 1.1)


def test_seed_spread_reports_each_seed_over_the_same_starts():
    base = {i: (1, 100.0) for i in range(12)}
    s = seed_spread([Ev(base), Ev({i: (2, 100.0) for i in range(12)}), Ev({**base, 99: (50, 1.0)})])
    assert s["per_seed"] == pytest.approx([1.0, 2.0, 1.0])       # the start only one seed drove is left out
    assert s["starts"] == 12 and s["sd"] == pytest.approx(np.std([1, 2, 1], ddof=1))
    assert s["rollout_ci_width"] == pytest.approx(0.0)


def test_seeds_shared_by_both_sides_are_paired():
    # seed 1 is worse for both models by the same amount (a shared data split): paired over
    # seeds, the difference is exact; drawn on their own, the seed effect would widen it
    rng = np.random.default_rng(2)
    base = _random_starts(rng, 24, 2.0)
    worse = {i: (n + 4, m) for i, (n, m) in base.items()}
    a = {"a": [Ev(base), Ev(worse)]}
    b = {"b": [Ev({i: (n + 1, m) for i, (n, m) in base.items()}), Ev({i: (n + 5, m) for i, (n, m) in base.items()})]}
    d = paired_rate(a, b)
    assert d["mean"] == pytest.approx(-0.5)
    assert d["ci_low"] == pytest.approx(-0.5) and d["ci_high"] == pytest.approx(-0.5)
    assert d["seeds"] == (2, 2)


def test_non_inferiority_needs_the_interval_below_the_margin_not_a_mean_below_zero():
    """A against B, B at 1 intervention per 100 m, margin a quarter of that: a model a little worse
    but surely within the margin is non-inferior; one whose interval reaches past the margin is
    inconclusive even with a mean below 0 (the old "no worse on the paired mean" said holds); one
    surely worse by more than the margin is not."""
    assert NONINFERIORITY_MARGIN == 0.25
    d = {"b": 1.0, "mean": 0.1, "ci_low": 0.05, "ci_high": 0.2}
    assert noninferior(d) == "holds" and verdict(d) == "does not hold"        # worse, but within the margin
    assert noninferior({**d, "mean": -0.1, "ci_low": -0.6, "ci_high": 0.4}) == "inconclusive"
    assert noninferior({**d, "mean": 0.5, "ci_low": 0.3, "ci_high": 0.7}) == "does not hold"
    assert noninferior(None) == "inconclusive"
    # on real pairs of starts: the same model against itself (difference exactly 0) is non-inferior
    rng = np.random.default_rng(0)
    starts = _random_starts(rng, 60, 1.0)
    same = paired_rate({"a": [Ev(starts)]}, {"b": [Ev(starts)]})
    assert same["ci_low"] == same["ci_high"] == 0.0 and noninferior(same) == "holds"
    worse = paired_rate({"a": [Ev({i: (n + 2, m) for i, (n, m) in starts.items()})]}, {"b": [Ev(starts)]})
    assert noninferior(worse) == "does not hold"
