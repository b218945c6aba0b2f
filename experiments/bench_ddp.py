"""Single-process against ``torchrun`` DistributedDataParallel training throughput:
``python -m experiments.bench_ddp``.

Collects a small dataset (or reads ``--data``), then trains the same run ``--repeats`` times as
one process with ``--threads`` torch threads and as ``--processes`` torchrun processes
(``torchrun --standalone``, gloo on the CPU, nccl with ``--device cuda``) with ``--threads /
--processes`` threads each, the same global batch. It prints, for each, the median over the
repeats of the batch loop's frames per second (``train.json``'s ``step_frames_per_s``: forward,
backward, the gradient all-reduce and Adam; not the one-off read or validation) and of the wall
time of the whole command (process start, read, validation and saves included), and the
largest difference between the two runs' logged training losses (the same global batches: see
:mod:`~ocdrive_agents.training.distributed`).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

from ocdrive_env.spec import IMAGE_SIZE

from ocdrive_agents.cli import EXIT_OK, Parser, UsageError, bounded_int, image_size, positive_int, run_main
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.training.config import TrainError
from ocdrive_agents.training.distributed import ENV_VARS
from ocdrive_agents.training.log import METRICS_FILE
from ocdrive_agents.training.rundir import SUMMARY_FILE


class Trial(NamedTuple):
    """One timed training command: the batch loop's frames/s, the command's wall seconds and the
    logged training losses (step -> loss)."""

    step_fps: float
    wall_s: float
    losses: dict[int, float]


def _losses(out: Path) -> dict[int, float]:
    with open(out / METRICS_FILE, newline="") as fh:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(fh) if r["split"] == "train"}


def _time(cmd: list[str], out: Path, env: dict[str, str]) -> Trial:
    """Run ``cmd`` (a training command writing to ``out``) and read what it measured."""
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise TrainError(f"{' '.join(cmd[:6])} ... failed with exit code {done.returncode}: {last}")
    summary = json.loads((out / SUMMARY_FILE).read_text())
    return Trial(summary["step_frames_per_s"], wall, _losses(out))


def _commands(args: argparse.Namespace, data: Path, out: Path, processes: int) -> list[str]:
    """The training command of one trial: one process, or ``processes`` under torchrun."""
    threads = max(1, args.threads // processes)
    flags = ["-m", "ocdrive_agents.train", "--model", args.model, "--data", str(data), "--out", str(out),
             "--epochs", str(args.epochs), "--batch-size", str(args.batch_size), "--threads", str(threads),
             "--device", args.device, "--log-every", "1", "--save-every", str(10 ** 9), "--quiet",
             "--overwrite"]
    if processes == 1:
        return [sys.executable, *flags]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}", *flags]


def _dataset(args: argparse.Namespace, work: Path) -> Path:
    """``--data``, or a dataset collected for the benchmark under ``work``."""
    if args.data is not None:
        return args.data
    from ocdrive_agents.data.collect import Settings, collect

    out = work / "data"
    print(f"collecting {args.frames} frames at {args.image_size[0]}x{args.image_size[1]} into {out} ...", flush=True)
    collect(Settings(env_id="OCDrive-Urban-v0", frames=args.frames, seed=0, episode_s=20.0,
                     image_size=args.image_size), out, n_workers=min(os.cpu_count() or 1, 4), quiet=True)
    return out


def benchmark(args: argparse.Namespace, work: Path) -> dict[int, list[Trial]]:
    """``--repeats`` trials of one process and of ``--processes`` processes, alternated."""
    data = _dataset(args, work)
    env = {k: v for k, v in os.environ.items() if k not in ENV_VARS}
    trials: dict[int, list[Trial]] = {1: [], args.processes: []}
    for r in range(args.repeats):
        for n in trials:
            out = work / f"run-{n}-{r}"
            env_n = dict(env, OMP_NUM_THREADS=str(max(1, args.threads // n)))
            trials[n].append(_time(_commands(args, data, out, n), out, env_n))
            print(f"  repeat {r + 1}: {n} process(es): {trials[n][-1].step_fps:.0f} frames/s", flush=True)
    return trials


def report(args: argparse.Namespace, trials: dict[int, list[Trial]]) -> str:
    """The figures: medians of the repeats, the speed-up, the loss curves' largest difference."""
    one, many = trials[1], trials[args.processes]
    backend = "nccl" if args.device == "cuda" else "gloo"
    threads = max(1, args.threads // args.processes)
    fps = {n: statistics.median(t.step_fps for t in ts) for n, ts in trials.items()}
    wall = {n: statistics.median(t.wall_s for t in ts) for n, ts in trials.items()}
    steps = sorted(one[0].losses)
    diff = max(abs(one[0].losses[s] - many[0].losses[s]) for s in steps)
    labels = {1: f"1 process, {args.threads} thread(s)",
              args.processes: f"{args.processes} processes (DDP {backend}), {threads} thread(s) each"}
    width = max(len(t) for t in labels.values())
    lines = [f"{args.model}, global batch {args.batch_size}, {args.epochs} epoch(s) ({len(steps)} steps), "
             f"device {args.device}, medians of {args.repeats}:"]
    lines += [f"  {labels[n]:<{width}}  {fps[n]:7.0f} frames/s  (wall {wall[n]:.1f} s)" for n in labels]
    lines += [f"  speed-up of the batch loop: x{fps[args.processes] / fps[1]:.2f}",
              f"  training loss, {args.processes} processes against 1: largest difference {diff:.1e} over "
              f"{len(steps)} steps (logged to 6 decimals)"]
    return "\n".join(lines)


def build_parser() -> Parser:
    """The flags of ``python -m experiments.bench_ddp``."""
    cores = os.cpu_count() or 1
    ap = Parser(prog="python -m experiments.bench_ddp", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, metavar="DIR",
                    help="a dataset of ocdrive_agents.collect (default: collect --frames frames into a temporary folder)")
    ap.add_argument("--frames", type=bounded_int(64, 1_000_000), default=2400,
                    help="frames to collect without --data (default: 2400)")
    ap.add_argument("--image-size", type=image_size, default=IMAGE_SIZE, metavar="HxW",
                    help=f"image size of the collected dataset (default: {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]})")
    ap.add_argument("--model", default="sparse", choices=MODEL_NAMES, help="policy to train (default: sparse)")
    ap.add_argument("--batch-size", type=positive_int, default=128, help="global batch (default: 128)")
    ap.add_argument("--epochs", type=positive_int, default=3, help="epochs per trial (default: 3)")
    ap.add_argument("--processes", type=bounded_int(2, 64), default=2, help="torchrun processes (default: 2)")
    ap.add_argument("--threads", type=positive_int, default=cores,
                    help=f"torch threads in all, split over the processes (default: {cores}, the cores)")
    ap.add_argument("--repeats", type=positive_int, default=3, help="trials of each, for the medians (default: 3)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="cpu (gloo) or cuda (nccl) (default: cpu)")
    ap.add_argument("--work", type=Path, default=None, metavar="DIR",
                    help="where the dataset and the runs go (default: a temporary folder, deleted after)")
    return ap


def _run(args: argparse.Namespace) -> int:
    if args.batch_size % args.processes:
        raise UsageError(f"--batch-size {args.batch_size} is not divisible by --processes {args.processes}")
    if args.work is not None:
        args.work.mkdir(parents=True, exist_ok=True)
        print(report(args, benchmark(args, args.work)))
        return EXIT_OK
    with tempfile.TemporaryDirectory(prefix="ocdrive-ddp-bench-") as work:
        print(report(args, benchmark(args, Path(work))))
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.bench_ddp``: exit code 0, 1 or 2."""
    return run_main(build_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
