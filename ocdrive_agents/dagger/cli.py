"""``python -m ocdrive_agents.dagger``: the command line of :func:`~ocdrive_agents.dagger.rounds.run_dagger`.

Exit codes (:mod:`ocdrive_agents.cli`): 0 done, 1 an error while running (one line on stderr),
2 bad arguments (nothing written), 130 interrupted (rerun with ``--resume``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import BOX_STREAMS, ENV_SCENES

from ocdrive_agents import backends, cli, console
from ocdrive_agents.dagger.config import CONFIG_FLAGS, PROG, RETRAIN, DaggerConfig, default_workers
from ocdrive_agents.dagger.report import CSV_NAME, PLOT_NAME
from ocdrive_agents.dagger.rounds import SUMMARY_NAME, run_dagger
from ocdrive_agents.dagger.schedule import BETA_KINDS, DEFAULT_EXPONENTIAL_P
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.training.config import RECIPES


def build_parser() -> argparse.ArgumentParser:
    """The command's flags (their defaults are :class:`DaggerConfig`'s)."""
    d = DaggerConfig(workers=1)
    cores = default_workers()
    p = cli.Parser(prog=f"python -m {PROG}",
                   description="DAgger: round 0 is behavioural cloning on expert data; each further round rolls out "
                               "the expert/learner mixture on training locations, labels every frame with the expert, "
                               "aggregates, retrains and evaluates closed loop on the held-out locations.",
                   epilog="Beta: linear beta_i = max(0, 1 - i/N), N = --beta-param (default --rounds); exponential "
                          f"beta_i = p**i, p = --beta-param in [0, 1] (default {DEFAULT_EXPONENTIAL_P:g}); "
                          "beta_0 = 1. Exit codes: 0 done, 1 error (one line on stderr), 2 bad arguments (nothing "
                          "written), 130 interrupted (rerun with --resume).")
    p.add_argument("--model", default=d.model, choices=MODEL_NAMES, help=f"policy to train (default: {d.model})")
    p.add_argument("--env", default=d.env_id, choices=sorted(ENV_SCENES), help=f"environment (default: {d.env_id})")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="run directory (required)")
    p.add_argument("--rounds", type=cli.positive_int, default=d.rounds, metavar="N",
                   help=f"DAgger rounds after round 0, >= 1 (default: {d.rounds})")
    p.add_argument("--frames-per-round", type=cli.positive_int, default=d.frames_per_round, metavar="N",
                   help=f"frames collected per round (default: {d.frames_per_round})")
    p.add_argument("--beta", choices=BETA_KINDS, default=d.beta, help=f"beta schedule (default: {d.beta})")
    p.add_argument("--beta-param", type=cli.number(-math.inf, math.inf, "a finite number"), default=None, metavar="X",
                   help="linear: N, the round where beta reaches 0 (> 0, default --rounds); exponential: p in [0, 1] "
                        f"(default {DEFAULT_EXPONENTIAL_P:g})")
    p.add_argument("--max-frames", type=cli.positive_int, default=None, metavar="N",
                   help="bound on the aggregate dataset; the oldest rounds are subsampled first (default: no bound)")
    p.add_argument("--seed", type=cli.seed, default=d.seed, metavar="N", help=f"seed of everything (default: {d.seed})")
    p.add_argument("--resume", action="store_true", help="continue the run in --out at its first unfinished round")
    p.add_argument("--overwrite", action="store_true", help="delete the run in --out and start again")
    p.add_argument("--data", type=Path, nargs="+", default=None, metavar="DIR",
                   help="expert dataset for round 0, or several of the same settings read as one (default: "
                        "collect --round0-frames frames)")
    p.add_argument("--round0-checkpoint", type=Path, default=None, metavar="DIR",
                   help="a BC run already trained on --data, used as round 0 (copied into --out)")
    p.add_argument("--boxes", choices=BOX_STREAMS, default=d.boxes,
                   help=f"box stream the learner sees and is trained on (default: {d.boxes}). Every round records gt "
                        "and noisy boxes; with detector (the learned detector's, the shipped weights) it also records "
                        "the detector's boxes the learner drove on, and --data must be labelled first (python -m "
                        "ocdrive_agents.perception.label --data DIR; round 0 collected here is labelled here)")
    p.add_argument("--retrain", choices=RETRAIN, default=d.retrain,
                   help="continue: from the last round's weights for --round-epochs; scratch: a fresh model for "
                        f"--epochs (default: {d.retrain})")
    p.add_argument("--epochs", type=cli.positive_int, default=d.epochs,
                   help=f"round-0 epochs (and per round with --retrain scratch) (default: {d.epochs})")
    p.add_argument("--round-epochs", type=cli.positive_int, default=d.round_epochs,
                   help=f"epochs per round with --retrain continue (default: {d.round_epochs})")
    p.add_argument("--round0-frames", type=cli.positive_int, default=d.round0_frames, metavar="N",
                   help=f"expert frames collected for round 0 without --data (default: {d.round0_frames})")
    p.add_argument("--episode-s", type=cli.seconds(1.0, 3600.0), default=d.episode_s, metavar="S",
                   help=f"seconds per episode, 1..3600 (default: {d.episode_s:g})")
    h, w = d.image_size
    p.add_argument("--image-size", type=cli.image_size, default=d.image_size, metavar="HxW",
                   help=f"camera image size (default: {h}x{w})")
    p.add_argument("--eval-rollouts", type=cli.nonneg_int, default=d.eval_rollouts, metavar="N",
                   help=f"closed-loop rollouts per held-out location per round, 0 = none (default: {d.eval_rollouts})")
    p.add_argument("--eval-minutes", type=cli.number(0.0, 24 * 60.0, "minutes", low_open=True),
                   default=d.eval_minutes, metavar="M", help=f"minutes per evaluation rollout (default: {d.eval_minutes:g})")
    p.add_argument("--takeover-s", type=cli.seconds(0.0, 3600.0, allow_zero=True), default=d.takeover_s, metavar="S",
                   help="the expert takes over where the closed-loop protocol would (a collision, leaving the road, "
                        "stuck) for at least S seconds and until recovered, then the learner drives again; 0: never "
                        f"(the learner drives on after any incident) (default: {d.takeover_s:g})")
    p.add_argument("--eval-locations", default=d.eval_locations, metavar="LOCS",
                   help="where each round is evaluated: test (the held-out locations), names like urban/test-2, or "
                        f"fresh seeds >= 10000, comma-separated (default: {d.eval_locations})")
    p.add_argument("--recipe", choices=tuple(RECIPES), default=d.recipe,
                   help=f"training recipe of every round (see python -m ocdrive_agents.train --help; default: {d.recipe})")
    p.add_argument("--workers", type=cli.positive_int, default=cores, metavar="N",
                   help=f"worker processes (default: the number of CPU cores, {cores} here)")
    p.add_argument("--device", default="cpu", help="torch device for training, e.g. cuda (default: cpu)")
    console.add_verbosity(p, "no progress bars, warnings only (the per-round lines still print)")
    backends.add_arguments(p)
    return p


def _config(args: argparse.Namespace) -> DaggerConfig:
    """The settings the flags give; a bad value or combination is a :class:`~ocdrive_agents.cli.UsageError`."""
    if args.resume and args.overwrite:
        raise cli.UsageError("--resume and --overwrite exclude each other; choose one")
    if args.round0_checkpoint is not None and args.data is None:
        raise cli.UsageError("--round0-checkpoint needs --data, the dataset it was trained on")
    values = {name: getattr(args, flag[2:].replace("-", "_")) for name, flag in CONFIG_FLAGS.items()}
    try:
        return DaggerConfig(**values, workers=args.workers)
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
