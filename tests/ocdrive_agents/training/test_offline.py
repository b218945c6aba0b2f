"""The offline study: the 900-bin encoding, chance level, the Table I run, several training seeds, bad input."""

import json
import math
import shutil

import h5py
import numpy as np
import pytest
import torch

from ocdrive_agents.data.collect import Settings, collect
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.policies import build_model
from ocdrive_agents.training.offline import main, run, spread
from ocdrive_agents.training.speedbins import SpeedBins
from ocdrive_agents.training.train import InMemoryFrames, evaluate


def _collect(factory, name: str, frames: int, seed: int, **settings):
    """A small town dataset of 48 x 80 frames in a fresh temporary folder ``name``."""
    out = factory.mktemp("off") / name
    collect(Settings(env_id="OCDrive-Urban-v0", frames=frames, seed=seed, episode_s=10.0, image_size=(48, 80),
                     **settings), out, n_workers=2, quiet=True)
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _collect(tmp_path_factory, "urban", 1200, 5)


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    return _collect(tmp_path_factory, "urban-test", 240, 6, locations="test")


def test_bins_round_trip_values_to_their_bin():
    b = SpeedBins(6.0, 0.6)
    assert b.n_classes == 900
    ev, ew = b.edges()
    assert len(ev) == len(ew) == 31 and ev[0] == 0 and ev[-1] == 6.0 and ew[0] == -0.6
    classes = np.arange(900)
    centres = b.centers(classes)
    assert np.array_equal(b.encode(centres), classes)
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(0, 6, 500), rng.uniform(-0.6, 0.6, 500)], 1)
    back = b.centers(b.encode(x))
    assert np.all(np.abs(back[:, 0] - x[:, 0]) <= 0.1 + 1e-9) and np.all(np.abs(back[:, 1] - x[:, 1]) <= 0.02 + 1e-9)
    # out of range: the end bins
    assert b.encode(np.array([[-1.0, -5.0], [99.0, 5.0]])).tolist() == [0, 899]
    fixed = SpeedBins.from_data(np.array([[5.3, 0.31], [0.0, -0.42]]))
    assert (fixed.v_max, fixed.w_max) == (5.5, 0.45)


def test_uniform_predictor_scores_ln_900(data):
    ds = open_dataset(data)
    model = build_model("sparse", image_size=(48, 80), offline_bins=30)
    with torch.no_grad():
        for p in model.offline_head.parameters():
            p.zero_()
    store = InMemoryFrames(ds, np.arange(len(ds)), "gt", target="future")
    r = evaluate(model, store, bins=SpeedBins(6.0, 0.6))
    assert r["loss"] == pytest.approx(math.log(900), abs=1e-5)


def test_table_one_run(data, tmp_path, capsys):
    out = tmp_path / "study"
    rc = main(["--model", "baseline,sparse", "--data", str(data), "--fractions", "0.5,1", "--epochs", "1",
               "--out", str(out), "--quiet"])
    assert rc == 0
    doc = json.loads((out / "offline.json").read_text())
    assert set(doc["results"]) == {"baseline", "sparse"}
    assert set(doc["results"]["sparse"]) == {"0.5", "1"}
    assert doc["uniform_loss"] == pytest.approx(math.log(900))
    for row in doc["results"].values():
        assert row["0.5"]["train_frames"] < row["1"]["train_frames"]
        assert all(0 < v["test_loss"] < 2 * math.log(900) for v in row.values())
    table = (out / "table.md").read_text()
    assert "| % data trained on | 50% | 100% |" in table and "| sparse object |" in table
    assert (out / "offline_loss.png").stat().st_size > 10_000
    assert "sparse object" in capsys.readouterr().out
    # a second run reuses the trained models
    before = (out / "sparse-1" / "model.safetensors").stat().st_mtime_ns
    assert main(["--model", "sparse", "--data", str(data), "--fractions", "1", "--epochs", "1", "--out", str(out),
                 "--quiet"]) == 0
    assert (out / "sparse-1" / "model.safetensors").stat().st_mtime_ns == before


def test_several_seeds_mean_spread_and_resume(data, held_out, tmp_path, capsys):
    out = tmp_path / "seeds"
    doc = run(("sparse",), data, out, fractions=(1.0,), test_data=held_out, epochs=1, seed=3, progress=False, seeds=2)
    cell = doc["results"]["sparse"]["1"]
    losses = cell["test_losses"]
    assert len(losses) == 2 and losses[0] != losses[1]            # two seeds train two different models
    assert cell["test_loss"] == pytest.approx(np.mean(losses))
    assert (cell["test_loss_low"], cell["test_loss_high"]) == (min(losses), max(losses))
    assert doc["seeds"] == 2 and doc["spread"] == "min-max"
    seeds = {d.name: json.loads((d / "train.json").read_text())["settings"]["config"]["seed"] for d in out.iterdir()
             if d.is_dir()}
    assert seeds == {"sparse-1": 3, "sparse-1-seed4": 4}
    table = (out / "table.md").read_text()
    assert "Mean over 2 training seeds (3 .. 4)" in table
    assert f"| sparse object | **{np.mean(losses):.2f}** [{min(losses):.2f}, {max(losses):.2f}] |" in table
    with open(out / "table.csv") as fh:
        row = next(iter(__import__("csv").DictReader(fh)))
    assert [float(x) for x in row["test_losses"].split()] == pytest.approx(losses, abs=1e-5)
    # a third seed: the two finished ones are reused, and 3 seeds give a Student-t interval
    mtimes = {n: (out / n / "model.safetensors").stat().st_mtime_ns for n in seeds}
    doc3 = run(("sparse",), data, out, fractions=(1.0,), test_data=held_out, epochs=1, seed=3, progress=False, seeds=3)
    assert {n: (out / n / "model.safetensors").stat().st_mtime_ns for n in seeds} == mtimes
    c3 = doc3["results"]["sparse"]["1"]
    assert c3["test_losses"][:2] == pytest.approx(losses) and doc3["spread"] == "t95"
    half = 4.303 * np.std(c3["test_losses"], ddof=1) / np.sqrt(3)
    assert (c3["test_loss_low"], c3["test_loss_high"]) == pytest.approx((c3["test_loss"] - half, c3["test_loss"] + half))
    assert (out / "offline_loss.png").stat().st_size > 10_000
    # a folder trained with another seed is not reused as this one
    rc = main(["--model", "sparse", "--data", str(data), "--test-data", str(held_out), "--fractions", "1",
               "--epochs", "1", "--seed", "4", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "trained with seed 3, not 4" in err[0]


def test_spread_of_one_seed_is_the_loss_itself():
    assert spread([2.5]) == (2.5, 2.5, 2.5, "none")


@pytest.mark.parametrize("args,code,needle", [
    (["--seeds", "2"], 2, "needs --test-data"),
    (["--seeds", "0"], 2, "[1, 100]"),
    (["--fractions", "0,0.5"], 2, "(0, 1]"),
    (["--fractions", "1.5"], 2, "(0, 1]"),
    (["--model", "resnet"], 2, "unknown model"),
])
def test_bad_input_is_one_line(data, tmp_path, capsys, args, code, needle):
    rc = main(["--data", str(data), "--out", str(tmp_path / "x")] + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == code and len(err) == 1 and needle in err[0]


def test_dataset_without_future_targets_is_refused(data, tmp_path, capsys):
    bad = tmp_path / "nofuture"
    shutil.copytree(data, bad)
    for shard in bad.glob("shard-*.h5"):
        with h5py.File(shard, "a") as f:
            del f["frames/future_speed"]
    rc = main(["--data", str(bad), "--out", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and err[0].startswith("error:")
