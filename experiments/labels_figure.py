"""The figure of frames and their per-pixel labels (``docs/frames/labels.png``):
``python -m experiments.labels_figure DIR:EPISODE [DIR:EPISODE ...] --out docs/frames/labels.png``.

Each ``DIR:EPISODE`` is a labelled collection (``python -m ocdrive_agents.pretrain collect``) and an
episode of it; the middle frame of each is drawn, the image beside its labels, with a legend.
The figure of the docs: ``labels-urban:3 labels-urban:41 labels-urban:77 labels-highway:5``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from ocdrive_env.sensors.labels import CLASS_NAMES

PALETTE = np.array([[135, 190, 235], [90, 150, 70], [190, 180, 170], [70, 70, 75], [250, 250, 250], [160, 110, 90],
                    [120, 120, 130], [30, 90, 230], [230, 60, 200], [255, 30, 20], [255, 200, 0], [30, 230, 90],
                    [40, 40, 40]], np.uint8)
"""RGB of each class of :data:`~ocdrive_env.sensors.labels.CLASS_NAMES`."""


def figure(picks: list[tuple[Path, int]], scale: int = 2) -> np.ndarray:
    """``uint8[h, w, 3]`` RGB: one row per pick, image | labels, and a legend."""
    rows = []
    for d, ep in picks:
        with np.load(Path(d) / f"episode-{ep:05d}.npz") as z:
            i = len(z["image"]) // 2
            image, labels = z["image"][i], z["labels"][i]
        gap = np.full((image.shape[0], 4, 3), 255, np.uint8)
        row = np.concatenate([image, gap, PALETTE[labels]], 1)
        rows.append(np.concatenate([row, np.full((4, row.shape[1], 3), 255, np.uint8)]))
    img = cv2.resize(np.concatenate(rows), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    legend = np.full((24 * ((len(CLASS_NAMES) + 1) // 2), img.shape[1], 3), 255, np.uint8)
    for k, name in enumerate(CLASS_NAMES):
        y, x = 6 + 24 * (k // 2), 10 + (img.shape[1] // 2) * (k % 2)
        legend[y:y + 14, x:x + 28] = PALETTE[k]
        cv2.putText(legend, name, (x + 36, y + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([img, legend])


def _pick(text: str) -> tuple[Path, int]:
    d, _, ep = text.rpartition(":")
    try:
        return Path(d), int(ep)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not DIR:EPISODE") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.labels_figure", description=__doc__.split("\n\n")[0])
    ap.add_argument("picks", type=_pick, nargs="+", metavar="DIR:EPISODE")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    cv2.imwrite(str(args.out), figure(args.picks)[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
