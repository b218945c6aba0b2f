"""The training settings are defined once, as :class:`TrainConfig`'s fields: each setting's flag,
help, type and default come from its field (``cli.flag``), and a command line rebuilt from a
config (``cli.command_line``) parses back to the same config."""

from __future__ import annotations

import argparse
import dataclasses
import shlex

import pytest

from ocdrive_agents import cli
from ocdrive_agents.training.config import LEVERS, RECIPES, TrainConfig, config_of, levers_of
from ocdrive_agents.training.train import build_parser

PROG = "ocdrive_agents.train"
RUN = ["--data", "d", "--out", "o"]
NO_FLAG = {"target", "bins"}          # set in code (the offline study's future target), not from the command line


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    return build_parser()


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions}


def test_every_setting_has_exactly_one_flag_made_from_its_field(parser):
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    assert all(cli.FLAG in f.metadata for f in fields.values()), "every field says whether it is a flag"
    flags = cli.flags_of(TrainConfig)
    assert set(fields) - set(flags) == NO_FLAG
    actions = _actions(parser)
    for name, spec in flags.items():
        assert [a.dest for a in parser._actions].count(name) == 1
        assert set(spec.names) <= set(actions[name].option_strings)      # (and --no-X of a boolean flag)
        assert actions[name].help == spec.help_text() and spec.help
    options = [o for a in parser._actions for o in a.option_strings]
    assert len(options) == len(set(options))
    assert set(LEVERS) == {name for name in flags if flags[name].lever} and set(LEVERS) >= set().union(*RECIPES.values())


def test_the_parser_defaults_are_the_dataclass_defaults_or_none_for_levers(parser):
    args = parser.parse_args(["--model", "dense", *RUN])
    default = TrainConfig()
    for name, spec in cli.flags_of(TrainConfig).items():
        want = None if spec.lever else getattr(default, name)
        assert _actions(parser)[name].default == (None if name == "model" else want), name
        if name != "model":
            assert getattr(args, name) == want, name
    assert config_of(args) == dataclasses.replace(default, model="dense")
    assert levers_of(args) == {}


@pytest.mark.parametrize("argv", [
    [],
    ["--recipe", "drive", "--boxes", "noisy", "--epochs", "7", "--lr", "0.0003", "--batch-size", "32", "--k", "3",
     "--data-fraction", "0.5", "--val-fraction", "0", "--keep-flagged", "--seed", "4", "--split-seed", "seed"],
    ["--command-mode", "input", "--no-use-speed", "--speed-loss", "0.25", "--lateral", "hybrid", "--corner-accel", "2.5",
     "--layout", "2x4", "--wait-weight", "0.2", "--turn-weight", "3", "--keyframe-repeat", "4",
     "--backbone-init", "pretrained", "--weight-decay", "0"],
])
def test_a_parsed_command_line_round_trips_through_command_line(parser, argv):
    cfg = config_of(parser.parse_args(["--model", "sparse", *RUN, *argv]))
    line = cli.command_line(PROG, cfg, extra={"--data": ["d"], "--out": "o"})
    assert line.startswith(f"python -m {PROG} --model sparse ")
    again = shlex.split(line)[3:]
    assert config_of(parser.parse_args(again)) == cfg
    if cfg.split_seed is None:
        assert "--split-seed seed" in line


def test_the_help_names_every_flag_and_its_text(parser):
    text = "".join(parser.format_help().split())   # (argparse wraps at spaces and hyphens)
    for spec in cli.flags_of(TrainConfig).values():
        for option in spec.names:
            assert option in text
        assert "".join(spec.help_text().split()) in text


def test_a_flag_needs_option_strings():
    with pytest.raises(ValueError, match="option strings"):
        cli.flag("lr", help="a learning rate")
