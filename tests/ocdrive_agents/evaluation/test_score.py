"""The leaderboard-style driving score: route completion, multiplicative penalties, the route
ending at a blocked agent, and the score in real metrics."""

from __future__ import annotations

import json

import pytest

from ocdrive_agents.evaluation.rollout import main as rollout_main
from ocdrive_agents.evaluation.score import PENALTIES, route_length_m, rollout_score


def _record(distance, incidents=(), red=(), minutes=2.0, scene="urban"):
    return {"scene": scene, "minutes": minutes, "distance_m": distance, "incidents": list(incidents),
            "red_lights": [{"distance_m": d} for d in red]}


def test_route_completion_and_penalties():
    L = route_length_m("urban", 2.0)
    assert L == pytest.approx(0.35 * 20 / 3.6 * 120)
    assert rollout_score(_record(2 * L))["driving_score"] == 1.0                  # beyond the route: complete
    half = rollout_score(_record(L / 2))
    assert half["route_completion"] == pytest.approx(0.5) and half["infraction_penalty"] == 1.0
    hits = [{"cause": "collision", "kind": "vehicle", "distance_m": 10.0},
            {"cause": "collision", "kind": "pedestrian", "distance_m": 20.0},
            {"cause": "offroad", "kind": None, "distance_m": 30.0}]
    s = rollout_score(_record(L, hits, red=[40.0, 50.0]))
    want = PENALTIES["vehicle"] * PENALTIES["pedestrian"] * PENALTIES["red_light"] ** 2
    assert s["infraction_penalty"] == pytest.approx(want) and s["driving_score"] == pytest.approx(want)
    # infractions past the end of the route do not count
    late = rollout_score(_record(2 * L, [{"cause": "collision", "kind": "static", "distance_m": L + 5}]))
    assert late["infraction_penalty"] == 1.0


def test_a_blocked_agent_ends_its_route():
    L = route_length_m("highway", 1.0)
    stuck = [{"cause": "stuck", "kind": None, "distance_m": L / 4},
             {"cause": "collision", "kind": "vehicle", "distance_m": L / 2}]   # after the end: not counted
    s = rollout_score(_record(L, stuck, scene="highway", minutes=1.0))
    assert s["route_completion"] == pytest.approx(0.25) and s["infraction_penalty"] == 1.0


def test_metrics_carry_the_score(tmp_path, capsys):
    out = tmp_path / "ev"
    assert rollout_main(["--model", "straight-fast", "--locations", "urban/test-4", "--rollouts", "2", "--minutes", "0.5",
                         "--no-report", "-q", "--out", str(out)]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    m = doc["overall"]
    per = [rollout_score(r) for r in doc["rollouts"]]
    assert m["driving_score"]["mean"] == pytest.approx(sum(p["driving_score"] for p in per) / 2)
    assert 0.0 <= m["driving_score"]["ci_low"] <= m["driving_score"]["mean"] <= m["driving_score"]["ci_high"] <= 1.0
    assert "driving score" in capsys.readouterr().out
    assert "driving_score_mean" in (out / "metrics.csv").read_text().splitlines()[0]
