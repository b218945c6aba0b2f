"""The models shipped in the package (trained by ``python -m experiments.paper --scale medium --ship``;
``ocdrive_agents/checkpoints/README.md`` says how) are complete, load, and are what ``python -m
ocdrive_agents.rollout --model NAME`` uses on a fresh clone."""

import json

import pytest

from ocdrive_env.errors import OCDriveError

from ocdrive_agents.drivers import SHIPPED, PolicyDriver, default_checkpoint, load_agent
from ocdrive_agents.evaluation.rollout import main as rollout_main
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import build_model, load_checkpoint, save_checkpoint


@pytest.mark.parametrize("scene", ["urban", "highway"])
@pytest.mark.parametrize("boxes", ["gt", "noisy", "detector"])
def test_every_model_is_shipped_and_loads(scene, boxes):
    for name in MODEL_NAMES:
        path = SHIPPED / f"{scene}-{name}-{boxes}"
        model, meta = load_checkpoint(path)
        assert model.config.name == name and tuple(model.config.image_size) == (96, 160)
        if model.config.reads_boxes:                    # trained on the box stream its name says
            assert meta["train"]["boxes"] == boxes
        else:                                           # a model that sees only pixels: any stream's run stands for it
            assert meta["train"]["boxes"] in (boxes, "gt")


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
    # your own run, when there is one, comes first; it is named <scene>-<model>-<boxes> like the shipped ones
    (tmp_path / "runs" / "urban-sparse").mkdir(parents=True)
    assert default_checkpoint("urban", "sparse") == SHIPPED / "urban-sparse-gt"
    (tmp_path / "runs" / "urban-sparse-gt").mkdir(parents=True)
    assert default_checkpoint("urban", "sparse").resolve() == (tmp_path / "runs" / "urban-sparse-gt").resolve()
    assert default_checkpoint("urban", "sparse", "noisy") == SHIPPED / "urban-sparse-noisy"


def test_checkpoint_of_the_other_box_stream_is_refused_unless_asked():
    gt = SHIPPED / "urban-sparse-gt"
    with pytest.raises(OCDriveError) as err:
        load_agent("sparse", gt, "urban", "noisy")
    msg = str(err.value)
    assert "\n" not in msg and "trained on gt boxes, not noisy" in msg and "--any-boxes" in msg
    assert isinstance(load_agent("sparse", gt, "urban", "noisy", allow_other_boxes=True), PolicyDriver)
    assert isinstance(load_agent("sparse", gt, "urban", "gt"), PolicyDriver)
    # without a name, the shipped model of the stream asked for is the one loaded
    assert isinstance(load_agent("sparse", None, "urban", "noisy"), PolicyDriver)


def test_checkpoint_that_does_not_record_its_box_stream_is_accepted(tmp_path):
    save_checkpoint(tmp_path / "ck", build_model("sparse", image_size=(96, 160)))
    for boxes in ("gt", "noisy"):
        assert isinstance(load_agent("sparse", tmp_path / "ck", "urban", boxes), PolicyDriver)


def test_rollout_refuses_the_other_box_stream_in_one_line_unless_any_boxes(tmp_path, capsys):
    args = ["--model", "sparse", "--checkpoint", str(SHIPPED / "urban-sparse-gt"), "--boxes", "noisy",
            "--locations", "urban/test-1", "--rollouts", "1", "--minutes", "0.1", "--workers", "1", "--no-report"]
    rc = rollout_main(args + ["--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "gt" in err[0] and "noisy" in err[0] and "--any-boxes" in err[0], err
    assert not (tmp_path / "x").exists()
    assert rollout_main(args + ["--any-boxes", "--out", str(tmp_path / "y")]) == 0
    doc = json.loads((tmp_path / "y" / "metrics.json").read_text())
    assert doc["boxes"] == "noisy" and doc["checkpoints"] == {"urban": str(SHIPPED / "urban-sparse-gt")}
