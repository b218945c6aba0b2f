"""The ablation's rows and bookkeeping, and how the diagnosis puts an incident in context."""

import hashlib

import torch

from experiments import ablation, diagnose
from ocdrive_agents.policies import build_model, load_checkpoint, save_checkpoint
from ocdrive_agents.training.config import RECIPES


def test_each_drive_minus_row_turns_exactly_its_lever_off():
    rows = ablation.rows()
    assert rows["paper"] == RECIPES["paper"] and rows["drive"] == RECIPES["drive"]
    for lever, off in ablation.LEVER_OFF.items():
        row = rows[f"drive - {lever}"]
        changed = {k for k in row if row[k] != RECIPES["drive"].get(k)}
        assert changed == {k for k, v in off.items() if v != RECIPES["drive"].get(k)}, lever
    assert not ablation.applies("drive - command", "highway") and ablation.applies("drive - speed", "highway")
    # rows that differ only in how the model is executed share one training
    assert ablation.training_levers(rows["drive + expected execution"]) == ablation.training_levers(rows["drive"])
    assert len({ablation.slug(r) for r in rows}) == len(rows)


def test_an_execution_copy_has_the_same_weights(tmp_path):
    torch.manual_seed(0)
    run = save_checkpoint(tmp_path / "run", build_model("sparse", image_size=(48, 80)))
    (run / "train.json").write_text("{}")
    copy = ablation.with_execution(run, "expected", tmp_path / "run-expected")
    model, extra = load_checkpoint(copy)
    assert model.config.lateral == "expected" and extra["executed_as"] == "expected"
    sha = [hashlib.sha256((p / "model.safetensors").read_bytes()).hexdigest() for p in (run, copy)]
    assert sha[0] == sha[1]


def test_the_table_reads_its_results():
    stat = {"mean": 1.0, "ci_low": 0.5, "ci_high": 2.0}
    r = {k: stat for k in ablation.METRICS}
    r.update(km=2.5, by_cause={"collision": 1, "stuck": 2, "offroad": 3}, red_lights=0, val_accuracy=0.8, train_fps=900)
    text = ablation.table({"urban|sparse|drive": r})
    assert "| urban | sparse | drive | 2.50 |" in text and "1 / 2 / 3" in text and "0.800" in text
    other = ablation.table({"urban|sparse|drive": {**r, "starts": {"a#0": [1, 100.0]}},
                            "urban|sparse|paper": {**r, "starts": {"a#0": [3, 100.0]}}})
    assert "+2.00 [+2.00, +2.00]" in other


def _rows(n, command=0, light="none", expert_lon=2, deviations=0):
    return [diagnose.Frame(t, command, 10.0, light, 0.0, 2, True, expert_lon, deviations) for t in range(n)]


def test_incidents_are_put_in_context():
    stuck = {"cause": "stuck"}
    assert diagnose.classify(stuck, _rows(40, light="red")) == "red light"
    assert diagnose.classify(stuck, _rows(40, light="green", expert_lon=0)) == "expert would go"
    assert diagnose.classify(stuck, _rows(40, light="green", expert_lon=2)) == "expert waits too"
    off = {"cause": "offroad"}
    assert diagnose.classify(off, _rows(40, command=3)) == "turn"
    assert diagnose.classify(off, _rows(40, command=2)) == "straight through"
    assert diagnose.classify(off, _rows(40, command=0)) == "lane"
    wrong = _rows(100, command=1)
    wrong[-1] = wrong[-1]._replace(deviations=1)      # left the route in the last 5 s
    assert diagnose.classify(off, wrong) == "turn, wrong way"


def test_paired_differences_compare_the_same_starts():
    a = {"starts": {"urban/test-0#0": [2, 100.0], "urban/test-0#1": [0, 100.0], "urban/test-1#0": [1, 100.0]}}
    b = {"starts": {"urban/test-0#0": [1, 100.0], "urban/test-0#1": [0, 100.0], "urban/test-9#0": [5, 100.0]}}
    d = ablation.paired_difference(a, b)
    assert d["starts"] == 2 and d["mean"] == 0.5                 # (2 + 0) / 200 m - (1 + 0) / 200 m, per 100 m
    assert d["ci_low"] <= d["mean"] <= d["ci_high"]
    assert ablation.paired_difference(a, {"starts": {}}) is None


def test_route_following_counts_intersections_entered():
    rows = [diagnose.Frame(t, 1, m, "none", 3.0, 0, True, 0, d)
            for t, (m, d) in enumerate([(5.0, 0), (1.0, 0), (-2.0, 0), (-6.0, 1), (20.0, 1), (0.5, 1), (-1.0, 1)])]
    assert diagnose.route_following(rows) == {"intersections": 2, "deviations": 1}
