"""Sample frames of the learned detector (``boxes="detector"``) beside the ground truth and the
noisy stream, on held-out towns and the highway.

``python -m experiments.detector_frames --out docs/frames`` writes ``detector.png``: one row per
shot of :data:`experiments.sample_frames.SHOTS` (a held-out town by day and in the evening, the
held-out highway; the busiest frame of a scripted drive), each the camera (scaled x3) with the
ground-truth boxes, the noisy detector's and the learned detector's (with scores). Vehicles
magenta, pedestrians green, traffic lights cyan.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

import ocdrive_env  # noqa: F401
from ocdrive_agents.cli import Parser, run_main, seed
from ocdrive_env.sensors.learned_detector import LearnedDetectorConfig

from .sample_frames import SHOTS, _draw, _keep_lane

TITLES = ("ground truth", "noisy (statistical)", "learned detector")


def _shot(env_id: str, loc: str, hour: float, frames: int, episode_seed: int, weights: str | None) -> np.ndarray:
    env = gym.make(env_id, location=loc, time_of_day_h=hour, boxes="detector",
                   detector=LearnedDetectorConfig(weights=weights))
    obs, _ = env.reset(seed=episode_seed)
    best = None
    for _ in range(frames):
        obs, *_ = env.step(_keep_lane(env.unwrapped.world))
        n = int(obs["box_mask"].sum())
        if best is None or n > best[0]:              # the frame with the most learned boxes
            best = (n, obs, env.unwrapped.box_streams())
    _, obs, streams = best
    panels = []
    for name in ("gt", "noisy", "detector"):
        s = streams[name]
        real = s["box_mask"].astype(bool)
        panels.append(_draw(obs["image"], s["boxes"][real], s["box_class"][real],
                            None if name == "gt" else s["box_score"][real]))
    sep = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
    row = np.concatenate([panels[0], sep, panels[1], sep, panels[2]], axis=1)
    w = panels[0].shape[1] + 4
    for k, title in enumerate(TITLES):
        cv2.putText(row, title, (6 + k * w, 14), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255), 1)
    cv2.putText(row, f"{loc} {hour:g} h", (6, row.shape[0] - 6), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255), 1)
    return row


def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.detector_frames", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/frames"), help="output folder (default docs/frames)")
    ap.add_argument("--seed", type=seed, default=0, help="episode seed (default 0)")
    ap.add_argument("--weights", default=None, help="detector weights (default: the shipped ones)")
    return ap


def _run(args) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [_shot(env_id, loc, hour, frames, args.seed, args.weights) for _, env_id, loc, hour, frames in SHOTS]
    gap = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    out = [rows[0]]
    for r in rows[1:]:
        out += [gap, r]
    path = args.out / "detector.png"
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(out, axis=0), cv2.COLOR_RGB2BGR))
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
