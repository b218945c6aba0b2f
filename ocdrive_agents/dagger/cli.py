"""``python -m ocdrive_agents.dagger``: the command line of :func:`~ocdrive_agents.dagger.rounds.run_dagger`.

Exit codes (:mod:`ocdrive_agents.cli`): 0 done, 1 an error while running (one line on stderr),
2 bad arguments (nothing written), 130 interrupted (rerun with ``--resume``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ocdrive_env.errors import OCDriveError

from ocdrive_agents import backends, cli, console
from ocdrive_agents.dagger.config import PROG, DaggerConfig
from ocdrive_agents.dagger.report import CSV_NAME, PLOT_NAME
from ocdrive_agents.dagger.rounds import SUMMARY_NAME, run_dagger
from ocdrive_agents.dagger.schedule import DEFAULT_EXPONENTIAL_P


def build_parser() -> argparse.ArgumentParser:
    """The command's flags: each :class:`DaggerConfig` field's, made from the field (its default
    the field's), with the run's own (where it writes, what round 0 starts from) among them."""
    p = cli.Parser(prog=f"python -m {PROG}",
                   description="DAgger: round 0 is behavioural cloning on expert data; each further round rolls out "
                               "the expert/learner mixture on training locations, labels every frame with the expert, "
                               "aggregates, retrains and evaluates closed loop on the held-out locations.",
                   epilog="Beta: linear beta_i = max(0, 1 - i/N), N = --beta-param (default --rounds); exponential "
                          f"beta_i = p**i, p = --beta-param in [0, 1] (default {DEFAULT_EXPONENTIAL_P:g}); "
                          "beta_0 = 1. Exit codes: 0 done, 1 error (one line on stderr), 2 bad arguments (nothing "
                          "written), 130 interrupted (rerun with --resume).")
    after = {"env_id": _add_out, "seed": _add_run_inputs}     # the run's own flags, after these settings'
    for name, spec in cli.flags_of(DaggerConfig).items():
        cli.add_flag(p, spec)
        if name in after:
            after[name](p)
    p.add_argument("--device", default="cpu", help="torch device for training, e.g. cuda (default: cpu)")
    console.add_verbosity(p, "no progress bars, warnings only (the per-round lines still print)")
    backends.add_arguments(p)
    return p


def _add_out(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="run directory (required)")


def _add_run_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--resume", action="store_true", help="continue the run in --out at its first unfinished round")
    p.add_argument("--overwrite", action="store_true", help="delete the run in --out and start again")
    p.add_argument("--data", type=Path, nargs="+", default=None, metavar="DIR",
                   help="expert dataset for round 0, or several of the same settings read as one (default: "
                        "collect --round0-frames frames)")
    p.add_argument("--round0-checkpoint", type=Path, default=None, metavar="DIR",
                   help="a BC run already trained on --data, used as round 0 (copied into --out)")


def _config(args: argparse.Namespace) -> DaggerConfig:
    """The settings the flags give; a bad value or combination is a :class:`~ocdrive_agents.cli.UsageError`."""
    if args.resume and args.overwrite:
        raise cli.UsageError("--resume and --overwrite exclude each other; choose one")
    if args.round0_checkpoint is not None and args.data is None:
        raise cli.UsageError("--round0-checkpoint needs --data, the dataset it was trained on")
    try:
        return DaggerConfig(**cli.settings_of(args, DaggerConfig))      # every field's flag, workers too
    except OCDriveError as exc:
        raise cli.UsageError(str(exc)) from None


def _run(args: argparse.Namespace) -> int:
    cfg = _config(args)
    backend = backends.from_args(args)
    t0 = time.perf_counter()
    with backends.using(backend):
        doc = run_dagger(cfg, args.out, data=args.data, round0_checkpoint=args.round0_checkpoint, resume=args.resume,
                         overwrite=args.overwrite, progress=not args.quiet, device=args.device)
    print(f"DAgger finished: {len(doc['rounds'])} rounds in {args.out} ({time.perf_counter() - t0:.0f} s); "
          f"{args.out / SUMMARY_NAME}, {args.out / CSV_NAME}, {args.out / PLOT_NAME}")
    return cli.EXIT_OK


def _interrupted(args: argparse.Namespace) -> str:
    done = 0
    try:
        done = len(json.loads((Path(args.out) / SUMMARY_NAME).read_text())["rounds"])
    except (OSError, ValueError, KeyError):
        pass
    return (f"\ninterrupted: {done} finished rounds kept in {args.out}; run the same command with --resume to "
            f"continue at round {done}")


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.dagger``; returns the exit code."""
    return cli.run_main(build_parser(), argv, _run, interrupted=_interrupted)


__all__ = ["build_parser", "main"]
