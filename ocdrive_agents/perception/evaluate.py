"""``python -m ocdrive_agents.perception.evaluate``: the learned detector's quality beside the
``noisy`` stream's, measured like a detector's, and its per-frame cost.

For each ``--data`` dataset (collected with ``--locations test`` for held-out towns or the
highway: frames the detector never saw), every ``--every``-th frame is scored against its
ground-truth boxes with :func:`~ocdrive_env.sensors.detector_eval.evaluate` (IoU 0.5, the size
buckets of 8 and 24 px): the learned detector (``boxes="detector"``, run here on the stored
image, as the env runs it) and the ``noisy`` stream the dataset recorded for the same frames.
Recall and precision are at each stream's operating point (the learned detector's score
threshold, the noisy detector's own); AP is of the learned detector's output at a score
threshold of :data:`AP_THRESHOLD` (the noisy stream's AP is of what it outputs, already cut at
its threshold). Frames are also split by time of day (day before 17:00, evening after: the
sun is low and the image dark and warm from then on). A collected dataset draws its hours in
8:00-19:00, so few of its frames are evening ones: ``--evening-hours 18,19`` also drives the
expert live through every held-out town at each of those hours (``--evening-s`` seconds each)
and scores the learned and the noisy detector on those frames (the ``evening`` entry).

Writes ``--out/results.json`` (every figure) and ``results.md`` (its tables), and prints the tables. ``--time N`` also measures
the detector's cost on N frames, one frame at a time on one thread, and in batches.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from ocdrive_agents import cli
from ocdrive_agents.console import add_verbosity, get_logger
from ocdrive_agents.files import atomic_write_text, write_json
from ocdrive_env.sensors.detector_eval import evaluate, format_class_table, format_table
from ocdrive_env.expert import Expert
from ocdrive_env.locations import held_out_locations
from ocdrive_env.sensors.learned_detector import LearnedDetector, LearnedDetectorConfig
from ocdrive_env.spec import ENV_SCENES

from .frames import GT_FIELDS, NOISY_FIELDS, open_checked

log = get_logger("perception")

AP_THRESHOLD = 0.05
EVENING_H = 17.0
BATCH = 8


def _kept(det, threshold: float) -> dict:
    s = det.box_score >= threshold
    return {"boxes": det.boxes[s], "box_class": det.box_class[s], "box_score": det.box_score[s]}


def score_learned(detector: LearnedDetector, images: np.ndarray, gts: list) -> tuple[list[dict], dict]:
    """``(detections at the operating threshold, their evaluate() result)``, the AP entries of
    the result from the same run at :data:`AP_THRESHOLD`."""
    low = LearnedDetector(LearnedDetectorConfig(weights=detector.meta["path"], score_threshold=AP_THRESHOLD,
                                                nms_iou=detector.config.nms_iou))
    raw = []
    for s in range(0, len(images), 64):
        raw.extend(low.detect_batch(images[s:s + 64]))
    learned = [_kept(d, detector.score_threshold) for d in raw]
    res, res_ap = evaluate(gts, learned), evaluate(gts, [_kept(d, AP_THRESHOLD) for d in raw])
    for name, per in res["by_class_size"].items():
        for b, r in per.items():
            r["ap"] = res_ap["by_class_size"][name][b]["ap"]
        res["by_class"][name]["ap"] = res_ap["by_class"][name]["ap"]
    res["ap"] = res_ap["ap"]
    return learned, res


def score_dataset(directory: str, detector: LearnedDetector, every: int) -> dict:
    """The figures of one dataset (see the module docstring)."""
    ds = open_checked(directory, GT_FIELDS + NOISY_FIELDS + ("time_of_day_h",))
    idx = np.arange(0, len(ds), every)
    g = ds.get(idx, GT_FIELDS + NOISY_FIELDS + ("time_of_day_h",))
    gts = [{"boxes": g["gt_boxes"][i], "box_mask": g["gt_box_mask"][i], "box_class": g["gt_box_class"][i]}
           for i in range(len(idx))]
    noisy = [{"boxes": g["noisy_boxes"][i], "box_mask": g["noisy_box_mask"][i], "box_class": g["noisy_box_class"][i],
              "box_score": g["noisy_box_score"][i]} for i in range(len(idx))]
    op = detector.score_threshold
    learned, res_det = score_learned(detector, g["image"], gts)
    res_noisy = evaluate(gts, noisy)
    tod = g["time_of_day_h"]
    by_time = {}
    for part, sel in (("before 17 h", tod < EVENING_H), ("17 h or later", tod >= EVENING_H)):
        sel = np.flatnonzero(sel)
        if len(sel):
            by_time[part] = {"frames": int(len(sel)),
                             "detector": _at_least_8px(evaluate([gts[i] for i in sel], [learned[i] for i in sel])),
                             "noisy": _at_least_8px(evaluate([gts[i] for i in sel], [noisy[i] for i in sel]))}
    out = {"directory": str(directory), "env_id": ds.manifest.get("env_id"), "locations": ds.manifest.get("locations"),
           "seed": ds.manifest.get("seed"), "frames": int(len(idx)), "episodes": int(len(ds.episodes)),
           "detector": res_det, "noisy": res_noisy, "by_time_of_day": by_time,
           "score_threshold": op, "ap_threshold": AP_THRESHOLD}
    ds.close()
    return out


def _at_least_8px(res: dict) -> dict:
    tp = res["medium"]["tp"] + res["large"]["tp"]
    n_gt = res["medium"]["n_gt"] + res["large"]["n_gt"]
    n_det = res["medium"]["n_det"] + res["large"]["n_det"]
    return {"n_gt": n_gt, "tp": tp, "n_det": n_det, "recall": tp / n_gt if n_gt else float("nan"),
            "precision": tp / n_det if n_det else float("nan")}


def evening_frames(hours: tuple[float, ...], seconds: float, seed: int, every: int = 2) -> dict:
    """Frames of the expert driving every held-out town at each of ``hours``: images and both
    recorded box streams (as a dataset would store them), every ``every``-th frame."""
    import ocdrive_env  # noqa: F401

    out = {"image": [], "gt": [], "noisy": []}
    env = gym.make("OCDrive-Urban-v0", action_mode="continuous", episode_s=seconds)
    expert = Expert()
    for h in hours:
        for k, loc in enumerate(held_out_locations(ENV_SCENES["OCDrive-Urban-v0"])):
            obs, _ = env.reset(seed=seed + k, options={"location": loc.split("/")[-1],
                                                       "config": {"time_of_day_h": float(h)}})
            expert.reset(env.unwrapped, seed=seed + k)
            t, done = 0, False
            while not done:
                if t % every == 0:
                    st = env.unwrapped.box_streams(("gt", "noisy"))
                    out["image"].append(obs["image"])
                    out["gt"].append(st["gt"])
                    out["noisy"].append(st["noisy"])
                cmd = np.clip(expert.command(env.unwrapped.world), [0, -1, 0], [1, 1, 1]).astype(np.float32)
                obs, _, term, trunc, _ = env.step(cmd)
                done, t = term or trunc, t + 1
    return out


def score_evening(detector: LearnedDetector, hours: tuple[float, ...], seconds: float, seed: int) -> dict:
    """The ``evening`` entry: the streams' figures on :func:`evening_frames`."""
    fr = evening_frames(hours, seconds, seed)
    images = np.stack(fr["image"])
    _, res_det = score_learned(detector, images, fr["gt"])
    res_noisy = evaluate(fr["gt"], fr["noisy"])
    return {"hours": list(hours), "seconds": seconds, "seed": seed, "frames": int(len(images)),
            "locations": held_out_locations("urban"), "detector": res_det, "noisy": res_noisy,
            ">=8px": {"detector": _at_least_8px(res_det), "noisy": _at_least_8px(res_noisy)}}


def time_detector(detector: LearnedDetector, images: np.ndarray, n: int) -> dict:
    """Milliseconds a frame: one frame at a time (median, 10th and 90th percentiles) and in
    batches of :data:`BATCH`, with the machine's load average (other processes share its cores)."""
    images = images[:n]
    for im in images[:10]:
        detector.detect(im)
    single = []
    for im in images:
        t = time.perf_counter()
        detector.detect(im)
        single.append(time.perf_counter() - t)
    t = time.perf_counter()
    for s in range(0, len(images), BATCH):
        detector.detect_batch(images[s:s + BATCH])
    batched = (time.perf_counter() - t) / len(images)
    return {"frames": int(len(images)), "threads": 1, "single_ms_median": 1e3 * float(np.median(single)),
            "single_ms_p10": 1e3 * float(np.percentile(single, 10)),
            "single_ms_p90": 1e3 * float(np.percentile(single, 90)), "batch": BATCH,
            "batched_ms_per_frame": 1e3 * batched, "load_average_1min": os.getloadavg()[0],
            "cpus": os.cpu_count()}


def _f(x: float) -> str:
    return "-" if x != x else f"{x:.3f}"


def markdown_tables(name: str, res_det: dict, res_noisy: dict) -> str:
    """Per class and size, then per size over the classes: recall, precision and AP50 of both streams."""
    head = ("| class | size | n_gt | detector recall | precision | AP50 | noisy recall | precision | AP50 |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = [f"**{name}**", "", head]
    for c, per in res_det["by_class_size"].items():
        for b, r in per.items():
            n = res_noisy["by_class_size"][c][b]
            if r["n_gt"]:
                rows.append(f"| {c} | {b} | {r['n_gt']} | {_f(r['recall'])} | {_f(r['precision'])} | {_f(r['ap'])} | "
                            f"{_f(n['recall'])} | {_f(n['precision'])} | {_f(n['ap'])} |")
    for b in ("small", "medium", "large", "all"):
        r, n = res_det[b], res_noisy[b]
        rows.append(f"| all classes | {b} | {r['n_gt']} | {_f(r['recall'])} | {_f(r['precision'])} | "
                    f"{_f(res_det['ap'][b])} (mAP) | {_f(n['recall'])} | {_f(n['precision'])} | "
                    f"{_f(res_noisy['ap'][b])} (mAP) |")
    rows.append(f"\nFalse positives per frame: detector {res_det['fp_per_frame']:.2f}, noisy "
                f"{res_noisy['fp_per_frame']:.2f}; mean IoU of true positives: detector {res_det['mean_iou_tp']:.3f}, "
                f"noisy {res_noisy['mean_iou_tp']:.3f}.")
    return "\n".join(rows)


def markdown(results: dict) -> str:
    """``results.md``: every table of a run."""
    out = [f"`{cli.recorded_command_line(results)}`", "", f"Score threshold {results['score_threshold']:g}; IoU 0.5; sizes on "
           "sqrt(box area): small < 8 px <= medium < 24 px <= large.", ""]
    for d in results["datasets"]:
        out += [markdown_tables(f"{d['env_id']}, {d['locations']} locations of {d['directory']} ({d['frames']} frames, "
                                f"{d['episodes']} episodes)", d["detector"], d["noisy"]), ""]
        for part, v in d["by_time_of_day"].items():
            out.append(f"- {part} ({v['frames']} frames), objects >= 8 px: detector recall {_f(v['detector']['recall'])} "
                       f"precision {_f(v['detector']['precision'])}; noisy recall {_f(v['noisy']['recall'])} precision "
                       f"{_f(v['noisy']['precision'])}")
        out.append("")
    if "evening" in results:
        ev = results["evening"]
        out += [markdown_tables(f"Evening: the expert through {', '.join(ev['locations'])} at {ev['hours']} h "
                                f"({ev['frames']} frames)", ev["detector"], ev["noisy"]), ""]
    if "timing" in results:
        t = results["timing"]
        out.append(f"Cost of one frame on one thread ({t['frames']} frames): median {t['single_ms_median']:.2f} ms, "
                   f"10th percentile {t['single_ms_p10']:.2f} ms, 90th {t['single_ms_p90']:.2f} ms; in batches of "
                   f"{t['batch']}: {t['batched_ms_per_frame']:.2f} ms a frame; load average "
                   f"{t['load_average_1min']:.1f} on {t['cpus']} CPUs.")
    return "\n".join(out) + "\n"


def run(args: argparse.Namespace, argv: list[str]) -> int:
    detector = LearnedDetector(LearnedDetectorConfig(weights=args.weights, score_threshold=args.threshold))
    results = {cli.COMMAND_LINE_KEY: "python -m ocdrive_agents.perception.evaluate " + " ".join(argv),
               "weights": detector.meta["path"], "score_threshold": detector.score_threshold, "datasets": []}
    for d in args.data:
        t = time.perf_counter()
        r = score_dataset(d, detector, args.every)
        results["datasets"].append(r)
        print(f"== {d} ({r['env_id']}, {r['frames']} frames) in {time.perf_counter() - t:.0f} s")
        for stream in ("detector", "noisy"):
            print(f"-- {stream}")
            print(format_table(r[stream]))
            print(format_class_table(r[stream]))
        for part, v in r["by_time_of_day"].items():
            print(f"{part} ({v['frames']} frames), >= 8 px: " + "; ".join(
                f"{s} recall {v[s]['recall']:.3f} precision {v[s]['precision']:.3f}" for s in ("detector", "noisy")))
    if args.evening_hours:
        t = time.perf_counter()
        ev = results["evening"] = score_evening(detector, args.evening_hours, args.evening_s, args.seed)
        print(f"== evening: the expert through {len(ev['locations'])} held-out towns at {args.evening_hours} h, "
              f"{ev['frames']} frames, in {time.perf_counter() - t:.0f} s")
        for stream in ("detector", "noisy"):
            print(f"-- {stream}")
            print(format_table(ev[stream]))
            print(format_class_table(ev[stream]))
    if args.time:
        ds = open_checked(args.data[0])
        images = ds.get(np.arange(min(args.time, len(ds))), ["image"])["image"]
        results["timing"] = time_detector(detector, images, args.time)
        print("detector cost: " + json.dumps({k: round(v, 3) if isinstance(v, float) else v
                                             for k, v in results["timing"].items()}))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        write_json(Path(args.out) / "results.json", results)
        atomic_write_text(Path(args.out) / "results.md", markdown(results))
        print(f"wrote {Path(args.out) / 'results.json'} and results.md")
    return cli.EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = cli.Parser(prog="python -m ocdrive_agents.perception.evaluate", description=__doc__.split("\n\n")[0],
                   formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", required=True, metavar="DIR",
                   help="held-out datasets (python -m ocdrive_agents.collect --locations test)")
    p.add_argument("--weights", default=None, metavar="FILE", help="detector weights (default: the shipped ones)")
    p.add_argument("--threshold", type=cli.number(0.0, 1.0, "a score", low_open=True), default=None,
                   help="score threshold (default: the one stored with the weights)")
    p.add_argument("--every", type=cli.positive_int, default=1, help="score every N-th frame (default 1)")
    p.add_argument("--time", type=cli.nonneg_int, default=0, metavar="N",
                   help="also time the detector on N frames (default 0: no timing)")
    p.add_argument("--evening-hours", type=_hours, default=(), metavar="H,H",
                   help="also score frames driven live in the held-out towns at these hours, e.g. 18,19")
    p.add_argument("--evening-s", type=cli.number(1.0, 600.0, "seconds"), default=20.0,
                   help="seconds of driving per town and hour (default 20)")
    p.add_argument("--seed", type=cli.seed, default=0, help="seed of the evening episodes (default 0)")
    p.add_argument("--out", default=None, metavar="DIR", help="write results.json here")
    add_verbosity(p)
    return p


def _hours(text: str) -> tuple[float, ...]:
    try:
        hours = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of hours like 18,19") from None
    if not hours or not all(0.0 <= h <= 24.0 for h in hours):
        raise argparse.ArgumentTypeError(f"{text!r}: give hours of the day in [0, 24], e.g. 18,19")
    return hours


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return cli.run_main(build_parser(), argv, lambda args: run(args, argv))


if __name__ == "__main__":
    raise SystemExit(main())
