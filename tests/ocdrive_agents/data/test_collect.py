"""`python -m ocdrive_agents.collect` end to end on tiny jobs: counts, determinism across worker
counts, resume after damage or a kill, refusing to overwrite, bad input."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ocdrive_agents.data.collect import episode_seed, main
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.data.shards import shard_name

TINY = ["--frames", "290", "--episode-s", "5", "--image-size", "48x80", "--seed", "3"]   # 5 episodes, last 50 frames
REPO = Path(__file__).resolve().parents[3]


def run(args, capsys=None):
    code = main([str(a) for a in args])
    if capsys is not None:
        out, err = capsys.readouterr()
        return code, out, err
    return code


def snapshot(directory):
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(directory.iterdir())}


def all_data(directory):
    ds = open_dataset(directory)
    return ds, ds.get(np.arange(len(ds)))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "tiny"
    assert main(TINY + ["--out", str(out), "--workers", "2"]) == 0
    return out


def test_tiny_job_has_exactly_the_frames_asked_for(tiny):
    ds, data = all_data(tiny)
    m = ds.manifest
    assert len(ds) == 290 and m["n_frames"] == 290 and m["n_episodes"] == 5 and m["complete"] is True
    assert m["env_id"] == "OCDrive-Urban-v0" and m["image_size"] == [48, 80] and m["seed"] == 3
    assert m["noise"]["every_s"] == 30.0 and m["n_workers"] == 2 and m["package_version"]
    assert {"expert", "driver", "shards", "schema_version"} <= set(m)
    assert sum(s["frames"] for s in m["shards"]) == 290
    assert sorted(p.name for p in tiny.iterdir()) == ["manifest.json"] + [s["file"] for s in m["shards"]]
    assert list(ds.episodes["length"]) == [60, 60, 60, 60, 50]
    assert list(ds.episodes["seed"]) == [episode_seed(3, i) for i in range(5)]
    assert len(set(ds.episodes["seed"])) == 5
    assert all(str(loc).startswith("urban/train-") for loc in ds.episodes["location"])
    np.testing.assert_array_equal(data["episode"], np.repeat(np.arange(5), [60, 60, 60, 60, 50]))
    assert data["image"].shape == (290, 48, 80, 3) and data["image"].std() > 5


def test_same_seed_same_data_with_one_or_two_workers(tiny, tmp_path):
    out = tmp_path / "one"
    assert run(TINY + ["--out", out, "--workers", 1]) == 0
    _, a = all_data(tiny)
    _, b = all_data(out)
    assert set(a) == set(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_resume_recollects_lost_and_truncated_shards_and_drops_stray_tmp(tiny, tmp_path, capsys):
    out = tmp_path / "resume"
    shutil.copytree(tiny, out)
    m = json.loads((out / "manifest.json").read_text())
    lost = m["shards"][2]["file"]
    (out / lost).unlink()
    (out / shard_name(3)).rename(out / (shard_name(3) + ".tmp"))     # cut off mid-write
    truncated = out / shard_name(4)
    truncated.write_bytes(truncated.read_bytes()[:-100])
    (out / "manifest.json").write_text(json.dumps({**m, "complete": False}))
    kept = (out / shard_name(0)).stat().st_mtime_ns
    code, _, err = run(TINY + ["--out", out, "--workers", 2, "--resume"], capsys)
    assert code == 0, err
    assert "shard-00004.h5 is truncated or corrupt" in err
    assert "2 of 5 shards complete, 3 to collect" in err
    assert (out / shard_name(0)).stat().st_mtime_ns == kept           # complete shards are kept
    assert not list(out.glob("*.tmp"))
    _, a = all_data(tiny)
    ds, b = all_data(out)
    assert len(ds) == 290 and ds.manifest["complete"]
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_resume_with_other_settings_is_refused_and_changes_nothing(tiny, tmp_path, capsys):
    out = tmp_path / "other"
    shutil.copytree(tiny, out)
    before = snapshot(out)
    code, _, err = run(["--frames", 600, "--episode-s", 5, "--image-size", "48x80", "--seed", 3,
                        "--out", out, "--resume"], capsys)
    assert code == 1
    assert err.count("\n") == 1 and "--frames 290 there, 600 here" in err
    assert snapshot(out) == before


def test_a_manifest_written_before_command_line_resumes(tiny, tmp_path, capsys):
    """A manifest that records its shell command line under ``command`` (the name before
    ``command_line``) resumes, names that command line in a refusal and in its resume hint, and is
    rewritten with ``command_line``."""
    from ocdrive_agents.data.manifest import resume_hint

    out = tmp_path / "old"
    shutil.copytree(tiny, out)
    m = json.loads((out / "manifest.json").read_text())
    line = m.pop("command_line")
    (out / "manifest.json").write_text(json.dumps({**m, "command": line}))
    assert resume_hint({**m, "command": line}, tiny) == f"{line} --resume"        # the hint of the original
    code, _, err = run(["--frames", 600, "--episode-s", 5, "--image-size", "48x80", "--seed", 3,
                        "--out", out, "--resume"], capsys)
    assert code == 1 and f"rerun with its settings ({line})" in err
    code, _, err = run(TINY + ["--out", out, "--workers", 2, "--resume"], capsys)
    assert code == 0, err
    again = json.loads((out / "manifest.json").read_text())
    assert again["command_line"] == line.replace(str(tiny), str(out)) and "command" not in again and again["complete"]


def test_killed_collection_resumes_to_the_right_frame_count(tmp_path, capsys):
    out = tmp_path / "killed"
    args = ["--frames", "360", "--episode-s", "3", "--image-size", "48x80", "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "ocdrive_agents.collect", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / shard_name(0)).exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the job finished before it could be interrupted"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert err.strip().splitlines()[-1].startswith("interrupted:") and "--resume" in err
    assert json.loads((out / "manifest.json").read_text())["complete"] is False
    assert (out / shard_name(0)).exists() and len(list(out.glob("shard-*.h5"))) < 10
    code, _, err = run(args + ["--resume"], capsys)
    assert code == 0, err
    ds = open_dataset(out)
    assert len(ds) == 360 and len(ds.episodes) == 10 and not list(out.glob("*.tmp"))


def test_existing_out_is_refused_without_resume_or_overwrite(tiny, tmp_path, capsys):
    out = tmp_path / "exists"
    shutil.copytree(tiny, out)
    before = snapshot(out)
    code, _, err = run(TINY + ["--out", out], capsys)
    assert code != 0 and err.count("\n") == 1 and err.startswith("error: ") and "--overwrite" in err
    assert snapshot(out) == before
    other = tmp_path / "notes"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    for extra in ([], ["--overwrite"]):
        code, _, err = run(TINY + ["--out", other, *extra], capsys)
        assert code != 0 and err.count("\n") == 1
        assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def test_overwrite_replaces_the_dataset(tiny, tmp_path, capsys):
    out = tmp_path / "over"
    shutil.copytree(tiny, out)
    code, _, err = run(["--frames", 30, "--episode-s", 2, "--image-size", "48x80", "--out", out,
                        "--overwrite"], capsys)
    assert code == 0, err
    ds = open_dataset(out)
    assert len(ds) == 30 and list(ds.episodes["length"]) == [24, 6]
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", shard_name(0), shard_name(1)]


@pytest.mark.parametrize("bad", [["--frames", "0"], ["--frames", "-5"], ["--frames", "10", "--image-size", "96"],
                                 ["--frames", "10", "--image-size", "4x4"], ["--frames", "10", "--env", "CarRacing-v3"],
                                 ["--frames", "10", "--noise-every", "1"], ["--frames", "10", "--workers", "0"],
                                 ["--frames", "10", "--resume", "--overwrite"]])
def test_bad_arguments_exit_2_with_one_line_and_write_nothing(bad, tmp_path, capsys):
    out = tmp_path / "never"
    code, stdout, err = run(bad + ["--out", out], capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and stdout == ""
    assert not out.exists()


def test_help_names_units_and_defaults(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0
    text = " ".join(out.split())
    for piece in ("--frames", "--workers", "--noise-every", "seconds", "--episode-s", "--image-size", "HxW",
                  "96x160", "--resume", "--overwrite", "default: 30 s", "default: 60 s", "expert-pid", "pixels"):
        assert piece in text, piece


def test_module_runs_as_a_script():
    res = subprocess.run([sys.executable, "-m", "ocdrive_agents.collect", "--frames", "0", "--out", os.devnull],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith("error: argument --frames") and "Traceback" not in res.stderr


def test_test_locations_collect_held_out_towns_in_turn(tmp_path):
    from ocdrive_agents.data.collect import Settings, collect
    from ocdrive_agents.data.dataset import open_dataset

    collect(Settings(env_id="OCDrive-Urban-v0", frames=96, seed=1, episode_s=1.0, image_size=(32, 48),
                     locations="test"), tmp_path / "t", n_workers=1, quiet=True)
    ds = open_dataset(tmp_path / "t")
    assert list(ds.episodes["location"]) == [f"urban/test-{k % 6}" for k in range(8)]
    assert ds.manifest["locations"] == "test"


@pytest.mark.parametrize("locations", ["train", "test"])
def test_the_manifests_command_line_rebuilds_the_same_settings(locations, tmp_path):
    """The resume hint is the command line of the dataset: parsed again, it gives the same settings
    (held-out collections included: their --locations used to be dropped)."""
    import shlex

    from ocdrive_agents.data.collect import Settings, build_parser
    from ocdrive_agents.data.noise import NoiseConfig

    settings = Settings(env_id="OCDrive-Highway-v0", frames=123, seed=9, episode_s=7.5, image_size=(48, 80),
                        driver="expert-pid", noise=NoiseConfig(every_s=12.0), locations=locations)
    argv = shlex.split(settings.command_line(tmp_path / "a dir"))
    with pytest.warns(DeprecationWarning, match="command_line"):
        assert settings.command(tmp_path / "a dir") == shlex.join(argv)
    assert argv[:3] == ["python", "-m", "ocdrive_agents.collect"]
    args = build_parser().parse_args(argv[3:])
    again = Settings(env_id=args.env, frames=args.frames, seed=args.seed, episode_s=args.episode_s,
                     image_size=args.image_size, driver=args.driver, noise=NoiseConfig(every_s=args.noise_every),
                     locations=args.locations)
    assert again == settings and args.out == tmp_path / "a dir"


def test_requests_beyond_the_documented_maximum_are_refused_before_anything_is_written(tmp_path, capsys):
    from ocdrive_agents.data.collect import MAX_FRAMES

    out = tmp_path / "big"
    code, _, err = run(["--frames", MAX_FRAMES + 1, "--out", out], capsys)
    assert code == 2 and err.count("\n") == 1 and "out of range" in err
    assert not out.exists()


def test_collection_and_dagger_rounds_cut_and_group_episodes_by_one_rule():
    """collect.plan_shards and dagger's plan_round both use ocdrive_agents.data.plan: the same
    episode lengths and the same shards for the same frames and episode length."""
    from ocdrive_agents.dagger import DaggerConfig, plan_round
    from ocdrive_agents.data.collect import Settings, plan_shards

    want = {(290, 5.0): [[60], [60], [60], [60], [50]], (7, 1.0): [[7]],
            (20000, 60.0): [[720, 720]] * 13 + [[720, 560]]}        # 28 episodes: 2 a shard, for 16+ shards
    for (frames, episode_s), groups in want.items():
        shards = plan_shards(Settings(env_id="OCDrive-Urban-v0", frames=frames, episode_s=episode_s))
        rounds = plan_round(DaggerConfig(frames_per_round=frames, episode_s=episode_s, workers=1), 1, first_episode=0)
        assert [[e.frames for e in p.episodes] for p in shards] == groups
        assert [[s.frames for s in g] for g in rounds] == groups
