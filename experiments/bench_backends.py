"""Scaling figures of the two backends: ``python -m experiments.bench_backends``.

Collection (expert demonstrations at the default camera) and closed-loop evaluation (the shipped
``sparse`` model) on the local process pool and on a local Ray instance, at 1 and 2 workers,
each the median of ``--repeats`` runs, and the cost of one task (no-op tasks through each
backend, warm). Each line gives frames per second of wall time and CPU milliseconds per frame of
this process and every process under it (workers, Ray's own processes): on a machine shared with
other work the wall figures move, the CPU figures much less. The first Ray run of each kind starts
the Ray workers (imports); the median leaves it out once ``--repeats`` >= 3.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from ocdrive_agents import backends
from ocdrive_agents.cli import Parser, positive_int

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _descendants_cpu(root: int) -> float:
    """CPU seconds (user + system) of the live processes under ``root`` (from ``/proc``; 0 elsewhere)."""
    parents, cpu = {}, {}
    for entry in Path("/proc").iterdir() if Path("/proc").is_dir() else ():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(entry.name)] = int(fields[1])
        cpu[int(entry.name)] = (int(fields[11]) + int(fields[12])) / _TICK
    total, frontier = 0.0, [root]
    while frontier:
        parent = frontier.pop()
        for pid, ppid in parents.items():
            if ppid == parent:
                total += cpu[pid]
                frontier.append(pid)
    return total


def _cpu_now() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system + _descendants_cpu(os.getpid())


def _measure(run) -> tuple[float, float]:
    """``(wall s, CPU s)`` of ``run()``, CPU of this process and all under it."""
    c0, t0 = _cpu_now(), time.perf_counter()
    run()
    return time.perf_counter() - t0, max(0.0, _cpu_now() - c0)


def _collect_run(backend: backends.Backend, workers: int, frames: int):
    from ocdrive_agents.data.collect import Settings, collect

    settings = Settings(env_id="OCDrive-Urban-v0", frames=frames, seed=0, episode_s=5.0)

    def run() -> None:
        with tempfile.TemporaryDirectory(prefix="ocdrive-bench-") as tmp:
            collect(settings, Path(tmp) / "data", workers, quiet=True, backend=backend)
    return run


def _eval_run(backend: backends.Backend, workers: int, minutes: float):
    from ocdrive_agents.evaluation.protocol import Protocol
    from ocdrive_agents.evaluation.rollout import resolve_locations, run_evaluation

    locations = resolve_locations("urban/test-0,urban/test-1", "OCDrive-Urban-v0")

    def run() -> None:
        with tempfile.TemporaryDirectory(prefix="ocdrive-bench-") as tmp, backends.using(backend):
            run_evaluation("sparse", locations, "gt", Protocol(rollouts=2, minutes=minutes), Path(tmp) / "eval",
                           workers=workers, progress=False)
    return run


def _task_cost(backend: backends.Backend, n: int) -> float:
    """Milliseconds of wall time per no-op task, the backend warm (2 workers)."""
    if backend.is_ray:
        list(backends.map_unordered(abs, range(4), backend, 2))                 # workers up
        t0 = time.perf_counter()
        list(backends.map_unordered(abs, range(n), backend, 2))
        return 1000 * (time.perf_counter() - t0) / n
    from ocdrive_agents.workers import start_pool

    with start_pool(2) as pool:
        list(pool.imap_unordered(abs, range(4)))
        t0 = time.perf_counter()
        list(pool.imap_unordered(abs, range(n)))
        return 1000 * (time.perf_counter() - t0) / n


def _line(what: str, backend: backends.Backend, workers: int, frames: int, runs: list[tuple[float, float]]) -> str:
    wall = statistics.median(w for w, _ in runs)
    cpu = statistics.median(c for _, c in runs)
    return (f"{what:10s} {backend.kind:5s} {workers} worker(s): {frames / wall:7.1f} frames/s wall, "
            f"{1000 * cpu / frames:6.2f} CPU ms/frame  (runs: {', '.join(f'{w:.1f}' for w, _ in runs)} s)")


def bench(frames: int, minutes: float, repeats: int, say=print) -> dict:
    """Run the figures (see the module docstring), printing each line; returns them by name."""
    from ocdrive_env.spec import frames_for

    ray = backends.Backend("ray")
    results: dict = {}
    backends.connect(ray, 2)
    eval_frames = 2 * 2 * frames_for(minutes * 60)
    for what, make, n_frames in (("collect", lambda b, w: _collect_run(b, w, frames), frames),
                                 ("evaluate", lambda b, w: _eval_run(b, w, minutes), eval_frames)):
        for backend in (backends.LOCAL, ray):
            for workers in (1, 2):
                runs = [_measure(make(backend, workers)) for _ in range(repeats)]
                results[(what, backend.kind, workers)] = runs
                say(_line(what, backend, workers, n_frames, runs))
    for backend in (backends.LOCAL, ray):
        ms = statistics.median(_task_cost(backend, 200) for _ in range(repeats))
        results[("task", backend.kind)] = ms
        say(f"one task   {backend.kind:5s} (no-op, warm, 2 workers): {ms:.2f} ms")
    return results


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m experiments.bench_backends", description=__doc__.split("\n\n")[0].replace("``", ""))
    ap.add_argument("--frames", type=positive_int, default=1200, help="frames collected per run (default: 1200)")
    ap.add_argument("--minutes", type=float, default=0.25,
                    help="minutes per rollout; 2 locations x 2 rollouts per run (default: 0.25)")
    ap.add_argument("--repeats", type=positive_int, default=3, help="runs per figure, median kept (default: 3)")
    args = ap.parse_args(argv)
    print(f"{os.cpu_count()} CPU core(s), load average {os.getloadavg()[0]:.1f} at the start")
    bench(args.frames, args.minutes, args.repeats)
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["bench", "main"]
