"""-q / -v on the commands: the plan and progress go through logging to stderr, the results to
stdout; -q leaves only warnings, -v adds the details; a library call says nothing."""

from __future__ import annotations

import logging

import pytest

from ocdrive_agents import console
from ocdrive_agents.data.collect import collect, Settings, main as collect_main
from ocdrive_agents.evaluation.rollout import main as rollout_main

TINY = ["--frames", "48", "--episode-s", "2", "--workers", "1", "--image-size", "32x48", "--noise-every", "0"]


@pytest.fixture(autouse=True)
def _reset_logging():
    yield
    logging.getLogger(console.LOGGER).handlers.clear()
    logging.getLogger(console.LOGGER).addHandler(logging.NullHandler())


def test_collect_levels(tmp_path, capsys):
    assert collect_main([*TINY, "--out", str(tmp_path / "a")]) == 0
    out, err = capsys.readouterr()
    assert "collect: 48 frames" in err and "wrote 48 frames" in out and "shard 0 complete" not in err
    assert collect_main([*TINY, "--out", str(tmp_path / "b"), "-q"]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "wrote 48 frames" in out
    assert collect_main([*TINY, "--out", str(tmp_path / "c"), "-v"]) == 0
    out, err = capsys.readouterr()
    assert "collect: 48 frames" in err and "shard 0 complete (1 of 2)" in err
    rc = collect_main([*TINY, "--out", str(tmp_path / "d"), "-q", "-v"])
    assert rc == 2 and "not allowed with" in capsys.readouterr().err


def test_rollout_levels(tmp_path, capsys):
    args = ["--expert-pid", "--locations", "urban/test-4", "--rollouts", "1", "--minutes", "0.05", "--no-report"]
    assert rollout_main([*args, "--out", str(tmp_path / "e"), "-v"]) == 0
    out, err = capsys.readouterr()
    assert "plan: 1 location(s)" in err and "urban_test-4_r0.json:" in err and "metrics in" in out
    assert rollout_main([*args, "--out", str(tmp_path / "f"), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "metrics in" in out


def test_a_library_call_says_nothing(tmp_path, capsys):
    logging.getLogger(console.LOGGER).handlers.clear()
    logging.getLogger(console.LOGGER).addHandler(logging.NullHandler())
    collect(Settings(env_id="OCDrive-Urban-v0", frames=24, seed=0, episode_s=2.0, image_size=(32, 48)),
            tmp_path / "g", n_workers=1, quiet=True)
    assert capsys.readouterr().err == ""
