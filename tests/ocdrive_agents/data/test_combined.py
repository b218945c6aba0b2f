"""Several dataset directories read as one (``--data DIR [DIR ...]``): collections made with
another seed combine, rows and episodes stay each directory's, and mismatches are refused."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from ocdrive_agents.data.collect import main as collect_main
from ocdrive_agents.data.dataset import DatasetError, open_dataset, verify_dataset


def _collect(out, seed, size="32x48", frames=48):
    rc = collect_main(["--frames", str(frames), "--episode-s", "2", "--workers", "1", "--seed", str(seed),
                       "--image-size", size, "--noise-every", "0", "--quiet", "--out", str(out)])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    root = tmp_path_factory.mktemp("combined")
    return _collect(root / "a", seed=1), _collect(root / "b", seed=2, frames=72)


def test_rows_are_the_directories_rows_in_order(two):
    a, b = (open_dataset(d) for d in two)
    both = open_dataset(list(two))
    assert len(both) == len(a) + len(b) == 48 + 72
    assert [s.directory for s in both.sources] == list(two)
    assert list(both.episodes["source"]) == [0] * len(a.episodes) + [1] * len(b.episodes)
    assert list(both.episodes["seed"]) == list(a.episodes["seed"]) + list(b.episodes["seed"])
    rows = [0, len(a) - 1, len(a), len(both) - 1]
    got = both.get(rows, ["image", "label"])
    for r, want in zip(rows, [a[0], a[len(a) - 1], b[0], b[len(b) - 1]]):
        i = rows.index(r)
        assert np.array_equal(got["image"][i], want["image"]) and got["label"][i] == want["label"]
    assert np.array_equal(both.column("label"), np.concatenate([a.column("label"), b.column("label")]))
    m = both.manifest
    assert m["n_frames"] == 120 and [s["seed"] for s in m["sources"]] == [1, 2]


def test_split_keeps_whole_episodes_across_directories(two):
    both = open_dataset(list(two))
    train, val = both.split(val_fraction=0.3, seed=0, drop_flagged=False)
    assert len(np.intersect1d(train, val)) == 0 and len(train) + len(val) == len(both)
    ep_of = np.repeat(np.arange(len(both.episodes)), both.episodes["length"])
    assert not set(ep_of[train]) & set(ep_of[val])
    assert verify_dataset(list(two)).sources[1].directory == two[1]


def test_one_directory_in_a_list_is_that_directory(two):
    one = open_dataset([two[0]])
    assert one.manifest == open_dataset(two[0]).manifest and "sources" not in one.manifest


@pytest.mark.parametrize("case", ["twice", "same-collection", "other-image-size"])
def test_mismatches_are_one_line_errors(two, tmp_path, case):
    a = two[0]
    if case == "twice":
        other, needle = a, "given twice"
    elif case == "same-collection":
        other = tmp_path / "copy"
        shutil.copytree(a, other)
        needle = "same collection"
    else:
        other, needle = _collect(tmp_path / "small", seed=3, size="24x40"), "differ in image_size"
    with pytest.raises(DatasetError, match=needle) as exc:
        open_dataset([a, other])
    assert "\n" not in str(exc.value)


def test_a_damaged_directory_names_itself(two, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(two[1], b)
    (b / "shard-00000.h5").unlink()
    with pytest.raises(DatasetError, match=str(b)):
        open_dataset([two[0], b])


def test_train_and_offline_read_several_directories(two, tmp_path, capsys):
    import json

    from ocdrive_agents.training.offline import main as offline_main
    from ocdrive_agents.training.train import main as train_main

    out = tmp_path / "run"
    rc = train_main(["--model", "baseline", "--data", *map(str, two), "--out", str(out), "--epochs", "1",
                     "--batch-size", "16", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "train.json").read_text())
    assert summary["settings"]["data"] == [str(d.resolve()) for d in two]
    assert summary["settings"]["dataset_frames"] == 120
    assert summary["split"]["train_frames"] + summary["split"]["val_frames"] <= 120
    # --resume with only one of the directories is other data: refused, naming it
    rc = train_main(["--model", "baseline", "--data", str(two[0]), "--out", str(out), "--epochs", "1", "--resume",
                     "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "data" in err[0]
    rc = offline_main(["--model", "baseline", "--data", *map(str, two), "--out", str(tmp_path / "off"),
                       "--fractions", "1", "--epochs", "1"])
    assert rc == 0
    doc = json.loads((tmp_path / "off" / "offline.json").read_text())
    assert " + ".join(map(str, two)) in doc["test_set"]


def test_dagger_round0_takes_several_directories(two, tmp_path):
    import json

    from ocdrive_agents.dagger import DaggerConfig, run_dagger

    cfg = DaggerConfig(model="baseline", rounds=1, frames_per_round=24, episode_s=2.0, image_size=(32, 48),
                       epochs=1, round_epochs=1, eval_rollouts=0, workers=1, seed=1)
    doc = run_dagger(cfg, tmp_path / "dg", data=list(two), progress=False, echo=lambda *a: None)
    agg = open_dataset(tmp_path / "dg" / "data")
    assert doc["rounds"][0]["frames_collected"] == 120 and len(agg) == doc["rounds"][1]["aggregate_frames"] == 144
    index = agg.episodes["index"]
    assert len(set(index)) == len(index) and list(index) == sorted(index)   # episodes renumbered, never twice
    round0 = agg.get(np.arange(120), ["image"])["image"]
    a, b = (open_dataset(d) for d in two)
    assert np.array_equal(round0[:48], a.get(np.arange(48), ["image"])["image"])
    assert np.array_equal(round0[48:], b.get(np.arange(72), ["image"])["image"])
    settings = json.loads((tmp_path / "dg" / "dagger.json").read_text())["settings"]
    assert settings["data"] == [str(d.resolve()) for d in two]
