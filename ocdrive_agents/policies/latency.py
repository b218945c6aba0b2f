"""Per-frame latency of an exported policy on one core: onnxruntime against TorchScript (and the
Python policy), on real frames of the env.

``python -m ocdrive_agents.policies.latency --checkpoint ocdrive_agents/checkpoints/urban-sparse-gt [DIR ...]``

exports each checkpoint as TorchScript and as ONNX (:func:`~ocdrive_agents.policies.export.export_policy`,
into a temporary folder), drives ``--frames`` frames of ``OCDrive-Urban-v0`` with the expert to
get real observations, then, pinned to one core with one thread in torch and in onnxruntime,
runs each frame (batch 1) through each file in turn: ``--runs`` timed passes over all frames
after one untimed one. Each pass gives the median time a frame, in wall-clock and in this
process's CPU time (steadier on a shared machine); the table gives the median of the passes
and their range. Needs the ``onnx`` extra.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from ocdrive_env.spec import IMAGE_SIZE

from ocdrive_agents.cli import Parser, UsageError, bounded_int, run_main

INPUT_KEYS = ("image", "boxes", "box_mask", "speed", "command")


def pin_one_core() -> int | None:
    """Pin this process to its first allowed core (where the OS allows it); that core, or None."""
    try:
        core = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {core})
        return core
    except (AttributeError, OSError):
        return None


def real_frames(n: int, seed: int = 3, env_id: str = "OCDrive-Urban-v0", image_size=IMAGE_SIZE) -> list[dict]:
    """``n`` observations of ``env_id`` with the expert driving (new episodes as needed)."""
    import gymnasium as gym

    import ocdrive_env  # noqa: F401
    from ocdrive_agents.drivers import ExpertPID

    env = gym.make(env_id, image_size=tuple(image_size))
    driver, frames = ExpertPID(), []
    while len(frames) < n:
        obs, _ = env.reset(seed=seed + len(frames))
        driver.reset(env.unwrapped, seed)
        done = False
        while not done and len(frames) < n:
            frames.append({k: obs[k] for k in INPUT_KEYS})
            obs, _, term, trunc, _ = env.step(driver.act(obs, env.unwrapped))
            done = term or trunc
    env.close()
    return frames


def time_frames(run, inputs: list, runs: int) -> dict[str, float]:
    """``run(*inputs[i])`` for every frame, one untimed pass then ``runs`` timed ones: the median
    of the passes' median milliseconds a frame (wall and CPU) and the passes' range."""
    for args in inputs:
        run(*args)
    wall, cpu = [], []
    for _ in range(runs):
        w, c = [], []
        for args in inputs:
            t0, c0 = time.perf_counter(), time.process_time()
            run(*args)
            w.append(time.perf_counter() - t0)
            c.append(time.process_time() - c0)
        wall.append(1e3 * statistics.median(w))
        cpu.append(1e3 * statistics.median(c))
    return {"wall_ms": statistics.median(wall), "wall_min": min(wall), "wall_max": max(wall),
            "cpu_ms": statistics.median(cpu), "cpu_min": min(cpu), "cpu_max": max(cpu)}


def measure(checkpoint, frames: int = 200, runs: int = 5, seed: int = 3) -> dict[str, dict[str, float]]:
    """The latency table of ``checkpoint`` (see the module docstring): ``{row: times}``."""
    import torch

    from ocdrive_agents.policies.checkpoint import load_checkpoint
    from ocdrive_agents.policies.export import export_policy, load_exported
    from ocdrive_agents.policies.onnx_file import OnnxPolicy

    torch.set_num_threads(1)
    policy, _ = load_checkpoint(checkpoint)
    policy.eval()
    obs = real_frames(frames, seed, image_size=policy.config.image_size)
    as_numpy = [tuple(np.asarray(o[k])[None] for k in INPUT_KEYS) for o in obs]
    as_torch = [tuple(torch.from_numpy(a) for a in args) for args in as_numpy]
    with tempfile.TemporaryDirectory() as tmp:
        export_policy(policy, Path(tmp) / "p.pt", "torchscript")
        export_policy(policy, Path(tmp) / "p.onnx", "onnx")
        scripted, _ = load_exported(Path(tmp) / "p.pt")
        session = OnnxPolicy(Path(tmp) / "p.onnx", threads=1)
        with torch.inference_mode():
            rows = {"onnxruntime": time_frames(session, as_numpy, runs),
                    "torchscript": time_frames(scripted, as_torch, runs),
                    "python policy": time_frames(lambda *a: policy(*a).logits, as_torch, runs)}
    return rows


def format_rows(rows: dict[str, dict[str, float]]) -> str:
    lines = [f"{'':14s} {'wall ms/frame':>14s} {'(range)':>13s} {'CPU ms/frame':>13s} {'(range)':>13s}"]
    for name, r in rows.items():
        lines.append(f"{name:14s} {r['wall_ms']:14.2f} {r['wall_min']:6.2f}-{r['wall_max']:<6.2f} "
                     f"{r['cpu_ms']:13.2f} {r['cpu_min']:6.2f}-{r['cpu_max']:<6.2f}")
    return "\n".join(lines)


def _parser() -> Parser:
    ap = Parser(prog="python -m ocdrive_agents.policies.latency", description=__doc__.split("\n\n")[0],
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, nargs="+", metavar="DIR",
                    default=[Path(__file__).resolve().parents[1] / "checkpoints" / "urban-sparse-gt"],
                    help="checkpoint directories, each timed in turn (default: the shipped urban-sparse-gt)")
    ap.add_argument("--frames", type=bounded_int(1, 100_000), default=200, help="real frames timed a pass (default 200)")
    ap.add_argument("--runs", type=bounded_int(1, 1000), default=5, help="timed passes (default 5)")
    return ap


def _run(args) -> int:
    from ocdrive_agents.policies.onnx_file import missing_packages

    missing = missing_packages()
    if missing:
        raise UsageError(f"the latency of the ONNX file needs the onnx extra (pip install -e \".[onnx]\"); "
                         f"this install has no {', '.join(missing)}")
    core = pin_one_core()
    import onnxruntime
    import torch

    print(f"batch 1, {args.frames} real frames x {args.runs} passes, one thread"
          + (f", pinned to core {core}" if core is not None else "")
          + f"; torch {torch.__version__}, onnxruntime {onnxruntime.__version__}")
    for checkpoint in args.checkpoint:
        print(f"\n{checkpoint.name}")
        print(format_rows(measure(checkpoint, args.frames, args.runs)), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
