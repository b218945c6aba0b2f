"""The collection's settings are defined once, as the fields of :class:`Settings` and of its
:class:`NoiseConfig`: each setting's flag, help, type and default come from its field
(``cli.flag``), the parser and the settings of parsed arguments are made from them, and the
command line a manifest records parses back to the same settings."""

from __future__ import annotations

import argparse
import dataclasses
import shlex

import pytest

from ocdrive_agents import cli
from ocdrive_agents.data.collect import FLAGS, Settings, build_parser, settings_of
from ocdrive_agents.data.noise import NoiseConfig

RUN = ["--frames", "100", "--out", "o"]
NO_FLAG = {"noise", "expert"}       # the noise is set by NoiseConfig's own flags, the expert by none
NOISE_FLAGS = {"every_s": "--noise-every", "throttle": "--noise-throttle", "share": "--noise-share"}


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    return build_parser()


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.dest: a for a in parser._actions}


def _specs() -> list[cli.Flag]:
    return [*cli.flags_of(Settings).values(), *cli.flags_of(NoiseConfig).values()]


def test_every_setting_has_exactly_one_flag_made_from_its_field(parser):
    fields = dataclasses.fields(Settings)
    assert all(cli.FLAG in f.metadata for f in fields), "every field says whether it is a flag"
    assert {f.name for f in fields} - set(cli.flags_of(Settings)) == NO_FLAG
    assert {name: spec.option for name, spec in cli.flags_of(NoiseConfig).items()} == NOISE_FLAGS
    assert FLAGS == cli.flag_names(Settings)
    actions = _actions(parser)
    dests = [a.dest for a in parser._actions]
    for spec in _specs():
        assert dests.count(spec.dest) == 1 and tuple(actions[spec.dest].option_strings) == spec.names
        assert actions[spec.dest].help == spec.help_text() and spec.help
    options = [o for a in parser._actions for o in a.option_strings]
    assert len(options) == len(set(options))


def test_the_parser_defaults_are_the_dataclass_defaults(parser):
    args = parser.parse_args(RUN)
    assert settings_of(args) == Settings(env_id="OCDrive-Urban-v0", frames=100)
    assert settings_of(args).noise == NoiseConfig()
    for spec in _specs():
        if spec.name != "frames":                       # required
            assert _actions(parser)[spec.dest].default == spec.default == getattr(args, spec.dest), spec.name
    assert cli.flags_of(Settings)["env_id"].default == "OCDrive-Urban-v0"     # the flag's (the field has none)


@pytest.mark.parametrize("argv", [
    [],
    ["--env", "OCDrive-Highway-v0", "--seed", "9", "--episode-s", "7.5", "--image-size", "48x80", "--driver",
     "expert-pid", "--locations", "test", "--noise-every", "12"],
    ["--noise-every", "0", "--noise-throttle", "--noise-share", "0.25"],
])
def test_the_recorded_command_line_parses_back_to_the_same_settings(parser, argv):
    settings = settings_of(parser.parse_args([*RUN, *argv]))
    again = settings_of(parser.parse_args(shlex.split(settings.command_line("o"))[3:]))
    assert again == settings and again.digest() == settings.digest()


def test_the_help_names_every_flag_and_its_text(parser):
    text = "".join(parser.format_help().split())   # (argparse wraps at spaces and hyphens)
    for spec in _specs():
        assert spec.option in text and "".join(spec.help_text().split()) in text


def test_a_bad_value_of_a_setting_is_refused_as_before(parser, capsys):
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([*RUN, "--noise-every", "1"])
    assert exc.value.code == cli.EXIT_USAGE
    assert capsys.readouterr().err == ("error: argument --noise-every: '1' is out of range; give 0 or seconds in "
                                       "[1.25, 3600] (see --help)\n")
