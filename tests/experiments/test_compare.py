"""experiments.compare on real evaluations: the paired difference is the one of the records'
own counts over the shared starts, progress is metres per minute against the expert's, and a
folder without metrics is one line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from experiments import compare
from ocdrive_agents.evaluation.paired import paired_difference, start_table
from ocdrive_agents.evaluation.rollout import main as rollout_main


@pytest.fixture(scope="module")
def evaluations(tmp_path_factory):
    root = tmp_path_factory.mktemp("compare")
    common = ["--env", "OCDrive-Urban-v0", "--locations", "urban/test-0,urban/test-1", "--rollouts", "2",
              "--minutes", "0.4", "--workers", "1", "-q", "--no-report"]
    out = {}
    for name, who in (("expert", ["--expert"]), ("straight", ["--model", "straight-fast"])):
        out[name] = root / name
        assert rollout_main([*who, *common, "--out", str(out[name])]) == 0      # python -m ocdrive_agents.rollout
    return out


def test_paired_difference_is_the_records_own(evaluations, tmp_path):
    res = compare.compare([evaluations["expert"], evaluations["straight"]], expert=evaluations["expert"])
    rows = res["urban"]
    ex, st = rows[str(evaluations["expert"])], rows[str(evaluations["straight"])]
    docs = {k: json.loads((v / "metrics.json").read_text()) for k, v in evaluations.items()}
    assert st["rollouts"] == ex["rollouts"] == 4
    n = sum(sum(r["interventions"].values()) for r in docs["straight"]["rollouts"])
    m = sum(r["distance_m"] for r in docs["straight"]["rollouts"])
    assert st["interventions"] == n and st["km"] == pytest.approx(m / 1000)
    assert n > 0       # a constant straight-fast driver leaves the road or hits something in 24 s of town
    d = st["vs_reference"]
    assert d["starts"] == 4 and ex["vs_reference"] is None
    ne = sum(sum(r["interventions"].values()) for r in docs["expert"]["rollouts"])
    me = sum(r["distance_m"] for r in docs["expert"]["rollouts"])
    assert d["mean"] == pytest.approx(100 * n / m - 100 * ne / me)
    assert d["ci_low"] <= d["mean"] <= d["ci_high"]
    assert ex["progress_vs_expert"] == pytest.approx(1.0)
    assert st["progress_vs_expert"] == pytest.approx(st["m_per_min"] / ex["m_per_min"])
    assert compare.main([str(evaluations["expert"]), f"constant={evaluations['straight']}", "--json",
                         str(tmp_path / "c.json"), "--md", str(tmp_path / "c.md"), "-q"]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["urban"][str(evaluations["straight"])]["interventions"] == n
    line = [x for x in (tmp_path / "c.md").read_text().splitlines() if "| constant |" in x]
    assert len(line) == 1 and f"| {100 * n / m:.2f} |" in line[0] and f"{d['mean']:+.2f} [" in line[0]


def test_paired_difference_needs_shared_starts_and_metres():
    a = {"l#0": [1.0, 100.0], "l#1": [0.0, 50.0]}
    assert paired_difference(a, {"m#0": [0.0, 10.0]}) is None
    assert paired_difference(a, {"l#0": [0.0, 0.0]}) is None          # no metre driven: no rate, not 1e11
    d = paired_difference(a, {"l#0": [0.0, 100.0], "l#1": [1.0, 50.0], "x#9": [5.0, 1.0]})
    assert d["starts"] == 2 and d["mean"] == pytest.approx(0.0)
    rolls = [{"location": "urban/test-0", "rollout": 1, "scene": "urban", "interventions": {"stuck": 2, "offroad": 1},
              "distance_m": 12.5}]
    assert start_table(rolls) == {"urban/test-0#1": [3.0, 12.5]} and start_table(rolls, "highway") == {}
    two, five = ([{**rolls[0], "minutes": m}] for m in (2.0, 5.0))      # one start, two protocols: never paired
    assert list(start_table(five)) == ["urban/test-0#1@5min"]
    assert paired_difference(start_table(two), start_table(five)) is None
    assert np.isfinite(d["ci_low"]) and np.isfinite(d["ci_high"])


def test_a_folder_without_metrics_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "experiments.compare", str(tmp_path), str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "holds no metrics.json" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
