"""Closed-loop evaluation: scripted agents produce exactly their incident, interventions last
and add no distance, the metrics arithmetic is exact, intervals hold the mean, runs repeat."""

import json

import numpy as np
import pytest

from ocdrive_agents.evaluation.protocol import Protocol, aggregate, run_rollout, summarize
from ocdrive_agents.evaluation.rollout import main as rollout_main
from ocdrive_env.expert import Expert

P = Protocol(rollouts=1, minutes=1.0)
FRAMES_15S = 15 * 12


class Scripted:
    """Always the same action (an int for the PID, or a continuous command); optional world setup."""

    def __init__(self, action, setup=None):
        self.action, self.setup = action, setup

    def reset(self, env, seed=None):
        if self.setup:
            self.setup(env.world)

    def act(self, obs, env):
        return self.action


def _car_ahead(w):
    lane, s, _, _ = w.nearest_lane()
    w.traffic.add(4242, lane, (s + 18.0) % w.lanes.length[lane], v=0.0)
    w.traffic.v0[-1] = 0.01


def _check_interventions(r):
    starts = [int(round(i["time_s"] * 12)) for i in r["incidents"]]
    iv = np.array(r["trajectory"]["intervened"])
    t = np.round(np.array(r["trajectory"]["t"]) * 12).astype(int)
    for k, s in enumerate(starts):
        # under intervention from the incident for at least 15 s (unless the rollout ends first)
        window = (t > s + 3) & (t < min(s + FRAMES_15S, r["frames"]) - 3)
        assert iv[window].all()
        if k + 1 < len(starts):
            assert starts[k + 1] - s >= FRAMES_15S
    assert r["frames_intervened"] >= FRAMES_15S * (len(starts) - 1)


@pytest.mark.parametrize("name,scene,agent,cause,kind", [
    ("into the median barrier", "highway", Scripted(np.array([0.6, -0.35, 0.0])), "collision", "static"),
    ("into a stopped car", "highway", Scripted(3, _car_ahead), "collision", "vehicle"),
    ("standing still", "urban", Scripted(5), "stuck", None),
    ("off the road", "highway", Scripted(np.array([0.5, 0.3, 0.0])), "offroad", None),
])
def test_scripted_agents_cause_their_incident(name, scene, agent, cause, kind):
    r = run_rollout(agent, scene, "test-0", "gt", 7, P)
    first = r["incidents"][0]
    assert (first["cause"], first["kind"]) == (cause, kind), name
    assert r["interventions"][cause] >= 1
    if cause == "collision":
        assert r["collisions"][kind] == r["interventions"]["collision"]
    if cause == "stuck":
        assert first["time_s"] == pytest.approx(15.0, abs=0.1)
    # every incident opened an intervention of at least 15 s
    _check_interventions(r)
    assert len(r["distance_between_interventions_m"]) == len(r["incidents"])
    assert sum(r["distance_between_interventions_m"]) == pytest.approx(r["incidents"][-1]["distance_m"], abs=0.05)


def test_no_distance_while_intervened():
    # a car that never moves by itself: every metre of the rollout was driven by the expert
    # (which takes the car back to speed before handing over); the agent's distance is only the
    # roll-out after each hand-over
    r = run_rollout(Scripted(5), "urban", "test-1", "gt", 3, P)
    assert r["frames_intervened"] > 0 and r["interventions"]["stuck"] >= 2
    xy = np.stack([r["trajectory"]["x"], r["trajectory"]["y"]], 1)
    moved = np.hypot(*np.diff(xy, axis=0).T).sum()
    assert moved > 30 and r["distance_m"] < 0.2 * moved


def test_expert_has_no_incident_and_runs_repeat():
    r1 = run_rollout(Expert(), "urban", "test-2", "noisy", 5, P)
    r2 = run_rollout(Expert(), "urban", "test-2", "noisy", 5, P)
    assert r1 == r2
    assert r1["incidents"] == [] and r1["distance_m"] > 100


def _hand(loc, scene, dist, coll, causes, stretches):
    return {"location": loc, "scene": scene, "distance_m": dist, "collisions": coll, "interventions": causes,
            "distance_between_interventions_m": stretches, "rollout": 0}


def test_metrics_arithmetic_is_exact():
    rs = [_hand("urban/test-0", "urban", 200.0, {"vehicle": 1, "pedestrian": 0, "static": 1},
                {"collision": 2, "stuck": 1, "offroad": 0}, [50.0, 60.0, 40.0]),
          _hand("urban/test-0", "urban", 300.0, {"vehicle": 0, "pedestrian": 1, "static": 0},
                {"collision": 1, "stuck": 0, "offroad": 1}, [100.0, 120.0]),
          _hand("highway/test-0", "highway", 500.0, {"vehicle": 0, "pedestrian": 0, "static": 0},
                {"collision": 0, "stuck": 0, "offroad": 0}, [])]
    doc = aggregate(rs)
    u = doc["per_location"]["urban/test-0"]
    assert u["distance_m"]["mean"] == 250.0
    assert u["collisions"]["mean"] == 1.5
    assert u["interventions"]["mean"] == 2.5
    assert u["collisions_per_100m"]["mean"] == pytest.approx(100 * 3 / 500)
    assert u["interventions_per_100m"]["mean"] == pytest.approx(100 * 5 / 500)
    assert u["distance_between_interventions_m"]["mean"] == pytest.approx(500 / 5)
    assert u["collisions_by_kind"] == {"vehicle": 1, "pedestrian": 1, "static": 1}
    assert u["interventions_by_cause"] == {"collision": 3, "stuck": 1, "offroad": 1}
    assert u["distance_between_interventions_list"] == [50.0, 60.0, 40.0, 100.0, 120.0]
    h = doc["per_scene"]["highway"]
    assert h["collisions_per_100m"] == {"mean": 0.0, "ci_low": 0.0, "ci_high": 0.0}
    assert h["distance_between_interventions_m"]["mean"] == 500.0       # none: the whole distance
    o = doc["overall"]
    assert o["n_rollouts"] == 3 and o["collisions_per_100m"]["mean"] == pytest.approx(100 * 3 / 1000)
    assert set(doc) >= {"schema_version", "overall", "per_scene", "per_location", "rollouts"}


def test_bootstrap_intervals_contain_the_mean():
    rng = np.random.default_rng(0)
    rs = []
    for k in range(12):
        c = int(rng.integers(0, 4))
        rs.append(_hand("urban/test-3", "urban", float(rng.uniform(100, 600)), {"vehicle": c, "pedestrian": 0, "static": 0},
                        {"collision": c, "stuck": int(rng.integers(0, 2)), "offroad": 0}, []))
    m = summarize(rs)
    for key in ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
                "distance_between_interventions_m"):
        s = m[key]
        assert s["ci_low"] <= s["mean"] <= s["ci_high"], key
        assert s["ci_high"] > s["ci_low"], key       # 12 varied rollouts: a real interval
    assert summarize(rs) == m                        # seeded bootstrap


def test_rollout_cli_writes_each_rollout_and_metrics(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = rollout_main(["--expert-pid", "--locations", "urban/test-4", "--rollouts", "2", "--minutes", "0.5",
                       "--workers", "1", "--out", str(out)])
    assert rc == 0
    files = sorted((out / "rollouts").glob("*.json"))
    assert [f.name for f in files] == ["urban_test-4_r0.json", "urban_test-4_r1.json"]
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["per_location"]["urban/test-4"]["n_rollouts"] == 2 and doc["model"] == "expert-pid"
    assert (out / "metrics.csv").read_text().startswith("group,name,n_rollouts")
    printed = capsys.readouterr().out
    assert "urban/test-4" in printed and "figures in" in printed
    assert (out / "report" / "fig5_driving_performance.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run finds the rollouts done and only re-aggregates
    before = [f.stat().st_mtime_ns for f in files]
    assert rollout_main(["--expert-pid", "--locations", "urban/test-4", "--rollouts", "2", "--minutes", "0.5",
                         "--workers", "1", "--out", str(out)]) == 0
    assert [f.stat().st_mtime_ns for f in files] == before


@pytest.mark.parametrize("args,needle", [
    (["--model", "sparse", "--locations", "urban/test-9"], "does not exist"),
    (["--model", "sparse", "--locations", "mars/test-0"], "unknown location"),
    (["--expert", "--rollouts", "0"], "rollouts"),
    (["--expert", "--minutes", "-1"], "minutes"),
    (["--model", "sparse", "--checkpoint", "/nonexistent/run"], "no checkpoint"),
    (["--model", "transformer"], "unknown model"),
])
def test_rollout_cli_bad_input_is_one_line(args, needle, capsys, tmp_path):
    rc = rollout_main(args + ["--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x").exists()


def test_checkpoint_of_another_model_is_refused(tmp_path, capsys):
    from ocdrive_agents.policies import build_model, save_checkpoint

    save_checkpoint(tmp_path / "ck", build_model("baseline", image_size=(96, 160)))
    rc = rollout_main(["--model", "sparse", "--checkpoint", str(tmp_path / "ck"), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "'baseline' model, not 'sparse'" in err[0]


def test_a_rate_of_no_distance_driven_is_undefined_not_a_made_up_number():
    """A car that collided without moving has no rate per 100 m: JSON null and n/a in the table,
    the DAgger log and its CSV (it printed 100000000000.000 [..., 500000000000.000]); a resample
    without distance leaves the interval of the rollouts that drove."""
    from ocdrive_agents.dagger.report import evaluation_columns, summary_line
    from ocdrive_agents.evaluation.protocol import format_stat
    from ocdrive_agents.evaluation.rollout import format_table

    still = [_hand("urban/test-0", "urban", 0.0, {"vehicle": 1, "pedestrian": 0, "static": 0},
                   {"collision": 1, "stuck": 0, "offroad": 0}, []) for _ in range(2)]
    moved = [_hand("highway/test-0", "highway", d, {"vehicle": c, "pedestrian": 0, "static": 0},
                   {"collision": c, "stuck": 0, "offroad": 0}, []) for d, c in ((300.0, 1), (0.0, 1), (500.0, 0))]
    doc = aggregate(still + moved)
    u = doc["per_scene"]["urban"]
    for key in ("collisions_per_100m", "interventions_per_100m", "red_lights_per_100m"):
        assert u[key] == {"mean": None, "ci_low": None, "ci_high": None}, key
        assert '"mean": null' in json.dumps(u[key])
    assert u["collisions"]["mean"] == 1.0 and u["distance_m"]["mean"] == 0.0     # the counts stay
    h = doc["per_scene"]["highway"]["collisions_per_100m"]
    assert h["mean"] == pytest.approx(100 * 2 / 800)
    assert h["ci_low"] <= h["mean"] <= h["ci_high"] < 100        # resamples of the still rollout alone say nothing
    table = format_table(doc)
    assert "n/a" in table and "e+" not in table and "00000000" not in table
    assert format_stat(u["interventions_per_100m"]) == "n/a"
    row = {"round": 1, "beta": 0.5, "frames_collected": 10, "learner_share": 0.5, "aggregate_frames": 20,
           "seconds": {"collect": 1, "train": 1, "eval": 1},
           **evaluation_columns({"overall": doc["per_scene"]["urban"]})}
    assert row["interventions_per_100m"] is None
    line = summary_line(row)
    assert "n/a" in line and "00000000" not in line
