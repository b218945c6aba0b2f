"""DAgger: the beta schedules, who acts in a mixture episode and what is labelled, the bound on the
aggregate, resume after a killed round, bad input, and one end-to-end run of the command."""

import json

import numpy as np
import pytest
import torch

from ocdrive_agents.dagger import collection, rounds
from ocdrive_agents.data.collect import Settings, collect
from ocdrive_agents.dagger import (DAGGER_FIELDS, DaggerConfig, DaggerError, MixtureSpec, after_collision, beta_schedule,
                                   drive_mixture_episode, main, make_mixture_env, run_dagger)
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.data.episodes import FRAME_FIELDS
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.evaluation.rollout import PolicyDriver
from ocdrive_agents.training.train import TrainConfig, train
from ocdrive_env.control import PIDController

SIZE = (48, 80)
QUIET = dict(progress=False, echo=lambda *a: None)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def round0(tmp_path_factory):
    """A tiny expert dataset: 480 frames, 4 episodes of 10 s."""
    out = tmp_path_factory.mktemp("dagger") / "expert"
    collect(Settings(env_id="OCDrive-Urban-v0", frames=480, seed=4, episode_s=10.0, image_size=SIZE), out,
            n_workers=1, quiet=True)
    return out


@pytest.fixture(scope="module")
def bc(round0, tmp_path_factory):
    """A briefly trained BC run on ``round0`` (the learner of the episode tests)."""
    out = tmp_path_factory.mktemp("dagger") / "bc"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    train(TrainConfig(model="sparse", epochs=1, batch_size=64), round0, out, **QUIET)
    torch.set_num_threads(n)
    return out


def small_cfg(**kw):
    base = dict(model="sparse", rounds=2, frames_per_round=240, episode_s=10.0, image_size=SIZE, epochs=1,
                round_epochs=1, eval_rollouts=0, workers=1, max_frames=650, seed=1)
    base.update(kw)
    return DaggerConfig(**base)


@pytest.fixture(scope="module")
def clean_run(round0, tmp_path_factory):
    out = tmp_path_factory.mktemp("dagger") / "clean"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    run_dagger(small_cfg(), out, data=round0, **QUIET)
    torch.set_num_threads(n)
    return out


# ------------------------------------------------------------------------------ schedules
def test_beta_schedules_give_the_documented_values():
    assert [beta_schedule("linear", None, i, 3) for i in range(4)] == pytest.approx([1, 2 / 3, 1 / 3, 0])
    assert [beta_schedule("linear", 2, i, 5) for i in range(6)] == pytest.approx([1, 0.5, 0, 0, 0, 0])   # clamped at 0
    assert [beta_schedule("linear", 10, i, 3) for i in range(4)] == pytest.approx([1, 0.9, 0.8, 0.7])
    assert [beta_schedule("exponential", None, i, 4) for i in range(5)] == pytest.approx([1, 0.5, 0.25, 0.125, 0.0625])
    assert [beta_schedule("exponential", 0.8, i, 3) for i in range(4)] == pytest.approx([1, 0.8, 0.64, 0.512])
    assert [beta_schedule("exponential", 0.0, i, 2) for i in range(3)] == [1.0, 0.0, 0.0]   # round 0 is expert data
    assert [beta_schedule("exponential", 1.0, i, 2) for i in range(3)] == [1.0, 1.0, 1.0]
    assert DaggerConfig(rounds=3, workers=1).betas() == pytest.approx([1, 2 / 3, 1 / 3, 0])
    for kind, param in (("cosine", None), ("exponential", 1.5), ("exponential", -0.1), ("linear", 0), ("linear", -2),
                        ("linear", float("nan"))):
        with pytest.raises(DaggerError):
            beta_schedule(kind, param, 1, 3)
    with pytest.raises(DaggerError):
        beta_schedule("linear", None, -1, 3)
    with pytest.raises(DaggerError):
        beta_schedule("linear", None, 1, 0)


@pytest.mark.parametrize("bad", [dict(rounds=0), dict(beta="exponential", beta_param=1.5), dict(model="resnet"),
                                 dict(max_frames=100, frames_per_round=200), dict(retrain="warm"), dict(boxes="lidar"),
                                 dict(eval_minutes=0), dict(image_size=(7, 7)), dict(env_id="CartPole-v1")])
def test_config_rejects_bad_settings(bad):
    with pytest.raises(DaggerError):
        DaggerConfig(workers=1, **bad)


# ------------------------------------------------------------------------------ one mixture episode
def _replay(spec, ep, model):
    """Drive the logged executed commands again in a fresh env with expert labels: each stored
    frame must be the state replayed, its label the expert's for that state, and the executed
    command the expert's or the learner's action through a fresh shared PID."""
    env = make_mixture_env(spec)
    obs, info = env.reset(seed=spec.seed)
    pid = PIDController(env.world_config.speed_limit, env.world_config.dt)
    f = ep.frames
    for t in range(len(ep)):
        e = env.world.ego
        assert np.array_equal(obs["image"], f["image"][t]), t
        assert int(f["label"][t]) == int(info["expert_action"]), t
        np.testing.assert_array_equal(f["expert_command"][t], np.float32(info["expert_command"]))
        if f["expert_acted"][t]:
            assert f["learner_action"][t] == -1
            np.testing.assert_array_equal(f["executed_command"][t], np.float32(info["expert_command"]))
        else:
            a = int(f["learner_action"][t])
            assert 0 <= a < 9
            with torch.no_grad():
                out = model(torch.from_numpy(f["image"][t][None]), torch.from_numpy(f["gt_boxes"][t][None]),
                            torch.from_numpy(f["gt_box_mask"][t][None].astype(bool)),
                            speed=torch.tensor([[f["speed"][t]]]))
            assert int(out.logits[0].argmax()) == a, t           # the learner's own action on this frame
            if t == 0 or f["expert_acted"][t - 1]:
                pid.reset()
            np.testing.assert_array_equal(f["executed_command"][t], np.float32(pid(a, e.speed, e.yaw_rate)))
        obs, _, _, _, info = env.step(f["executed_command"][t])
        if info["new_collision"]:
            obs = after_collision(env, info)


@pytest.mark.parametrize("beta", [1.0, 0.0, 0.5])
def test_who_acts_and_every_label_is_the_experts(bc, beta):
    model, _ = load_checkpoint(bc)
    spec = MixtureSpec(env_id="OCDrive-Urban-v0", index=7, seed=11, frames=90, round=2, beta=beta, image_size=SIZE)
    ep = drive_mixture_episode(spec, PolicyDriver(model))
    f = ep.frames
    assert set(f) == set(FRAME_FIELDS) | set(DAGGER_FIELDS) and len(ep) == 90
    assert (f["round"] == 2).all() and not f["noise"].any() and not f["after_noise"].any()
    if beta == 1.0:
        assert f["expert_acted"].all() and (f["learner_action"] == -1).all()
        np.testing.assert_array_equal(f["executed_command"], f["expert_command"])
    elif beta == 0.0:
        assert not f["expert_acted"].any() and (f["learner_action"] >= 0).all()
    else:
        assert 0.2 < f["expert_acted"].mean() < 0.8
    _replay(spec, ep, model)
    again = drive_mixture_episode(spec, PolicyDriver(model))          # reproducible from the spec
    for k in ("label", "executed_command", "expert_acted", "pose"):
        np.testing.assert_array_equal(f[k], again.frames[k])


def test_the_expert_takes_over_where_the_protocol_would():
    """A learner that steers hard left leaves its lane at once: with take-overs the expert drives
    from each incident for at least ``takeover_s`` and the episode counts the incidents; without,
    the learner drives every frame whatever happens. Labels stay the expert's either way."""
    from ocdrive_agents.drivers import ConstantDriver
    from ocdrive_env.control import FAST, LEFT, action_index

    base = dict(env_id="OCDrive-Urban-v0", index=3, seed=5, frames=360, round=1, beta=0.0, image_size=SIZE)
    left = action_index(LEFT, FAST)
    never = drive_mixture_episode(MixtureSpec(**base), ConstantDriver(left))
    assert not never.frames["expert_acted"].any() and (never.frames["learner_action"] == left).all()
    assert "takeovers" not in never.attrs
    ep = drive_mixture_episode(MixtureSpec(**base, takeover_s=5.0), ConstantDriver(left))
    f, causes = ep.frames, ep.attrs["takeovers"]
    n = sum(causes.values())
    assert n >= 1 and causes["collision"] + causes["offroad"] >= 1, causes
    acted = f["expert_acted"]
    assert acted.any() and not acted.all()
    starts = np.flatnonzero(np.diff(acted.astype(np.int8), prepend=0) == 1)
    assert 1 <= len(starts) <= n
    for s in starts[:-1]:                      # every finished take-over lasts at least 5 s (60 frames)
        assert acted[s:s + 60].all(), s
    assert (f["learner_action"][~acted] == left).all() and (f["learner_action"][acted] == -1).all()
    assert 0 < ep.attrs["driven_m"] < 360 / 12 * 20
    again = drive_mixture_episode(MixtureSpec(**base, takeover_s=5.0), ConstantDriver(left))
    for k in ("label", "executed_command", "expert_acted", "pose", "image"):
        np.testing.assert_array_equal(f[k], again.frames[k])
    assert again.attrs["takeovers"] == causes


def test_a_round_reports_its_on_policy_takeovers(clean_run):
    doc = json.loads((clean_run / "dagger.json").read_text())
    for row in doc["rounds"][1:]:
        assert set(row["collection_takeovers"]) >= {"collision", "offroad", "stuck"}
        assert row["collection_driven_m"] > 0
        n = sum(row["collection_takeovers"].values())
        assert row["collection_interventions_per_100m"] == pytest.approx(100 * n / row["collection_driven_m"], abs=1e-3)
    assert "collection_takeovers" not in doc["rounds"][0]


# ------------------------------------------------------------------------------ the aggregate
def test_aggregate_respects_max_frames_dropping_the_oldest_round_first(clean_run, round0):
    doc = json.loads((clean_run / "dagger.json").read_text())
    assert [r["round"] for r in doc["rounds"]] == [0, 1, 2] and doc["complete"]
    # 480 expert frames + 240 + 240 under --max-frames 650: round 0 pays for both rounds
    assert [r["aggregate_by_round"] for r in doc["rounds"]] == [{"0": 480}, {"0": 410, "1": 240},
                                                             {"0": 170, "1": 240, "2": 240}]
    assert all(r["aggregate_frames"] <= 650 for r in doc["rounds"])
    ds = open_dataset(clean_run / "data")
    assert len(ds) == 650 and ds.manifest["n_frames"] == 650
    assert np.bincount(ds.column("round")).tolist() == [170, 240, 240]
    assert ds.manifest["rounds"]["0"]["dropped"] == 310
    rnd, acted = ds.column("round"), ds.column("expert_acted")
    assert acted[rnd == 0].all() and (ds.column("learner_action")[rnd == 0] == -1).all()
    assert doc["rounds"][1]["beta"] == 0.5 and doc["rounds"][2]["beta"] == 0.0
    assert not acted[rnd == 2].any() and doc["rounds"][2]["learner_share"] == 1.0
    # what is kept of round 0 is its frames, unchanged, each kept episode a prefix of the original
    src = open_dataset(round0)
    src_ep = {int(e["index"]): e for e in src.episodes}
    fie = ds.column("frame_in_episode")
    kept = ds.episodes[ds.column("round")[ds.episodes["start"]] == 0]
    assert any(e["length"] < src_ep[int(e["index"])]["length"] for e in kept)       # one was trimmed
    for e in kept:
        o = src_ep[int(e["index"])]
        assert e["length"] <= o["length"] and fie[e["start"]] == 0
        rows = np.arange(e["start"], e["start"] + e["length"])
        orig = np.arange(o["start"], o["start"] + e["length"])
        np.testing.assert_array_equal(ds.get(rows, ["image"])["image"], src.get(orig, ["image"])["image"])
        np.testing.assert_array_equal(ds.get(rows, ["label"])["label"], src.get(orig, ["label"])["label"])
    assert len(src) == 480 and "round" not in src.field_info                   # --data left alone
    for r in range(3):
        model, extra = load_checkpoint(clean_run / f"round-{r}")
        assert model.config.name == "sparse"
    t2 = json.loads((clean_run / "round-2" / "train.json").read_text())
    assert t2["settings"]["init_from"] == str((clean_run / "round-1").resolve())
    assert t2["settings"]["dataset_frames"] == 650


def test_resume_after_killed_rounds_continues_at_that_round(round0, clean_run, tmp_path, monkeypatch):
    out = tmp_path / "run"
    cfg = small_cfg()
    real_drive, real_train = collection.drive_mixture_episode, rounds.train
    calls = {"n": 0}

    def dies_in_round_1(spec, *a, **k):        # killed while collecting round 1: one shard done, one half-written
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_drive(spec, *a, **k)

    monkeypatch.setattr(collection, "drive_mixture_episode", dies_in_round_1)
    monkeypatch.setattr(collection, "EPISODES_TOGETHER", 1)      # one episode at a time: killed between shards
    with pytest.raises(KeyboardInterrupt):
        run_dagger(cfg, out, data=round0, **QUIET)
    doc = json.loads((out / "dagger.json").read_text())
    assert [r["round"] for r in doc["rounds"]] == [0]
    assert len(list((out / "data").glob("*.h5"))) > len(open_dataset(out / "data").manifest["shards"])
    row0 = doc["rounds"][0]

    monkeypatch.setattr(collection, "drive_mixture_episode", real_drive)

    def dies_training_round_2(tcfg, data, run_dir, **k):    # killed while training round 2
        if run_dir.name == "round-2":
            k["stop_after_steps"] = 1
        return real_train(tcfg, data, run_dir, **k)

    monkeypatch.setattr(rounds, "train", dies_training_round_2)
    with pytest.raises(DaggerError, match="already holds"):
        run_dagger(cfg, out, data=round0, **QUIET)                   # neither --resume nor --overwrite
    with pytest.raises(KeyboardInterrupt):
        run_dagger(cfg, out, data=round0, resume=True, **QUIET)
    doc = json.loads((out / "dagger.json").read_text())
    assert [r["round"] for r in doc["rounds"]] == [0, 1] and doc["rounds"][0] == row0
    row1 = doc["rounds"][1]

    monkeypatch.setattr(rounds, "train", real_train)
    with pytest.raises(DaggerError, match="--rounds 2 there, 3 here"):
        run_dagger(small_cfg(rounds=3), out, data=round0, resume=True, **QUIET)
    doc = run_dagger(cfg, out, data=round0, resume=True, **QUIET)
    assert [r["round"] for r in doc["rounds"]] == [0, 1, 2] and doc["complete"]
    assert doc["rounds"][0] == row0 and doc["rounds"][1] == row1
    # the redone rounds are what an uninterrupted run makes
    ref = json.loads((clean_run / "dagger.json").read_text())
    for a, b in zip(doc["rounds"], ref["rounds"]):
        for k in ("beta", "frames_collected", "learner_share", "aggregate_by_round", "train_frames"):
            assert a[k] == b[k], k
        assert a["val_loss"] == pytest.approx(b["val_loss"], rel=1e-4)
    got, want = open_dataset(out / "data"), open_dataset(clean_run / "data")
    for k in ("round", "label", "executed_command", "episode", "expert_acted"):
        np.testing.assert_array_equal(got.column(k), want.column(k))
    assert not list((out / "data").glob("*.tmp")) and \
        {p.name for p in (out / "data").glob("*.h5")} == {s["file"] for s in got.manifest["shards"]}
    assert not (out / ".dagger.lock").exists()


def test_round0_checkpoint_is_used_instead_of_training(round0, bc, tmp_path):
    out = tmp_path / "r0"
    doc = run_dagger(small_cfg(rounds=1, frames_per_round=120, max_frames=None), out, data=round0,
                     round0_checkpoint=bc, **QUIET)
    assert doc["rounds"][0]["weights"] == "copied" and doc["round0"]["checkpoint"]["mode"] == "copied"
    assert doc["round0"]["checkpoint"]["source"] == str(bc.resolve())
    assert (out / "round-0" / "model.safetensors").read_bytes() == (bc / "model.safetensors").read_bytes()
    assert doc["rounds"][1]["init_from"] == "round-0" and doc["rounds"][1]["aggregate_frames"] == 600
    with pytest.raises(DaggerError, match="needs --data"):
        run_dagger(small_cfg(), tmp_path / "x", round0_checkpoint=bc, **QUIET)
    assert not (tmp_path / "x").exists()


def test_round0_larger_than_max_frames_is_cut_down_first(round0, bc, tmp_path):
    doc = run_dagger(small_cfg(rounds=1, frames_per_round=120, max_frames=300), tmp_path / "cut", data=round0,
                     round0_checkpoint=bc, **QUIET)
    # 480 expert frames under --max-frames 300: round 0 is cut to 300, then pays for round 1's 120
    assert [r["aggregate_by_round"] for r in doc["rounds"]] == [{"0": 300}, {"0": 180, "1": 120}]
    ds = open_dataset(tmp_path / "cut" / "data")
    assert len(ds) == 300 and ds.manifest["rounds"]["0"]["dropped"] == 300 and ds.manifest["rounds"]["1"]["dropped"] == 0


def test_train_init_from_must_be_the_same_model(round0, bc, tmp_path):
    from ocdrive_agents.training.train import TrainError

    with pytest.raises(TrainError, match="holds a 'sparse' model"):
        train(TrainConfig(model="dense", epochs=1), round0, tmp_path / "d", init_from=bc, **QUIET)
    with pytest.raises(TrainError, match="not a directory"):
        train(TrainConfig(model="sparse", epochs=1), round0, tmp_path / "e", init_from=tmp_path / "nope", **QUIET)


# ------------------------------------------------------------------------------ the command
@pytest.mark.parametrize("args", [["--rounds", "0"], ["--beta", "exponential", "--beta-param", "1.5"],
                                  ["--model", "resnet"], ["--frames-per-round", "500", "--max-frames", "100"],
                                  ["--beta", "linear", "--beta-param", "-1"], ["--retrain", "warm"]])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args):
    out = tmp_path / "out"
    assert main(args + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert not out.exists()


def test_existing_run_is_not_lost_to_a_bad_command(clean_run, capsys):
    before = (clean_run / "dagger.json").read_bytes()
    assert main(["--out", str(clean_run), "--workers", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "--resume" in err[0]
    assert main(["--out", str(clean_run), "--workers", "1", "--resume", "--rounds", "5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: cannot --resume") and "--rounds" in err
    assert (clean_run / "dagger.json").read_bytes() == before


def test_a_run_recorded_with_the_old_command_key_resumes(clean_run, round0, tmp_path, capsys):
    """A run whose dagger.json and aggregate manifest record the shell command line under
    ``command`` (the name before ``command_line``) resumes, names it in a refusal, and is taken
    over under the new name."""
    import shutil

    from ocdrive_agents.dagger.aggregate import Aggregate

    out = tmp_path / "old"
    shutil.copytree(clean_run, out)
    for path in (out / "dagger.json", out / "data" / "manifest.json"):
        doc = json.loads(path.read_text())
        doc["command"] = doc.pop("command_line")
        if "round0_source" in doc:
            doc["round0_source"]["command"] = doc["round0_source"].pop("command_line")
        path.write_text(json.dumps(doc))
    line = json.loads((out / "dagger.json").read_text())["command"]
    assert Aggregate.read(out / "data").source["command_line"] == open_dataset(round0).manifest["command_line"]
    assert main(["--out", str(out), "--workers", "1", "--resume", "--rounds", "5"]) == 1
    assert f"rerun with its settings ({line})" in capsys.readouterr().err
    doc = run_dagger(small_cfg(), out, data=round0, resume=True, **QUIET)
    assert doc["complete"] and doc["command_line"] == line and "command" not in doc
    assert json.loads((out / "dagger.json").read_text())["command_line"] == line


END_TO_END = ["--model", "sparse", "--env", "OCDrive-Highway-v0", "--rounds", "2", "--frames-per-round", "120",
              "--round0-frames", "240", "--episode-s", "10", "--image-size", "48x80", "--epochs", "1",
              "--eval-rollouts", "1", "--eval-minutes", "0.1", "--quiet", "--beta", "exponential"]
"""A whole run of the command: round 0 collected, 2 rounds, each evaluated on the 2 highway circuits."""


@pytest.fixture(scope="module")
def end_to_end(tmp_path_factory):
    """The command's run of :data:`END_TO_END` on this process (``--workers 1``, torch on one
    thread as in the tests: a module fixture starts before ``one_thread``): its folder and output."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("dagger") / "hw"
    stdout, stderr = io.StringIO(), io.StringIO()
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            rc = main([*END_TO_END, "--out", str(out), "--workers", "1"])
    finally:
        torch.set_num_threads(n)
    assert rc == 0, stderr.getvalue()
    return out, stdout.getvalue()


def test_end_to_end_command(end_to_end):
    out, printed = end_to_end
    summary = [line.split(":")[0] for line in printed.splitlines() if line.startswith("round ")]
    assert summary == ["round 0", "round 1", "round 2"]
    doc = json.loads((out / "dagger.json").read_text())
    assert doc["complete"] and [r["round"] for r in doc["rounds"]] == [0, 1, 2]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = EventAccumulator(str(out / "tb")).Reload()
    iv = tb.Scalars("closed_loop/interventions_per_100m/mean")
    assert [e.step for e in iv] == [0, 1, 2]
    assert [e.value for e in iv] == pytest.approx([r["interventions_per_100m"]["mean"] for r in doc["rounds"]])
    assert [e.value for e in tb.Scalars("dagger/beta")] == pytest.approx([1.0, 0.5, 0.25])
    assert [r["beta"] for r in doc["rounds"]] == [1.0, 0.5, 0.25]
    assert doc["round0"]["data"] == "collected" and not (out / "expert-data").exists()
    for r in doc["rounds"]:
        for m in ("interventions_per_100m", "collisions_per_100m", "distance_between_interventions_m"):
            assert r[m]["ci_low"] <= r[m]["mean"] <= r[m]["ci_high"]
        model, _ = load_checkpoint(out / f"round-{r['round']}")
        metrics = json.loads((out / f"round-{r['round']}" / "eval" / "metrics.json").read_text())
        assert metrics["overall"]["n_rollouts"] == 2                           # the highway's 2 held-out places
        assert r["interventions_per_100m"]["mean"] == metrics["overall"]["interventions_per_100m"]["mean"]
    assert doc["rounds"][2]["aggregate_frames"] == 480
    lines = (out / "dagger.csv").read_text().strip().splitlines()
    assert len(lines) == 4 and lines[0].startswith("round,beta,")
    png = (out / "dagger.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    ds = open_dataset(out / "data")
    assert np.bincount(ds.column("round")).tolist() == [240, 120, 120]
    # a finished run resumes to nothing
    assert main([*END_TO_END, "--out", str(out), "--workers", "1", "--resume"]) == 0
    assert json.loads((out / "dagger.json").read_text())["rounds"] == doc["rounds"]


def test_on_ray_the_command_gives_the_local_run(end_to_end, tmp_path):
    """``--backend ray`` (a local Ray instance, 2 tasks in flight) against the run on this process:
    the same files; the same aggregate (every array), weights of every round and resume states,
    byte for byte; the same dagger.json, manifests, evaluations and training logs but for timings,
    paths and the command line (:func:`experiments.same_results.differences`)."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'ocdrive[ray]')")
    from experiments.same_results import differences

    local, _ = end_to_end
    try:
        assert main([*END_TO_END, "--out", str(tmp_path / "ray"), "--workers", "2", "--backend", "ray"]) == 0
    finally:
        ray.shutdown()
    assert differences(local, tmp_path / "ray") == []


def test_a_dataset_of_an_older_version_is_refused_in_one_line(round0, tmp_path):
    """Shards without the columns this version records (the route command, the reward) open,
    but cannot share an aggregate with new rounds: refused before anything is written."""
    import shutil

    import h5py

    old = tmp_path / "old"
    shutil.copytree(round0, old)
    for shard in sorted(old.glob("shard-*.h5")):
        with h5py.File(shard, "a") as f:
            del f["frames"]["command"], f["frames"]["reward"]
    assert not open_dataset(old).has_commands
    with pytest.raises(DaggerError, match="older version") as exc:
        run_dagger(small_cfg(), tmp_path / "run", data=old, **QUIET)
    assert "\n" not in str(exc.value) and not (tmp_path / "run").exists()
