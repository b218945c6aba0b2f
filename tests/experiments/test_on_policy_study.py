"""The study's on-policy training (``--training dagger``): every model BC and then DAgger rounds,
the last round being the model the study evaluates and ships."""

from __future__ import annotations

import dataclasses
import json

import pytest

from experiments import paper
from experiments.stages import ONPOLICY_FILE, Study, ship_checkpoints
from experiments.study import SCALES, Scale, dagger_dir, data_dir, onpolicy_dir, onpolicy_staging, run_dir
from ocdrive_agents.dagger.rounds import SUMMARY_NAME
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.training.train import SUMMARY_FILE

MICRO = Scale("micro", frames={"urban": 240, "highway": 120}, episode_s=10.0, test_frames=120, epochs=1,
              rollouts=1, minutes=0.02, fractions=(1.0,), offline_epochs=1, dagger_rounds=1, dagger_frames=120,
              dagger_round_epochs=1, dagger_eval_minutes=0.02, video=(), maps=(), on_policy_rounds=1,
              on_policy_share=0.5, on_policy_round_epochs=1)


def study(tmp_path, **kw) -> Study:
    return Study(MICRO, tmp_path / "work", tmp_path / "out", workers=1, device="cpu", **kw)


def test_a_model_trained_on_policy_is_its_last_dagger_round(tmp_path, monkeypatch):
    s = study(tmp_path)
    assert s.on_policy and s.training == "dagger"
    s._collect("urban", MICRO.frames["urban"], "train")
    s._train("urban", "dense", "gt")
    run = run_dir(s.work, "urban", "dense", "gt")
    dag = onpolicy_dir(s.work, "urban", "dense", "gt")
    assert dag == s.work / "onpolicy" / run.name
    doc = json.loads((dag / SUMMARY_NAME).read_text())
    assert doc["complete"] and [r["round"] for r in doc["rounds"]] == [0, 1]
    assert doc["rounds"][1]["frames_collected"] == MICRO.on_policy_frames("urban") == 120
    assert doc["rounds"][1]["learner_share"] > 0                  # the learner drove some of the frames
    assert doc["settings"]["recipe"] == "drive" and doc["settings"]["eval_rollouts"] == 0
    assert doc["settings"]["data"] == str(data_dir(s.work, "urban").resolve())
    # the run folder is round 1's model, whole, with where it came from
    last = dag / "round-1"
    assert (run / "model.safetensors").read_bytes() == (last / "model.safetensors").read_bytes()
    assert (run / "model.safetensors").read_bytes() != (dag / "round-0" / "model.safetensors").read_bytes()
    origin = json.loads((run / ONPOLICY_FILE).read_text())
    assert origin["dagger_run"] == f"onpolicy/{run.name}" and origin["round"] == 1
    assert load_checkpoint(run)[0].config.name == "dense"
    assert not any(p.exists() for p in onpolicy_staging(s.work, run.name))     # nothing left of the copy
    # a finished training is not redone
    stamp = (run / SUMMARY_FILE).stat().st_mtime_ns
    s._train("urban", "dense", "gt")
    assert (run / SUMMARY_FILE).stat().st_mtime_ns == stamp
    # --ship copies the study's streams into the package and says how they were trained
    import shutil

    from ocdrive_agents import drivers
    from ocdrive_agents.names import MODEL_NAMES

    for scene in ("urban", "highway"):
        for model in MODEL_NAMES:
            for boxes in ("gt", "detector"):
                other = run_dir(s.work, scene, model, boxes)
                if not other.exists():
                    shutil.copytree(run, other)                  # stand-ins: every run the package needs
    shipped = tmp_path / "package"
    monkeypatch.setattr(drivers, "SHIPPED", shipped)
    monkeypatch.setattr(drivers, "shipped_checkpoint", lambda sc, m, b: shipped / f"{sc}-{m}-{b}")
    (shipped / "urban-sparse-noisy").mkdir(parents=True)     # shipped by an earlier study of the noisy stream
    ship_checkpoints(MICRO, s.work, on_policy=True, recipe="drive", boxes=("gt", "detector"))
    names = sorted(p.name for p in shipped.iterdir() if p.is_dir())
    assert len(names) == 25 and "urban-sparse-detector" in names and [n for n in names if "noisy" in n] == \
        ["urban-sparse-noisy"]
    readme = (shipped / "README.md").read_text()
    assert "--training dagger --boxes detector --ship" in readme and "last DAgger round" in readme
    assert "`<scene>-<model>-noisy` models are not this study's" in readme and "-detector` models are not" not in readme
    assert (shipped / "urban-baseline-detector" / "model.safetensors").read_bytes() == \
        (run_dir(s.work, "urban", "baseline", "gt") / "model.safetensors").read_bytes()


def test_on_policy_training_makes_the_learning_curve_and_replaces_the_dagger_stage(tmp_path):
    s = study(tmp_path)
    stages = {t.stage for t in s.tasks()}
    assert "dagger" not in stages and "train" in stages
    # the first town seed of the DAgger models on GT boxes is the learning curve (evaluated each round)
    assert onpolicy_dir(s.work, "urban", "sparse", "gt") == dagger_dir(s.work, "sparse")
    for args in (("urban", "sparse", "noisy"), ("highway", "sparse", "gt"), ("urban", "sparse", "gt", 1),
                 ("urban", "dense", "gt")):
        assert onpolicy_dir(s.work, *args).parent == s.work / "onpolicy"
    # a box-agnostic model's noisy row is its GT run, on-policy too
    assert onpolicy_dir(s.work, "urban", "baseline", "noisy") == dagger_dir(s.work, "baseline")
    cost = {t.key: t.cost for t in s.tasks()}
    bc = {t.key: t.cost for t in study(tmp_path / "bc", training="bc").tasks()}
    assert cost["train/urban-dense-gt"] > bc["train/urban-dense-gt"]
    assert cost["train/urban-sparse-gt"] > cost["train/urban-dense-gt"]     # its rounds are evaluated


def test_the_training_follows_the_recipe_unless_named_and_is_part_of_the_settings(tmp_path):
    assert study(tmp_path / "a", recipe="paper").training == "bc"       # the paper's preset is BC
    assert study(tmp_path / "b").training == "dagger"
    assert study(tmp_path / "c", recipe="paper", training="dagger").on_policy
    bc = study(tmp_path / "d", training="bc")
    assert not bc.on_policy and "training" not in bc._settings()       # a BC study keeps its old settings
    assert {t.stage for t in bc.tasks()} >= {"dagger"}
    assert study(tmp_path / "e")._settings()["training"] == "dagger"
    # a scale without rounds trains BC whatever --training says (tiny, the smoke run)
    assert not Study(SCALES["tiny"], tmp_path / "f", tmp_path / "g", 1, "cpu").on_policy
    assert dataclasses.replace(MICRO, on_policy_rounds=0).describe().endswith("every model is BC)")
    # the sentence names the DAgger curve the study really makes: the on-policy rounds, or the DAgger stage's
    medium = SCALES["medium"]
    assert "DAgger curve: the on-policy rounds of the town sparse and baseline models" in medium.describe()
    assert f"DAgger: {medium.dagger_rounds} round(s) of {medium.dagger_frames:,} frames" not in medium.describe()
    as_bc = medium.describe(on_policy=False)
    assert f"DAgger: {medium.dagger_rounds} round(s) of {medium.dagger_frames:,} frames" in as_bc
    assert as_bc.endswith("(--training bc: every model is BC)")


def test_an_unknown_training_is_a_usage_error(capsys):
    assert paper.main(["--scale", "tiny", "--training", "rl"]) == 2
    assert "--training" in capsys.readouterr().err


def test_the_learned_detector_as_the_study_s_second_box_stream(tmp_path):
    import h5py

    from experiments.study import SECOND_STREAMS, StudyError, eval_dir, streams

    s = study(tmp_path, boxes="detector")                              # on-policy, on the detector's boxes
    assert s.streams == ("gt", "detector") and s._settings()["boxes"] == "detector"
    assert "boxes" not in study(tmp_path / "n")._settings()                 # a noisy-box study keeps its settings
    keys = [t.key for t in s.tasks()]
    assert [k for k in keys if k.startswith("label/")] == ["label/urban", "label/highway", "label/urban-test"]
    assert keys.index("label/urban-test") < keys.index("train/urban-sparse-gt")
    assert "train/urban-sparse-detector" in keys and "evaluate/sparse-detector" in keys
    assert not any("noisy" in k for k in keys) and "train/urban-baseline-detector" not in keys   # box-agnostic
    with pytest.raises(StudyError, match="noisy, detector"):
        streams("learned")
    assert SECOND_STREAMS == ("noisy", "detector")
    # label, train on the detector's boxes, drive on them
    s._collect("urban", MICRO.frames["urban"], "train")
    s._label("urban")
    shards = sorted(data_dir(s.work, "urban").glob("*.h5"))
    with h5py.File(shards[0], "r") as f:
        assert f["frames/detector_boxes"].shape[0] == f["frames/gt_boxes"].shape[0]
    s._train("urban", "sparse", "detector")
    run = run_dir(s.work, "urban", "sparse", "detector")
    assert json.loads((run / SUMMARY_FILE).read_text())["settings"]["config"]["boxes"] == "detector"
    dag = json.loads((onpolicy_dir(s.work, "urban", "sparse", "detector") / SUMMARY_NAME).read_text())
    assert dag["complete"] and dag["settings"]["boxes"] == "detector"
    out = eval_dir(s.work, "sparse", "detector")
    s._drive("sparse", "detector", ("urban",), {"urban": run}, out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["boxes"] == "detector" and metrics["overall"]["n_rollouts"] == len(metrics["rollouts"]) == 6
