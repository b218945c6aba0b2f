"""The paper's whole study in one command: ``python -m experiments.paper --scale small``.

Stages (each one resumable; a rerun of the same command skips what is finished):

1. **collect**: expert demonstrations with noise injection on training locations, urban and
   highway (``ocdrive_agents.collect``), plus urban frames from the held-out towns for the
   offline test set; with ``--boxes detector``, **label** then adds the learned detector's boxes
   to every dataset (``ocdrive_agents.perception.label``);
2. **train**: the six models on each scene, once on ground-truth boxes and once on the second
   box stream (``--boxes``: the noisy detector's boxes, or the learned detector's;
   ``ocdrive_agents.train``, the paper's optimiser), and the town models on
   ground-truth boxes again with further training seeds (the scale's ``seeds``); with
   ``--training dagger`` (the default, but for ``--recipe paper``) each model is then trained
   on-policy: the scale's DAgger rounds on its own states, the expert labelling every frame
   (``ocdrive_agents.dagger``; the last round is the model);
3. **evaluate**: every model, the expert and the expert through the PID on the 8 held-out
   locations (6 towns, 2 highway circuits) under the intervention protocol, with the boxes the
   model was trained on (``ocdrive_agents.rollout``); every agent drives the same starts (the
   rollout seeds follow from the study's seed), the further seeds drive the towns; and the sparse
   model driving without its top k boxes (the closed-loop counterfactual);
4. **selection**: on the held-out town frames, how often each object model's top-1 and top-5
   boxes contain the object the expert reacts to, against chance and the size heuristic, and how
   often its action changes when its top box is removed against a random one
   (:mod:`experiments.relevance`);
5. **offline**: the Table I study (900-way future speeds over data fractions, each with the
   scale's ``offline_seeds`` training seeds, tested on the held-out towns;
   ``ocdrive_agents.offline``), and **dagger**: the DAgger learning curve of the sparse model
   and the baseline in the town (with ``--training dagger`` their on-policy training itself,
   evaluated round by round; with ``--training bc`` a short DAgger run of its own);
6. **report**: ``<out>/results.md`` (tables with 95% intervals beside the paper's numbers where
   the paper prints numbers; each of the paper's claims decided on paired differences over the
   shared starts, :mod:`experiments.claims`; the spread between training seeds; what difference
   each scale can detect; the selector tables), ``results.json``, ``main_table.csv`` and every
   figure (Figs. 4-8 shapes, Table I, DAgger).

Scales (see :data:`SCALES`): ``tiny`` is a smoke run of a few minutes (the tests run it),
``small`` and ``medium`` fit a 2-core CPU (about 2 and 5 hours on-policy, 1.5 and 2.7 hours with
``--training bc``; ``medium`` has as many paired starts as that allows and its report says what
difference they detect), ``large`` (240k frames, 3 x 10-minute rollouts) is for a GPU machine or a
Ray cluster, ``paper`` is the paper's protocol (1.6 M frames, 3 epochs at batch 128, 10 rollouts x
10 minutes per location) for a GPU machine (``--device cuda``).

Intermediate data, runs and evaluations go to ``--work`` (default ``runs/paper-<scale>``), one
log per stage to ``<work>/logs/<stage>.log``; the results to ``--out`` (default
``<work>/results``: the tracked reports in ``experiments/results/<scale>`` change only when
``--out`` names them). ``--readme`` copies ``results.md`` into ``docs/results.md``. ``--ship`` copies the trained weights into the package
(``ocdrive_agents/checkpoints``), where ``python -m ocdrive_agents.rollout`` finds them.

A kill at any moment (Ctrl-C, SIGTERM, kill -9) loses at most the task in progress: the same
command resumes, and its results equal an uninterrupted run's. Workers of the study's pool exit
by themselves when the study process dies. ``--overwrite`` empties only a study's work folder
(one with this tool's ``study.json`` and nothing at its top, or among its datasets, runs,
evaluations and logs, that the study does not write); anything else is refused in one line,
and nothing is deleted.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from ocdrive_agents import backends, console
from ocdrive_agents.cli import EXIT_USAGE, Parser, UsageError, positive_int, run_main, seed
from ocdrive_agents.training.config import RECIPES

from .stages import Study, clear_work
from .study import ROOT, SCALES, SECOND_STREAMS, STAGES, TRAININGS, StudyError

log = console.get_logger("paper")


def _stages(text: str) -> set[str]:
    """``--only``: comma-separated stages, each one of :data:`~experiments.study.STAGES`."""
    import argparse

    only = {x.strip() for x in text.split(",") if x.strip()}
    bad = sorted(only - set(STAGES))
    if bad:
        raise argparse.ArgumentTypeError(f"unknown stage(s) {', '.join(bad)}; choose from {', '.join(STAGES)}")
    return only


def build_parser() -> Parser:
    """The command's flags; the description is this module's docstring, the epilog lists the scales."""
    import argparse

    cpus = os.cpu_count() or 1
    ap = Parser(prog="python -m experiments.paper", description=__doc__.split("\n\n")[0].replace("``", ""),
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Scales:\n" + "\n".join(f"  {k}: {v.describe()}" for k, v in SCALES.items())
                + "\n\nExit codes: 0 done, 1 error (one line), 2 bad arguments, 130 interrupted.")
    ap.add_argument("--scale", required=True, choices=tuple(SCALES), help="how big a study (see below)")
    ap.add_argument("--work", type=Path, default=None, help="data, runs and logs (default: runs/paper-<scale>)")
    ap.add_argument("--out", type=Path, default=None,
                    help="results and figures (default: <work>/results; experiments/results/<scale> holds the "
                         "tracked reports: name it to replace them)")
    ap.add_argument("--workers", type=positive_int, default=cpus,
                    help=f"parallel processes for collection and rollouts (default: {cpus})")
    ap.add_argument("--device", default="cpu", help="torch device for training, e.g. cuda (default: cpu)")
    ap.add_argument("--seed", type=seed, default=0, help="seed of the whole study (default: 0)")
    ap.add_argument("--recipe", choices=tuple(RECIPES), default="drive",
                    help="training recipe of every model: drive (route commands, speed, soft lateral labels, layout; "
                         "see python -m ocdrive_agents.train --help) or paper (the paper's own; its models do not "
                         "follow a route); default: drive")
    ap.add_argument("--training", choices=TRAININGS, default=None,
                    help="how every model is trained: dagger (behavioural cloning, then the scale's DAgger rounds on "
                         "the model's own states, the expert labelling every frame and taking over where the "
                         "protocol would) or bc (behavioural cloning alone); default: bc with --recipe paper (the "
                         "paper's preset), else dagger")
    ap.add_argument("--boxes", choices=SECOND_STREAMS, default="noisy",
                    help="the box stream every object model is also trained and driven on, beside ground truth: "
                         "noisy (the statistical detector model every dataset records) or detector (the learned "
                         "detector shipped in the package; a label stage adds its boxes to the collected data); "
                         "default: noisy")
    ap.add_argument("--only", type=_stages, default=None,
                    help="comma-separated stages to run now (collect, label, train, evaluate, selection, offline, dagger, "
                         "report); "
                         "default: all that are not finished")
    ap.add_argument("--overwrite", action="store_true",
                    help="delete --work and start again (only a study's work folder: it holds study.json and "
                         "nothing else the study does not write; anything else is refused)")
    ap.add_argument("--readme", action="store_true",
                    help="also write the results into docs/results.md (between its markers)")
    ap.add_argument("--ship", action="store_true",
                    help="copy the trained models into ocdrive_agents/checkpoints (what rollout uses by default)")
    console.add_verbosity(ap, "warnings only, no progress bar")
    backends.add_arguments(ap)
    return ap


def _work(args) -> Path:
    return args.work or Path("runs") / f"paper-{args.scale}"


def _out(args) -> Path:
    return args.out or _work(args) / "results"


def _check_device(device: str) -> None:
    """Refuse a torch device that cannot hold a tensor here (before anything is written)."""
    if device == "cpu":
        return
    import torch

    try:
        torch.empty(1, device=device)
    except (RuntimeError, AssertionError) as exc:
        raise UsageError(f"--device {device} is not usable here ({str(exc).splitlines()[0]}); use --device cpu") \
            from None


def _check_creatable(flag: str, path: Path) -> None:
    """Refuse (one line, exit 1) a folder that cannot be made or written: the nearest existing
    part of ``path`` must be a directory this process may write in. Nothing is created. (An
    existing file at ``path`` itself is a usage error, see :func:`_open_study`.)"""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    if p != path and not p.is_dir():
        raise StudyError(f"{flag} {path} cannot be created: {p} is not a directory")
    if p.is_dir() and not os.access(p, os.W_OK | os.X_OK):
        raise StudyError(f"{flag} {path} cannot be written: {p} is not writable; choose another {flag}")


def _open_study(args) -> Study:
    """The study in ``--work`` (emptied first with ``--overwrite``, only when it is a study's work
    folder); refuses a work folder of other settings, and files where the folders should be."""
    work, out = _work(args), _out(args)
    for flag, path in (("--work", work), ("--out", out)):
        if path.exists() and not path.is_dir():
            raise StudyError(f"{flag} {path} exists and is not a directory")
    if args.overwrite:
        clear_work(work, out)
    return Study(SCALES[args.scale], work, out, args.workers, args.device, args.seed, ship=args.ship,
                 recipe=args.recipe, training=args.training, boxes=args.boxes)


def _update_readme(out: Path) -> None:
    from experiments.paper_report import update_readme

    page = ROOT / "docs" / "results.md"
    if page.exists() and update_readme(page, out, shift=0):
        log.info(f"docs/results.md now shows {out / 'results.md'}")
    else:
        log.warning("docs/results.md has no results markers; left it alone")


def _run(args) -> int:
    _check_device(args.device)
    backend = backends.from_args(args)
    work, out = _work(args), _out(args)
    for flag, path in (("--work", work), ("--out", out)):
        _check_creatable(flag, path)
    try:
        study = _open_study(args)
    except StudyError as exc:          # a work folder that cannot be used: nothing was run
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    study.progress = console.progress_enabled(args)
    study.prepare()                    # the work folder and its study.json, before the first line of output
    t0 = time.perf_counter()
    log.info(f"study {args.scale}: {study.s.describe(study.training == 'dagger')}\n"
             f"work in {work}, logs in {work / 'logs'}, results in {out}")
    with backends.using(backend):
        study.run(args.only)
    if args.readme and (out / "results.md").exists():
        _update_readme(out)
    log.info(f"done in {time.perf_counter() - t0:.0f} s; results in {out / 'results.md'}, figures in {out}")
    return 0


def _interrupted(args) -> str:
    return f"\ninterrupted; finished tasks are kept in {_work(args)}; run the same command again to continue"


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.paper``; returns the exit code (see the epilog)."""
    return run_main(build_parser(), argv, _run, interrupted=_interrupted)


if __name__ == "__main__":
    raise SystemExit(main())
