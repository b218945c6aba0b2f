"""Sample camera frames with ground-truth and noisy-detector boxes, for the README.

``python -m experiments.sample_frames --out docs/frames`` writes one PNG per scene and time of
day: the camera (scaled x3) with GT boxes on the left, the same frame with the noisy detector's
boxes (and scores) on the right. Vehicles magenta, pedestrians green, traffic lights cyan.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

import ocdrive_env  # noqa: F401
from ocdrive_agents.cli import Parser, run_main, seed
from ocdrive_env.control import LEFT, RIGHT, SLOW, STRAIGHT, action_index
from ocdrive_env.sensors.detector import NoisyDetector
from ocdrive_env.sensors.overlay import draw_boxes

SHOTS = [
    ("urban-day", "OCDrive-Urban-v0", "test-2", 10.0, 240),
    ("urban-evening", "OCDrive-Urban-v0", "test-4", 18.5, 240),
    ("highway", "OCDrive-Highway-v0", "test-0", 13.0, 240),
]


def _keep_lane(world) -> int:
    """A scripted driver: straight-slow, steering left/right towards the lane's heading."""
    lane, s, lat, h = world.nearest_lane()
    err = (h - world.ego.heading + np.pi) % (2 * np.pi) - np.pi - 0.15 * lat
    return action_index(LEFT if err > 0.04 else RIGHT if err < -0.04 else STRAIGHT, SLOW)


def _draw(image: np.ndarray, boxes, classes, scores=None) -> np.ndarray:
    return draw_boxes(image, boxes, classes, scores, scale=3, font_scale=0.8, text_min_y=9)


def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.sample_frames", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/frames"), help="output folder (default docs/frames)")
    ap.add_argument("--seed", type=seed, default=0, help="episode seed (default 0)")
    return ap


def _run(args) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    for name, env_id, loc, hour, frames in SHOTS:
        env = gym.make(env_id, location=loc, time_of_day_h=hour, render_mode="rgb_array")
        obs, info = env.reset(seed=args.seed)
        det = NoisyDetector(seed=args.seed)
        best = None
        for t in range(frames):
            obs, _, _, _, info = env.step(_keep_lane(env.unwrapped.world))
            g = env.unwrapped.ground_truth()
            d = det.detect(g["boxes"], g["ids"], g["class"], g["visible_fraction"], obs["image"].shape[:2])
            if best is None or len(g["boxes"]) > len(best[1]["boxes"]):   # the busiest frame
                best = (obs, g, d, env.render())
        obs, g, d, view = best
        left = _draw(obs["image"], g["boxes"], g["class"])
        right = _draw(obs["image"], d.boxes, d.box_class, d.box_score)
        sep = np.full((left.shape[0], 4, 3), 255, np.uint8)
        panel = np.concatenate([left, sep, right], axis=1)
        cv2.putText(panel, "ground truth", (6, 14), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255), 1)
        cv2.putText(panel, "noisy detector", (left.shape[1] + 10, 14), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255), 1)
        path = args.out / f"{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(args.out / f"{name}-debug-view.png"), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
        print(f"wrote {path} ({len(g['boxes'])} GT boxes, {len(d)} detections)")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
