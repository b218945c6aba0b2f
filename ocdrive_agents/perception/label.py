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
0.5 or more: the expert's relevant object as the detector sees it; :func:`detector_relevant`) are
added (:data:`DETECTOR_FIELDS`). Each frame is detected alone, as the env detects it, so the
columns are exactly the boxes an env with ``boxes="detector"`` observes for that image (a batch of
frames in one forward pass differs from that in the last bits of the floats). DAgger rounds with
the detector record the same columns as they drive (:mod:`ocdrive_agents.dagger.mixture`). Each shard is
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
"""Root attribute of a labelled shard: the SHA-256 of the detector weights its columns come from."""

DETECTOR_FIELDS: dict[str, tuple[str, tuple]] = {
    "detector_boxes": ("float32", ("K", 4)),
    "detector_box_mask": ("uint8", ("K",)),
    "detector_box_class": ("uint8", ("K",)),
    "detector_box_score": ("float32", ("K",)),
    "detector_relevant": ("uint8", ("K",)),
}
"""The columns a labelled dataset has (as :data:`~ocdrive_agents.data.episodes.FRAME_FIELDS`
writes them: dtype, per-frame shape with ``K`` the box slots); ``detector_relevant`` only where
the dataset has ``gt_relevant``."""


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def weights_digest(detector: LearnedDetector) -> str:
    """The SHA-256 of the weights file ``detector`` was loaded from (what :data:`STAMP` records)."""
    return _sha256(detector.meta["path"])


def shard_stamp(path: str | Path) -> str | None:
    """The :data:`STAMP` of the shard ``path`` (None: never labelled)."""
    with h5py.File(path, "r", locking=False) as f:
        stamp = f.attrs.get(STAMP)
    return None if stamp is None else str(stamp)


def detector_relevant(boxes: np.ndarray, box_mask: np.ndarray, box_class: np.ndarray, gt_boxes: np.ndarray,
                      gt_class: np.ndarray, gt_relevant: np.ndarray) -> np.ndarray:
    """``uint8[K]``: the detections of one frame (its padded ``boxes``, ``box_mask``, ``box_class``
    as the observation has them) that match a ``gt_relevant`` row of the same class at IoU 0.5 or more."""
    out = np.zeros(MAX_BOXES, np.uint8)
    n = int(np.count_nonzero(box_mask))
    if n and np.any(gt_relevant):
        rows = np.flatnonzero(gt_relevant)
        iou = box_iou(np.asarray(boxes)[:n], np.asarray(gt_boxes)[rows])
        same = np.asarray(box_class)[:n, None].astype(np.int64) == np.asarray(gt_class)[rows][None, :].astype(np.int64)
        out[:n] = ((iou >= 0.5) & same).any(axis=1)
    return out


def detector_columns(detector: LearnedDetector, images: np.ndarray, gt_boxes: np.ndarray, gt_class: np.ndarray,
                     gt_relevant: np.ndarray | None) -> dict[str, np.ndarray]:
    """The ``detector_*`` columns of frames ``images uint8[N, H, W, 3]``: each frame detected
    alone (:meth:`~ocdrive_env.sensors.learned_detector.LearnedDetector.detect`, as the env does)."""
    n, K = len(images), MAX_BOXES
    out = {name: np.zeros((n,) + tuple(K if d == "K" else d for d in shape), dtype)
           for name, (dtype, shape) in DETECTOR_FIELDS.items() if name != "detector_relevant" or gt_relevant is not None}
    for i in range(n):
        p = detector.detect(images[i]).padded(K)
        out["detector_boxes"][i] = p["boxes"]
        out["detector_box_mask"][i] = p["box_mask"]
        out["detector_box_class"][i] = p["box_class"]
        out["detector_box_score"][i] = p["box_score"]
        if gt_relevant is not None:
            out["detector_relevant"][i] = detector_relevant(p["boxes"], p["box_mask"], p["box_class"], gt_boxes[i],
                                                            gt_class[i], gt_relevant[i])
    return out


def label(directory: str, weights: str | None) -> tuple[int, int]:
    """Label every shard of the dataset ``directory`` not yet labelled with these weights;
    returns ``(shards labelled, shards already labelled)``."""
    manifest = read_manifest(directory)          # not open_dataset: a half-labelled dataset is one to finish
    if not manifest.get("complete"):
        raise DatasetError(f"{directory} is not a complete collection; finish it with python -m ocdrive_agents.collect "
                           "--resume first")
    detector = LearnedDetector(LearnedDetectorConfig(weights=weights))
    digest = weights_digest(detector)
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


__all__ = ["label", "detector_columns", "detector_relevant", "shard_stamp", "weights_digest", "main", "DatasetError",
           "DETECTOR_FIELDS", "STAMP"]
