"""What every ``python -m ocdrive_agents.<command>`` shares: argument types, range validators,
one-line errors with fixed exit codes, Ctrl-C / SIGTERM handling, and command lines rebuilt from
a config dataclass.

Exit codes: 0 done, 1 an error while running (bad data, a missing checkpoint, an unwritable
folder), 2 a usage error (bad flags or values; nothing was written), 130 interrupted (what was
finished is kept; the message says how to go on).

A command is ``main(argv) -> int`` built as::

    def main(argv=None):
        return run_main(build_parser(), argv, run, interrupted=hint)

where ``run(args) -> int`` does the work and raises :class:`UsageError` for a bad combination of
flags, any other :class:`~ocdrive_env.errors.OCDriveError` for a failure while running.

A setting is defined once, as a field of its config dataclass whose metadata is its flag
(:func:`flag`: the option strings, the help text and argparse's type, choices, action and
metavar); :func:`add_flag` makes the parser's argument from it, :func:`flags_of` lists a config's
flags, :func:`settings_of` reads the parsed values back into the config's keywords, and
:func:`command_line` writes a config back as the command line that gives it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
import re
import shlex
import signal
import sys
from typing import Any, Callable, Mapping

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import IMAGE_SIDE_PX, IMAGE_SIZE

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

SEED_MAX = 2 ** 32 - 1
"""Seeds are whole numbers in ``[0, SEED_MAX]`` (what numpy's ``SeedSequence`` takes as one word)."""


class UsageError(OCDriveError):
    """A bad flag value or combination: reported in one line with exit code 2, nothing written."""


class Parser(argparse.ArgumentParser):
    """``argparse`` whose usage errors are one line (exit 2) instead of the usage block."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"error: {message} (see --help)\n")


# ------------------------------------------------------------------------------ validators
def check_whole(name: str, value: Any, low: int, high: int, error: type[Exception] = OCDriveError) -> int:
    """``value`` as an ``int`` if it is a whole number (not a bool) in ``[low, high]``, else ``error``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise error(f"{name}={value!r} must be a whole number in [{low}, {high}]")
    v = int(value)
    if not low <= v <= high:
        raise error(f"{name}={value!r} must be a whole number in [{low}, {high}]")
    return v


def check_number(name: str, value: Any, low: float, high: float, *, low_open: bool = False,
                 error: type[Exception] = OCDriveError) -> float:
    """``value`` as a ``float`` if it is a finite number (not a bool) in the range, else ``error``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise error(f"{name}={value!r} is out of range; give a number in {bracket}{low:g}, {high:g}]")
    return float(value)


def check_image_size(name: str, value: Any, error: type[Exception] = OCDriveError) -> tuple[int, int]:
    """``(height, width)`` as ints, each side within :data:`~ocdrive_env.spec.IMAGE_SIDE_PX`."""
    lo, hi = IMAGE_SIDE_PX
    try:
        size = tuple(value)
    except TypeError:
        size = ()
    if len(size) != 2 or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and lo <= v <= hi
                                 for v in size):
        raise error(f"{name}={value!r} must be (height, width) in whole pixels, each {lo}..{hi}")
    return int(size[0]), int(size[1])


# ------------------------------------------------------------------------------ argument types
def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    v = _whole(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive whole number")
    return v


def nonneg_int(text: str) -> int:
    """A whole number >= 0."""
    v = _whole(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a non-negative whole number")
    return v


def bounded_int(low: int, high: int) -> Callable[[str], int]:
    """A whole number in ``[low, high]`` (a documented maximum keeps requests bounded)."""
    def parse(text: str) -> int:
        v = _whole(text)
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"{text!r} is out of range; give a whole number in [{low}, {high}]")
        return v
    return parse


def seed(text: str) -> int:
    """A seed: a whole number in ``[0, 2**32 - 1]``."""
    v = _whole(text)
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text!r} is not a valid seed; give a whole number in [0, {SEED_MAX}]")
    return v


def number(low: float, high: float, unit: str = "a number", *, low_open: bool = False,
           allow_zero: bool = False) -> Callable[[str], float]:
    """A finite number in ``[low, high]`` (``(low, high]`` with ``low_open``; 0 also with ``allow_zero``)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {unit}") from None
        inside = (v > low if low_open else v >= low) and v <= high
        if not (math.isfinite(v) and (inside or (allow_zero and v == 0))):
            zero = "0 or " if allow_zero else ""
            bracket = "(" if low_open else "["
            raise argparse.ArgumentTypeError(f"{text!r} is out of range; give {zero}{unit} in "
                                             f"{bracket}{low:g}, {high:g}]")
        return v
    return parse


def seconds(low: float, high: float, allow_zero: bool = False) -> Callable[[str], float]:
    """Seconds in ``[low, high]`` (or 0 with ``allow_zero``)."""
    return number(low, high, "seconds", allow_zero=allow_zero)


def fraction(text: str) -> float:
    """A fraction in ``(0, 1]``."""
    return number(0.0, 1.0, "a fraction", low_open=True)(text)


def fractions(text: str) -> tuple[float, ...]:
    """A comma-separated list of fractions in ``(0, 1]``, e.g. ``0.05,0.1,1``."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"{text!r} holds no fractions; give e.g. 0.05,0.1,0.25,0.5,1")
    return tuple(fraction(t) for t in items)


def image_size(text: str) -> tuple[int, int]:
    """``HxW`` in pixels, e.g. ``96x160``; each side within the env's accepted range (:func:`check_image_size`)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r} is not HxW, e.g. {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}")
    lo, hi = IMAGE_SIDE_PX
    try:
        return check_image_size("--image-size", (int(m.group(1)), int(m.group(2))), argparse.ArgumentTypeError)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{text!r} is out of range; each side must be {lo}..{hi} pixels") from None


# ------------------------------------------------------------------------------ running a command
class _Terminate:
    """The SIGTERM handler of :func:`run_main`: while armed, a SIGTERM is a Ctrl-C (a
    ``KeyboardInterrupt`` at the point the command had reached). It disarms itself on the first
    one, and :func:`run_main` disarms it once the command has returned or failed, so a SIGTERM that
    arrives while the outcome is being reported (torchrun sends one to every rank once one has
    died) cannot raise a second exception out of the report."""

    def __init__(self) -> None:
        self.armed = True

    def __call__(self, signum, frame) -> None:
        if self.armed:
            self.armed = False
            raise KeyboardInterrupt


def moved(old: str, new: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` for a command module whose code lives in module ``new``: ``old.NAME``
    still gives ``new.NAME`` (the old import path, deprecated) with a :class:`DeprecationWarning`."""

    def __getattr__(name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        import importlib
        import warnings

        value = getattr(importlib.import_module(new), name)
        warnings.warn(f"{old}.{name} is deprecated: import it from {new}", DeprecationWarning, stacklevel=2)
        return value

    return __getattr__


def relocated(old: str, homes: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for names that module ``old`` once re-exported: ``old.NAME`` gives
    ``NAME`` from its home module ``homes[NAME]`` with a :class:`DeprecationWarning` (import it
    from there)."""

    def __getattr__(name: str) -> Any:
        if name not in homes:
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        import importlib
        import warnings

        warnings.warn(f"{old}.{name} is deprecated: import it from {homes[name]}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(homes[name]), name)

    return __getattr__


def run_main(parser: argparse.ArgumentParser, argv: list[str] | None, run: Callable[[argparse.Namespace], int | None],
             interrupted: Callable[[argparse.Namespace], str] | None = None) -> int:
    """Parse ``argv`` and call ``run(args)``, turning every expected failure into one line on
    stderr and an exit code (see the module docstring). SIGTERM is handled like Ctrl-C;
    ``interrupted(args)`` says what was kept and how to go on."""
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:            # --help (0) or a usage error (2, already printed)
        return int(exc.code or 0)
    from ocdrive_agents import console

    console.configure(args)              # -q / -v (see ocdrive_agents.console)
    terminate = _Terminate()
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        try:
            return int(run(args) or 0)
        finally:
            terminate.armed = False      # the outcome is decided; a later SIGTERM only lets it be reported
    except KeyboardInterrupt:
        print(interrupted(args) if interrupted else "interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except UsageError as exc:
        print(f"error: {exc} (see --help)", file=sys.stderr)
        return EXIT_USAGE
    except OCDriveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:               # an unwritable or vanished folder, a full disk
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"error: {exc.strerror or exc}{where}; check the path and its permissions", file=sys.stderr)
        return EXIT_ERROR
    finally:
        signal.signal(signal.SIGTERM, previous)


# ------------------------------------------------------------------------------ command lines
def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return f"{value[0]}x{value[1]}"          # an image size
    if isinstance(value, list):
        return " ".join(shlex.quote(str(v)) for v in value)     # a flag of several values
    return shlex.quote(str(value))


COMMAND_LINE_KEY = "command_line"
"""The key of the shell command line that a manifest or run record holds (what made it, and how to
make it again). Records written before it was named so hold it under ``command`` (read by
:func:`recorded_command_line`); ``command`` elsewhere is the route command."""
OLD_COMMAND_LINE_KEY = "command"


def recorded_command_line(record: Mapping[str, Any] | None) -> str | None:
    """The shell command line ``record`` (a manifest or run record) holds: its
    :data:`COMMAND_LINE_KEY`, or for a record written before that name its ``command``; None where
    it holds none."""
    if not isinstance(record, Mapping):
        return None
    for key in (COMMAND_LINE_KEY, OLD_COMMAND_LINE_KEY):
        if isinstance(record.get(key), str):
            return record[key]
    return None


def with_command_line_key(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` with a command line recorded under the old ``command`` key moved to
    :data:`COMMAND_LINE_KEY` (for a record that is taken over and written again)."""
    out = dict(record)
    if COMMAND_LINE_KEY not in out and isinstance(out.get(OLD_COMMAND_LINE_KEY), str):
        out[COMMAND_LINE_KEY] = out.pop(OLD_COMMAND_LINE_KEY)
    return out


def command_line(prog: str, config: Any, flags: Mapping[str, str] | None = None,
                 extra: Mapping[str, Any] | None = None) -> str:
    """``python -m <prog>`` with one flag per field of the dataclass ``config`` named in ``flags``
    (field name -> flag; fields left out of ``flags`` are not flags; None: the flags of the
    fields' metadata, :func:`flag_names`), then ``extra`` flags. Fields that are None are left
    out, but for a field whose :class:`Flag` names the value that gives None (``none``). Every
    flag in ``flags`` must be a field of ``config``."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    if flags is None:
        flags = flag_names(config)
    unknown = sorted(set(flags) - set(fields))
    if unknown:
        raise ValueError(f"flags for fields {unknown} that {type(config).__name__} does not have")
    parts = [f"python -m {prog}"]
    for name, flag in flags.items():
        value = getattr(config, name)
        if value is None:
            spec = fields[name].metadata.get(FLAG)
            value = None if spec is None else spec.none
        if value is None or value is False:
            continue
        parts.append(flag if value is True else f"{flag} {_format(value)}")
    for flag, value in (extra or {}).items():
        if value is None or value is False:
            continue
        parts.append(flag if value is True else f"{flag} {_format(value)}")
    return " ".join(parts)



# ------------------------------------------------------------------------------ settings and their flags
FLAG = "flag"
"""The key of a dataclass field's metadata that holds its :class:`Flag`."""


@dataclasses.dataclass(frozen=True)
class Flag:
    """The command-line flag of a config dataclass's field (made by :func:`flag`, read by
    :func:`flags_of`): one definition for the setting, its flag and its help.

    ``names``: the option strings (the first is the flag; the others old names it still answers
    to), none for a field that no flag sets. ``help``: what the setting does (the one text: the
    field's doc and the flag's help); the help shows ``(default: ...)`` after it, the field's
    default or ``shown_default`` (``""``: none, the help says it). ``lever``: the flag's default is None (not given), so that a
    value from elsewhere (a training recipe) applies unless the flag is given; its help shows a
    default only with ``shown_default``. ``none``: the flag's value that gives None (e.g.
    ``seed``), for :func:`command_line`. ``setting``: False for a flag of the run that is no
    setting (how many workers): left out of :func:`flag_names` and so of command lines.
    ``options``: what else ``add_argument`` takes (type,
    choices, action, metavar, required; ``dest``: the parsed value's name, where it is not the
    field's). ``name`` and ``default`` are the field's (filled in by :func:`flags_of`; the
    ``default`` given to :func:`flag` is the flag's default for a field that has none)."""

    names: tuple[str, ...]
    help: str
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    lever: bool = False
    shown_default: str | None = None
    none: str | None = None
    setting: bool = True
    name: str = ""
    default: Any = None

    @property
    def option(self) -> str:
        """The flag (its first option string)."""
        return self.names[0]

    @property
    def dest(self) -> str:
        """The name of the parsed value (``options``' ``dest``, else the field's name)."""
        return self.options.get("dest", self.name)

    def help_text(self) -> str:
        """The help that ``--help`` shows: :attr:`help` and the default."""
        if self.options.get("required"):
            return self.help
        if self.shown_default is not None:
            return f"{self.help} (default: {self.shown_default})" if self.shown_default else self.help
        if self.lever or self.options.get("action") is argparse.BooleanOptionalAction:   # argparse shows its own
            return self.help
        return f"{self.help} (default: {_shown(self.default)})"


def flag(*names: str, help: str, lever: bool = False, shown_default: str | None = None, none: str | None = None,
         setting: bool = True, **options: Any) -> dict[str, Flag]:
    """The metadata of a config field that is a setting with a flag, for
    ``dataclasses.field(default=..., metadata=flag("--lr", help="Adam learning rate", type=...))``:
    see :class:`Flag`; ``options`` go to ``add_argument`` (type, choices, action, metavar, required,
    dest), but ``default``: the flag's default where the field has none (a library caller must
    give it, the command defaults it)."""
    if not names or not all(n.startswith("--") for n in names):
        raise ValueError(f"flag({', '.join(map(repr, names))}): give the option strings, each --name")
    default = options.pop("default", None)
    return {FLAG: Flag(tuple(names), help, dict(options), lever, shown_default, none, setting, default=default)}


def no_flag(help: str) -> dict[str, Flag]:
    """The metadata of a config field that no flag sets (code sets it), with its doc ``help``."""
    return {FLAG: Flag((), help)}


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return f"{value[0]}x{value[1]}"
    return str(value)


def flags_of(config: Any) -> dict[str, Flag]:
    """The flags of the config dataclass ``config`` (a class or an instance): field name ->
    :class:`Flag` with its name and default (the field's; for a field without one, the flag's own
    or None), in field order; fields without a flag left out."""
    out = {}
    for f in dataclasses.fields(config):
        spec = f.metadata.get(FLAG)
        if spec is None or not spec.names:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = spec.default
        out[f.name] = dataclasses.replace(spec, name=f.name, default=default)
    return out


def flag_names(config: Any) -> dict[str, str]:
    """Field name -> flag of each setting of the config dataclass ``config`` (what
    :func:`command_line` takes; a flag that is no setting, ``setting=False``, left out)."""
    return {name: spec.option for name, spec in flags_of(config).items() if spec.setting}


def add_flag(parser: Any, spec: Flag, default: Any = dataclasses.MISSING) -> argparse.Action:
    """Add the argument of ``spec`` (from :func:`flags_of`) to ``parser`` (a parser or an argument
    group): ``dest`` the field's name (or the flag's ``dest``), default the field's (None for a
    lever; or ``default``)."""
    if default is dataclasses.MISSING:
        default = None if spec.lever or spec.options.get("required") else spec.default
    options = {"dest": spec.name, **spec.options}
    return parser.add_argument(*spec.names, default=default, help=spec.help_text(), **options)


def settings_of(args: argparse.Namespace, config: Any, levers: bool = False) -> dict[str, Any]:
    """The keywords of the config dataclass ``config`` that the parsed ``args`` give: every flag's
    value (with ``levers``; else the flags that are not levers, whose None means "not given")."""
    return {name: getattr(args, spec.dest) for name, spec in flags_of(config).items() if levers or not spec.lever}
