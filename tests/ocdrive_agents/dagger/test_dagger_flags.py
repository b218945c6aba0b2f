"""DAgger's settings are defined once, as :class:`DaggerConfig`'s fields: each flag, its help,
type and default come from its field (``cli.flag``), and the command line a run records
(``DaggerConfig.command_line``) parses back to the same config."""

from __future__ import annotations

import argparse
import dataclasses
import shlex

import pytest

from ocdrive_agents import cli
from ocdrive_agents.dagger.cli import _config, build_parser
from ocdrive_agents.dagger.config import CONFIG_FLAGS, FLAGS, DaggerConfig, default_workers


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    return build_parser()


def test_every_field_has_exactly_one_flag_and_every_setting_is_in_the_command_line(parser):
    flags = cli.flags_of(DaggerConfig)
    assert list(flags) == [f.name for f in dataclasses.fields(DaggerConfig)]
    dests = [a.dest for a in parser._actions]
    actions = {a.dest: a for a in parser._actions}
    for name, spec in flags.items():
        assert dests.count(name) == 1 and tuple(actions[name].option_strings) == spec.names
        assert actions[name].help == spec.help_text() and spec.help
    assert CONFIG_FLAGS == {name: spec.option for name, spec in flags.items() if name != "workers"}
    assert set(CONFIG_FLAGS) <= set(FLAGS)


def test_the_parser_defaults_are_the_dataclass_defaults(parser):
    args = parser.parse_args(["--out", "o"])
    assert _config(args) == DaggerConfig()
    assert args.workers == default_workers()
    for name, spec in cli.flags_of(DaggerConfig).items():
        assert getattr(args, name) == spec.default, name


@pytest.mark.parametrize("argv", [
    [],
    ["--model", "dense", "--env", "OCDrive-Highway-v0", "--rounds", "2", "--frames-per-round", "500", "--beta",
     "exponential", "--beta-param", "0.3", "--max-frames", "9000", "--seed", "5", "--boxes", "noisy", "--retrain",
     "scratch", "--epochs", "2", "--round-epochs", "2", "--round0-frames", "100", "--episode-s", "30",
     "--image-size", "64x96", "--eval-rollouts", "0", "--eval-minutes", "1.5", "--takeover-s", "0",
     "--eval-locations", "10001,10002", "--recipe", "drive"],
])
def test_the_recorded_command_line_parses_back_to_the_same_config(parser, argv):
    cfg = _config(parser.parse_args(["--out", "o", *argv]))
    line = cfg.command_line("o", ["d1", "d2"])
    again = parser.parse_args(shlex.split(line)[3:])
    assert _config(again) == cfg and again.data == [type(again.data[0])("d1"), type(again.data[0])("d2")]


def test_the_help_names_every_flag_and_its_text(parser):
    text = "".join(parser.format_help().split())   # (argparse wraps at spaces and hyphens)
    for spec in cli.flags_of(DaggerConfig).values():
        assert spec.option in text and "".join(spec.help_text().split()) in text
