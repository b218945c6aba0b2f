"""The models shipped in the package (trained by ``python -m experiments.paper --scale small --ship``)
are complete, load, and are what ``python -m ocdrive_agents.rollout --model NAME`` uses on a
fresh clone."""

import json

import pytest

from ocdrive_agents.policies.models import MODEL_NAMES, load_checkpoint
from ocdrive_agents.evaluation.rollout import SHIPPED, default_checkpoint, main as rollout_main


@pytest.mark.parametrize("scene", ["urban", "highway"])
@pytest.mark.parametrize("boxes", ["gt", "noisy"])
def test_every_model_is_shipped_and_loads(scene, boxes):
    for name in MODEL_NAMES:
        path = SHIPPED / f"{scene}-{name}-{boxes}"
        model, meta = load_checkpoint(path)
        assert model.config.name == name and tuple(model.config.image_size) == (96, 160)
        assert meta["train"]["boxes"] == boxes           # trained on the box stream its name says


def test_shipped_set_is_small():
    total = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file())
    assert total < 20 * 2 ** 20


def test_fresh_clone_rollout_uses_the_shipped_model(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)                           # no runs/ of our own here
    assert default_checkpoint("urban", "sparse") == SHIPPED / "urban-sparse-gt"
    assert default_checkpoint("urban", "sparse", "noisy") == SHIPPED / "urban-sparse-noisy"
    out = tmp_path / "ev"
    rc = rollout_main(["--model", "sparse", "--locations", "urban/test-1", "--rollouts", "1", "--minutes", "0.2",
                       "--workers", "1", "--no-report", "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["checkpoints"] == {"urban": str(SHIPPED / "urban-sparse-gt")}
    assert doc["overall"]["distance_m"]["mean"] > 0
    # your own run, when there is one, comes first
    (tmp_path / "runs" / "urban-sparse").mkdir(parents=True)
    assert default_checkpoint("urban", "sparse").resolve() == (tmp_path / "runs" / "urban-sparse").resolve()
