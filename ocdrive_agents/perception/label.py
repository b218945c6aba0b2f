"""``python -m ocdrive_agents.perception.label --data DIR``: add the learned detector's boxes to a
collected dataset, so that the commands that read datasets (train, offline, export, selection)
take ``--boxes detector``.

A dataset records the ``gt`` and ``noisy`` streams as it is collected
(:data:`~ocdrive_env.spec.RECORDED_BOX_STREAMS`); the learned detector's boxes are a function of
the stored image alone, so they are computed afterwards: per shard, the detector
(:class:`~ocdrive_env.sensors.learned_detector.LearnedDetector`, the shipped weights unless
``--weights``) runs on every frame and the columns ``detector_boxes``, ``detector_box_mask``,
``detector_box_class``, ``detector_box_score`` (as the env's observation) and
``detector_relevant`` (the detections that match a ``gt_relevant`` box of the same class at IoU
0.5 or more: the expert's relevant object as the detector sees it) are added. Each shard is
replaced atomically (copied with the columns, then renamed over), and stamped with the weights'
SHA-256: a rerun after an interruption labels only the shards not yet labelled with these
weights, and one with other weights labels them all again.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from ocdrive_agents import cli
from ocdrive_agents.console import add_verbosity, get_logger
from ocdrive_agents.data.manifest import read_manifest
from ocdrive_agents.data.shards import DatasetError, copy_shard
from ocdrive_env.sensors.detector_eval import box_iou
from ocdrive_env.sensors.learned_detector import LearnedDetector, LearnedDetectorConfig
from ocdrive_env.spec import MAX_BOXES

from .frames import GT_FIELDS

log = get_logger("label")

STAMP = "detector_weights_sha256"
BATCH = 64


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def detector_columns(detector: LearnedDetector, images: np.ndarray, gt_boxes: np.ndarray, gt_class: np.ndarray,
                     gt_relevant: np.ndarray | None) -> dict[str, np.ndarray]:
    """The ``detector_*`` columns of frames ``images uint8[N, H, W, 3]``."""
    n, K = len(images), MAX_BOXES
    out = {"detector_boxes": np.zeros((n, K, 4), np.float32), "detector_box_mask": np.zeros((n, K), np.uint8),
           "detector_box_class": np.zeros((n, K), np.uint8), "detector_box_score": np.zeros((n, K), np.float32)}
    if gt_relevant is not None:
        out["detector_relevant"] = np.zeros((n, K), np.uint8)
    for s in range(0, n, BATCH):
        for i, det in enumerate(detector.detect_batch(images[s:s + BATCH]), start=s):
            p = det.padded(K)
            out["detector_boxes"][i] = p["boxes"]
            out["detector_box_mask"][i] = p["box_mask"]
            out["detector_box_class"][i] = p["box_class"]
            out["detector_box_score"][i] = p["box_score"]
            if gt_relevant is not None and len(det) and gt_relevant[i].any():
                rows = np.flatnonzero(gt_relevant[i])
                iou = box_iou(det.boxes, gt_boxes[i, rows])
                same = det.box_class[:, None] == gt_class[i, rows][None, :]
                hit = ((iou >= 0.5) & same).any(axis=1)
                out["detector_relevant"][i, :len(det)] = hit[:K]
    return out


def label(directory: str, weights: str | None) -> tuple[int, int]:
    """Label every shard of the dataset ``directory`` not yet labelled with these weights;
    returns ``(shards labelled, shards already labelled)``."""
    manifest = read_manifest(directory)          # not open_dataset: a half-labelled dataset is one to finish
    if not manifest.get("complete"):
        raise DatasetError(f"{directory} is not a complete collection; finish it with python -m ocdrive_agents.collect "
                           "--resume first")
    detector = LearnedDetector(LearnedDetectorConfig(weights=weights))
    digest = _sha256(detector.meta["path"])
    files = [Path(directory) / s["file"] for s in manifest["shards"]]
    done = skipped = 0
    for path in files:
        try:
            f = h5py.File(path, "r", locking=False)
        except OSError as exc:
            raise DatasetError(f"shard {path} cannot be opened ({exc}); collect the dataset again") from None
        with f:
            missing = [k for k in GT_FIELDS if k not in f.get("frames", {})]
            if missing:
                raise DatasetError(f"shard {path} has no {', '.join(missing)}: not a dataset of camera frames and "
                                   "boxes; give one made by python -m ocdrive_agents.collect")
            if f.attrs.get(STAMP) == digest and "detector_boxes" in f["frames"]:
                skipped += 1
                continue
            fr = f["frames"]
            has_rel = "gt_relevant" in fr
            images, gt_boxes, gt_class = fr["image"][()], fr["gt_boxes"][()], fr["gt_box_class"][()]
            gt_rel = fr["gt_relevant"][()] if has_rel else None
        t = time.perf_counter()
        cols = detector_columns(detector, images, gt_boxes, gt_class, gt_rel)
        copy_shard(path, path, cols, {STAMP: digest})
        done += 1
        log.info("labelled %s (%d frames) in %.1f s", path.name, len(images), time.perf_counter() - t)
    return done, skipped


def build_parser() -> argparse.ArgumentParser:
    p = cli.Parser(prog="python -m ocdrive_agents.perception.label", description=__doc__.split("\n\n")[0],
                   formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="datasets to label (changed in place)")
    p.add_argument("--weights", default=None, metavar="FILE", help="detector weights (default: the shipped ones)")
    add_verbosity(p)
    return p


def _run(args: argparse.Namespace) -> int:
    for d in args.data:
        done, skipped = label(d, args.weights)
        print(f"{d}: {done} shards labelled with the learned detector's boxes, {skipped} already were")
    return cli.EXIT_OK


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return cli.run_main(build_parser(), argv, _run,
                        interrupted=lambda a: "interrupted: the shards labelled so far are kept; rerun the same "
                                              "command to label the rest")


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["label", "detector_columns", "main", "DatasetError"]
