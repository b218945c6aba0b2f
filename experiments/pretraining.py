"""What the pretrained backbone changes, paired: ``python -m experiments.pretraining {offline,closed-loop}``.

``closed-loop --scratch EVAL [EVAL ...] --pretrained EVAL [EVAL ...]``: rollout folders
(``python -m ocdrive_agents.rollout --out``) of one model trained from scratch and from the
pretrained backbone, one per training seed in the same order, all driven on the same starts: the
difference of interventions per 100 m pretrained - scratch pooled over the seeds, with the study's
two-level bootstrap over starts and training seeds (:func:`experiments.paired.paired_rate`).

``offline --data DIR --scratch OFFLINE_A --pretrained OFFLINE_B --md table.md``:

``OFFLINE_A`` and ``OFFLINE_B`` are two ``python -m ocdrive_agents.offline`` folders of the same
data, fractions and seed, one with ``--backbone-init scratch`` and one with ``pretrained``. The
offline study reports each model's mean test cross-entropy; here both models of a (model, fraction)
cell are scored again on the *same* test frames (the validation episodes of ``--data`` the study
used, or ``--test-data``) and the difference pretrained - scratch is given with a 95 % bootstrap
interval over the test *episodes* (frames of one episode are not independent). Negative: the
pretrained backbone predicts the expert's future speeds better.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ocdrive_agents import console
from ocdrive_agents.cli import Parser, UsageError, run_main
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.files import atomic_write_text, write_json
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.training.frames import InMemoryFrames, select_frames
from ocdrive_agents.training.objective import batch_tensors, model_inputs, row_losses
from ocdrive_agents.training.offline import RESULTS_FILE, run_dir_of
from ocdrive_agents.training.speedbins import SpeedBins
from ocdrive_agents.training.train import TrainConfig

N_BOOT = 2000
NAMES = {"baseline": "baseline", "pixel_attention": "pixel attention", "dense": "dense object",
         "sparse": "sparse object", "sparse_concat": "sparse object concat", "heuristic": "heuristic selector"}


@torch.no_grad()
def frame_losses(run: Path, store: InMemoryFrames, bins: SpeedBins, batch_size: int = 256) -> np.ndarray:
    """``float64[N]``: the test cross-entropy of the model in ``run`` on each frame of ``store``."""
    model, _ = load_checkpoint(run)
    out = []
    for batch in store.batches(np.arange(store.n), batch_size):
        b = batch_tensors(batch, store.boxes, bins, command=model.config.uses_command)
        o = model(b.image, b.boxes, b.mask, **model_inputs(b))
        out.append(row_losses(o, b, bins, 0.0, 1.0, 1.0).double().numpy())
    return np.concatenate(out)


def paired(a: np.ndarray, b: np.ndarray, episode: np.ndarray, seed: int = 0) -> dict:
    """Mean of ``b - a`` per frame, with a 95 % percentile-bootstrap interval over episodes."""
    eps, inv = np.unique(episode, return_inverse=True)
    d_sum = np.bincount(inv, weights=b - a, minlength=len(eps))
    n = np.bincount(inv, minlength=len(eps)).astype(float)
    idx = np.random.default_rng(seed).integers(0, len(eps), size=(N_BOOT, len(eps)))
    boot = d_sum[idx].sum(1) / n[idx].sum(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"mean": float((b - a).mean()), "ci_low": float(lo), "ci_high": float(hi), "episodes": int(len(eps))}


def compare(data: Path, scratch: Path, pretrained: Path, test_data: Path | None = None) -> dict:
    docs = []
    for folder in (scratch, pretrained):
        try:
            docs.append(json.loads((folder / RESULTS_FILE).read_text()))
        except (OSError, ValueError):
            raise UsageError(f"{folder} holds no readable {RESULTS_FILE}; run python -m ocdrive_agents.offline") from None
    a, b = docs
    for key in ("fractions", "seed", "boxes", "epochs", "bins", "test_set"):
        if a.get(key) != b.get(key):
            raise UsageError(f"the two studies differ in {key}: {a.get(key)!r} and {b.get(key)!r}")
    if a.get("backbone_init", "scratch") != "scratch" or b.get("backbone_init") != "pretrained":
        raise UsageError("give the --backbone-init scratch study as --scratch and the pretrained one as --pretrained")
    bins = SpeedBins(a["bins"]["v_max"], a["bins"]["w_max"])
    if test_data is not None:
        tds = open_dataset(test_data)
        idx, ds = tds.indices(drop_flagged=True), tds
    else:
        ds = open_dataset(data)
        _, idx, _ = select_frames(ds, TrainConfig(model="sparse", boxes=a["boxes"], epochs=a["epochs"], seed=a["seed"],
                                                  target="future", bins=(1.0, 1.0)))
    store = InMemoryFrames(ds, idx, a["boxes"], target="future")
    episode = ds.get(idx, fields=("episode",))["episode"].reshape(-1)
    rows = {}
    for name in a["results"]:
        for frac in a["fractions"]:
            la = frame_losses(run_dir_of(scratch, name, frac, a["seed"], a["seed"]), store, bins)
            lb = frame_losses(run_dir_of(pretrained, name, frac, b["seed"], b["seed"]), store, bins)
            rows.setdefault(name, {})[f"{frac:g}"] = {"scratch": float(la.mean()), "pretrained": float(lb.mean()),
                                                      "difference": paired(la, lb, episode)}
    return {"test_set": a["test_set"], "test_frames": int(store.n), "fractions": a["fractions"],
            "uniform_loss": a["uniform_loss"], "prior_loss": a["prior_loss"], "rows": rows}


def table(doc: dict) -> str:
    fr = doc["fractions"]
    head = "| model | " + " | ".join(f"{f:.0%} scratch | {f:.0%} pretrained | {f:.0%} difference" for f in fr) + " |"
    lines = [head, "|---|" + "---:|---:|---|" * len(fr)]
    for name, cells in doc["rows"].items():
        parts = []
        for f in fr:
            c = cells[f"{f:g}"]
            d = c["difference"]
            mark = "**" if d["ci_high"] < 0 or d["ci_low"] > 0 else ""
            parts.append(f"{c['scratch']:.2f} | {c['pretrained']:.2f} | "
                         f"{mark}{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]{mark}")
        lines.append(f"| {NAMES.get(name, name)} | " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


class _Evaluation:
    """What :func:`experiments.paired.paired_rate` reads of an evaluation: its rollout records."""

    def __init__(self, folder: Path) -> None:
        try:
            self.rollouts = json.loads((Path(folder) / "metrics.json").read_text())["rollouts"]
        except (OSError, ValueError, KeyError):
            raise UsageError(f"{folder} holds no readable metrics.json; give folders of python -m "
                             "ocdrive_agents.rollout") from None


def closed_loop(scratch: list[Path], pretrained: list[Path], scene: str) -> dict:
    """Pretrained minus scratch, interventions per 100 m, pooled over the training seeds given."""
    from experiments.paired import paired_rate

    if len(scratch) != len(pretrained):
        raise UsageError(f"give one scratch and one pretrained evaluation per training seed "
                         f"({len(scratch)} and {len(pretrained)} given)")
    d = paired_rate({"m": [_Evaluation(f) for f in pretrained]}, {"m": [_Evaluation(f) for f in scratch]}, scene)
    if d is None:
        raise UsageError("the evaluations share no start; evaluate them on the same locations, rollouts and seed")
    return d


def build_parser() -> Parser:
    root = Parser(prog="python -m experiments.pretraining", description=__doc__.split("\n\n")[0])
    console.add_verbosity(root)
    sub = root.add_subparsers(dest="what", required=True)
    cl = sub.add_parser("closed-loop", help="rollouts of scratch and pretrained models, pooled over training seeds")
    cl.add_argument("--scratch", type=Path, nargs="+", required=True, metavar="EVAL")
    cl.add_argument("--pretrained", type=Path, nargs="+", required=True, metavar="EVAL")
    cl.add_argument("--scene", default="urban", choices=("urban", "highway"))
    cl.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap = sub.add_parser("offline", help="the offline study's two arms on the same test frames")
    ap.add_argument("--data", type=Path, required=True, help="the offline studies' --data")
    ap.add_argument("--test-data", type=Path, default=None, help="the offline studies' --test-data, if any")
    ap.add_argument("--scratch", type=Path, required=True, help="the --backbone-init scratch study's --out")
    ap.add_argument("--pretrained", type=Path, required=True, help="the --backbone-init pretrained study's --out")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--md", type=Path, default=None, help="also write the table here")
    return root


def _run(args: argparse.Namespace) -> int:
    if args.what == "closed-loop":
        d = closed_loop(args.scratch, args.pretrained, args.scene)
        print(f"{args.scene}: pretrained - scratch {d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}] "
              f"interventions per 100 m ({d['b']:.2f} -> {d['a']:.2f}; {d['starts']} starts, "
              f"{d['seeds'][0]} training seed(s) a side)")
        if args.json:
            write_json(args.json, d, indent=1)
        return 0
    doc = compare(args.data, args.scratch, args.pretrained, args.test_data)
    text = table(doc)
    print(text)
    if args.json:
        write_json(args.json, doc, indent=1)
    if args.md:
        atomic_write_text(args.md, text)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
