"""``ocdrive-train-detector``, or ``python -m ocdrive_agents.train_detector``: train the learned
detector of ``boxes="detector"`` on collected datasets' frames and ground-truth boxes.

Reads every ``--every``-th frame of each ``--data`` dataset (towns and highway; episodes split
into training and validation, :mod:`ocdrive_agents.perception.frames`), trains the
:class:`~ocdrive_env.sensors.learned_detector.CenterNet` with CenterNet's loss
(:mod:`ocdrive_agents.perception.targets`; AdamW, cosine learning rate, random horizontal
flips and brightness / contrast changes, so that day and evening look alike to it) for
``--steps`` batches, then picks the score threshold that maximises F1 on objects of at least
8 px on the validation frames, and writes to ``--out``:

* ``model.safetensors``: the weights the env loads (``LearnedDetectorConfig(weights=...)``;
  copy it to ``ocdrive_env/sensors/weights/detector.safetensors`` to ship it), with the
  architecture, the threshold and the settings in its metadata;
* ``detector.json``: the command line, the data, the validation figures, the time taken;
* ``log.csv``: the loss every ``--log-every`` steps;
* ``resume.safetensors``: the resume state, written atomically every ``--save-every`` steps
  and when interrupted. Rerun the same command with ``--resume`` to go on from it; batches
  are drawn from ``(seed, step)``, so a resumed run trains on the same batches as one that
  was never stopped.

Exit codes as every command's (:mod:`ocdrive_agents.cli`): 130 when interrupted (the resume
state is saved).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from ocdrive_agents import cli
from ocdrive_agents.console import add_verbosity, get_logger
from ocdrive_agents.files import atomic_write, atomic_write_text, write_json
from ocdrive_env.errors import OCDriveError
from ocdrive_env.sensors.detector_eval import evaluate
from ocdrive_env.sensors.learned_detector import WEIGHTS_FORMAT, build_model, decode
from ocdrive_env.spec import MAX_BOXES

from .frames import Frames, read_split
from .targets import centernet_loss, flip_boxes, render_targets

log = get_logger("train_detector")

RESUME_FILE = "resume.safetensors"
WEIGHTS_FILE = "model.safetensors"
REPORT_FILE = "detector.json"
LOG_FILE = "log.csv"
OUT_FILES = (RESUME_FILE, WEIGHTS_FILE, REPORT_FILE, LOG_FILE)
THRESHOLDS = tuple(round(t, 2) for t in np.arange(0.15, 0.71, 0.05))
SETTINGS = ("data", "steps", "batch", "lr", "every", "val_fraction", "seed", "width", "neck")


class TrainDetectorError(OCDriveError):
    """The detector's training cannot go on (bad data, an --out that holds something else)."""


# ------------------------------------------------------------------------------ weights file
def save_weights(path: Path, model: torch.nn.Module, score_threshold: float, settings: dict) -> Path:
    """Write the env's weights file (safetensors; metadata: format, architecture, threshold, settings)."""
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    meta = {"format": WEIGHTS_FORMAT, "arch": json.dumps({"width": list(model.width), "neck": model.neck_channels}),
            "score_threshold": f"{score_threshold:g}", "settings": json.dumps(settings)}
    return atomic_write(path, lambda tmp: save_file(state, str(tmp), metadata=meta))


def _save_resume(out: Path, model, opt, step: int, settings: dict, seconds: float) -> None:
    tensors = {f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    for pid, st in opt.state_dict()["state"].items():
        for name, v in st.items():
            tensors[f"optim.{pid}.{name}"] = (v if torch.is_tensor(v) else torch.tensor(v)).contiguous().clone()
    meta = {"format": "ocdrive-detector-resume", "step": str(step), "settings": json.dumps(settings),
            "seconds": f"{seconds:.1f}", "param_groups": json.dumps(opt.state_dict()["param_groups"])}
    atomic_write(out / RESUME_FILE, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


def _load_resume(out: Path, model, opt, settings: dict) -> tuple[int, float]:
    path = out / RESUME_FILE
    try:
        with safe_open(str(path), "pt") as f:
            meta = dict(f.metadata() or {})
        tensors = load_file(str(path))
        if meta.get("format") != "ocdrive-detector-resume":
            raise ValueError("not a detector's resume state")
        saved = json.loads(meta["settings"])
    except (SafetensorError, OSError, ValueError, KeyError) as exc:
        raise TrainDetectorError(f"{path} cannot be resumed from ({exc}); start again with --overwrite") from None
    diff = [k for k in SETTINGS if saved.get(k) != settings.get(k)]
    if diff:
        raise TrainDetectorError(f"--resume with other settings than the run in {out} ({', '.join(diff)} differ); "
                                 "give the same flags, or --overwrite")
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return int(meta["step"]), float(meta.get("seconds", 0.0))


# ------------------------------------------------------------------------------ training
def _batch(frames: Frames, idx: np.ndarray, rng: np.random.Generator, augment: bool):
    img = frames.image[idx]
    boxes, mask, cls = frames.boxes[idx], frames.mask[idx], frames.cls[idx]
    H, W = img.shape[1:3]
    x = torch.from_numpy(img).permute(0, 3, 1, 2).float().div_(255.0)
    if augment:
        flip = rng.random(len(idx)) < 0.5
        if flip.any():
            x[torch.from_numpy(flip)] = x[torch.from_numpy(flip)].flip(-1)
            boxes = boxes.copy()
            boxes[flip] = flip_boxes(boxes[flip], W)
        gain = torch.from_numpy(rng.uniform(0.6, 1.3, (len(idx), 1, 1, 1)).astype(np.float32))
        bias = torch.from_numpy(rng.uniform(-0.08, 0.08, (len(idx), 1, 1, 1)).astype(np.float32))
        x = (x * gain + bias).clamp_(0.0, 1.0)
    t = {k: torch.from_numpy(v) for k, v in render_targets(boxes, mask, cls, (H, W)).items()}
    return x, t


def predict(model, images: np.ndarray, threshold: float, batch: int = 64) -> list[dict]:
    """Detections of ``images`` as :func:`~ocdrive_env.sensors.detector_eval.evaluate` frames."""
    model.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(images), batch):
            x = torch.from_numpy(images[s:s + batch]).permute(0, 3, 1, 2).float().div_(255.0)
            for b, c, sc in decode(*model(x), images.shape[1:3], threshold, MAX_BOXES):
                out.append({"boxes": b, "box_class": c, "box_score": sc})
    return out


def gt_frames(frames: Frames) -> list[dict]:
    return [{"boxes": frames.boxes[i], "box_mask": frames.mask[i], "box_class": frames.cls[i]}
            for i in range(len(frames))]


def _f1_at_least_8px(res: dict) -> float:
    tp = res["medium"]["tp"] + res["large"]["tp"]
    n_gt = res["medium"]["n_gt"] + res["large"]["n_gt"]
    n_det = res["medium"]["n_det"] + res["large"]["n_det"]
    return 2 * tp / max(n_gt + n_det, 1)


def choose_threshold(model, val: Frames) -> tuple[float, dict]:
    """The score threshold of :data:`THRESHOLDS` with the best F1 on objects of at least 8 px."""
    dets = predict(model, val.image, min(THRESHOLDS))
    gts = gt_frames(val)
    best = None
    for t in THRESHOLDS:
        kept = [{k: v[d["box_score"] >= t] for k, v in d.items()} for d in dets]
        res = evaluate(gts, kept)
        f1 = _f1_at_least_8px(res)
        if best is None or f1 > best[0]:
            best = (f1, t, res)
    return best[1], best[2]


def train(args: argparse.Namespace) -> int:
    out = Path(args.out)
    torch.set_num_threads(args.threads)
    settings = {"data": [str(Path(d)) for d in args.data], "steps": args.steps, "batch": args.batch, "lr": args.lr,
                "every": args.every, "val_fraction": args.val_fraction, "seed": args.seed,
                "width": list(args.width), "neck": args.neck}
    existing = [p for p in out.iterdir()] if out.is_dir() else []
    if existing and not (args.resume or args.overwrite):
        raise cli.UsageError(f"--out {out} is not empty; add --resume to go on from its state or --overwrite to "
                             "start again")
    if existing and args.resume and not (out / RESUME_FILE).exists():
        raise TrainDetectorError(f"--resume: {out} holds no {RESUME_FILE}; start with --overwrite")
    if existing and args.overwrite:
        foreign = [p.name for p in existing if p.name not in OUT_FILES and not p.name.endswith(".tmp")]
        if foreign:
            raise TrainDetectorError(f"--overwrite: {out} holds files train_detector did not write "
                                     f"({', '.join(sorted(foreign)[:3])}); give another --out")
        for p in existing:
            p.unlink()
    t_read = time.perf_counter()
    tr, va, described = read_split(args.data, args.every, args.val_fraction, args.seed)
    if len(tr) < args.batch:
        raise TrainDetectorError(f"{len(tr)} training frames in {', '.join(args.data)} with --every {args.every}: "
                                 f"fewer than one batch of {args.batch}")
    log.info("read %d training and %d validation frames from %d datasets in %.1f s", len(tr), len(va),
             len(described), time.perf_counter() - t_read)
    torch.manual_seed(args.seed)
    model = build_model(tuple(args.width), args.neck)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    out.mkdir(parents=True, exist_ok=True)
    step, seconds = (_load_resume(out, model, opt, settings) if args.resume and (out / RESUME_FILE).exists()
                     else (0, 0.0))
    if step:
        log.info("resumed at step %d of %d", step, args.steps)
    warm = min(200, args.steps // 10 + 1)
    lr_at = lambda s: args.lr * min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * s / args.steps))
    logf = out / LOG_FILE
    if not logf.exists():
        atomic_write_text(logf, "step,loss,focal,size,offset,lr,seconds\n")
    t0 = time.perf_counter() - seconds
    model.train()
    run = 0.0
    before = None          # the state before the step in progress: an interrupt mid-step goes back to it
    try:
        while step < args.steps:
            before = (copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict()))
            rng = np.random.default_rng([args.seed, step])
            idx = rng.integers(0, len(tr), args.batch)
            x, t = _batch(tr, idx, rng, augment=True)
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            loss, parts = centernet_loss(model(x), t)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            before = None
            run = 0.9 * run + 0.1 * float(loss.detach()) if step > 1 else float(loss.detach())
            if step % args.log_every == 0 or step == args.steps:
                with open(logf, "a") as f:
                    f.write(f"{step},{float(loss.detach()):.5f},{parts['focal']:.5f},{parts['size']:.5f},"
                            f"{parts['offset']:.5f},{lr_at(step - 1):.6f},{time.perf_counter() - t0:.1f}\n")
                log.info("step %d/%d loss %.3f (focal %.3f size %.3f offset %.3f) %.0f s", step, args.steps, run,
                         parts["focal"], parts["size"], parts["offset"], time.perf_counter() - t0)
            if step % args.save_every == 0 and step < args.steps:
                _save_resume(out, model, opt, step, settings, time.perf_counter() - t0)
    except KeyboardInterrupt:
        if before is not None:         # the forward pass may have moved BatchNorm's statistics, the step the weights
            model.load_state_dict(before[0])
            opt.load_state_dict(before[1])
        _save_resume(out, model, opt, step, settings, time.perf_counter() - t0)
        raise
    _save_resume(out, model, opt, step, settings, time.perf_counter() - t0)
    train_s = time.perf_counter() - t0
    threshold, val = choose_threshold(model, va)
    save_weights(out / WEIGHTS_FILE, model, threshold, settings)
    command = "python -m ocdrive_agents.train_detector " + " ".join(shlex.quote(a) for a in args.argv)
    write_json(out / REPORT_FILE, {
        cli.COMMAND_LINE_KEY: command, "settings": settings, "data": described, "train_frames": len(tr), "val_frames": len(va),
        "parameters": int(sum(p.numel() for p in model.parameters())), "train_seconds": round(train_s, 1),
        "threads": args.threads, "score_threshold": threshold,
        "val": {k: val[k] for k in ("small", "medium", "large", "all", "by_class")},
        "torch": torch.__version__})
    print(f"trained the detector for {step} steps in {train_s / 60:.1f} min; threshold {threshold:g}, validation "
          f"recall {val['all']['recall']:.3f} precision {val['all']['precision']:.3f} "
          f"(>= 8 px: F1 {_f1_at_least_8px(val):.3f}) -> {out / WEIGHTS_FILE}")
    return cli.EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = cli.Parser(prog="python -m ocdrive_agents.train_detector", description=__doc__.split("\n\n")[0],
                   formatter_class=argparse.RawDescriptionHelpFormatter,
                   epilog="Exit codes: 0 done, 1 error (message on stderr), 2 bad arguments, 130 interrupted "
                          "(the resume state is saved; rerun with --resume).")
    p.add_argument("--data", nargs="+", required=True, metavar="DIR",
                   help="datasets made by python -m ocdrive_agents.collect (e.g. a town's and the highway's)")
    p.add_argument("--out", required=True, metavar="DIR", help="where the weights, the report and the resume state go")
    p.add_argument("--steps", type=cli.bounded_int(1, 10 ** 7), default=6000, help="batches to train (default 6000)")
    p.add_argument("--batch", type=cli.bounded_int(1, 4096), default=32, help="frames a batch (default 32)")
    p.add_argument("--lr", type=cli.number(1e-6, 1.0, "a learning rate"), default=3e-3,
                   help="peak learning rate of AdamW (default 3e-3)")
    p.add_argument("--every", type=cli.bounded_int(1, 10 ** 6), default=3,
                   help="read every N-th frame of each dataset (default 3)")
    p.add_argument("--val-fraction", type=cli.number(0.0, 0.9, "a fraction", low_open=True), default=0.1,
                   help="share of each dataset's episodes held out for validation (default 0.1)")
    p.add_argument("--seed", type=cli.seed, default=0, help="seed of the weights and the batches (default 0)")
    p.add_argument("--width", type=cli.positive_int, nargs=4, default=(16, 32, 48, 64), metavar="C",
                   help="channels of the four stages (default 16 32 48 64)")
    p.add_argument("--neck", type=cli.positive_int, default=48, help="channels of the neck and heads (default 48)")
    p.add_argument("--threads", type=cli.bounded_int(1, 256), default=1, help="torch threads (default 1)")
    p.add_argument("--log-every", type=cli.positive_int, default=50, help="steps between log lines (default 50)")
    p.add_argument("--save-every", type=cli.positive_int, default=250,
                   help="steps between resume states (default 250)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="go on from the resume state in --out")
    g.add_argument("--overwrite", action="store_true", help="delete what an earlier run left in --out first")
    add_verbosity(p)
    return p


def _interrupted(args: argparse.Namespace) -> str:
    return f"interrupted: the resume state is in {args.out}; rerun the same command with --resume to go on"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)

    def run(args: argparse.Namespace) -> int:
        args.argv = argv
        return train(args)

    return cli.run_main(build_parser(), argv, run, interrupted=_interrupted)
