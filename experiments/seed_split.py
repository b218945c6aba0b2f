"""How much training seeds of one model disagree, with the validation split fixed across seeds
(``--split-seed 0``, the default) against one split per seed (``--split-seed seed``, how runs split
before), offline: the same model trained on the same data fraction with each seed in each mode,
every run scored on the same held-out-town frames (action loss and accuracy). A quick check of
what the study's seed table measures closed loop.

    python -m experiments.seed_split --data data/urban --test data/urban-test --out runs/seed-split

Runs already trained in ``--out`` are reused; the table goes to stdout and ``seed_split.json``.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from ocdrive_agents.cli import Parser, fraction, positive_int, run_main
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.files import write_json
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.training.config import TrainConfig
from ocdrive_agents.training.frames import InMemoryFrames
from ocdrive_agents.training.rundir import SUMMARY_FILE
from ocdrive_agents.training.train import train
from ocdrive_agents.training.validation import evaluate

MODES = {"fixed": 0, "per-seed": None}
"""``split_seed`` of each mode: one split for every seed, or each seed its own."""


def run(data: Path, test: Path, out: Path, model: str, data_fraction: float, epochs: int, seeds: list[int]) -> dict:
    tds = open_dataset(test)
    store = InMemoryFrames(tds, tds.indices(drop_flagged=True), "gt")
    doc = {"model": model, "data": str(data), "test": str(test), "test_frames": store.n,
           "data_fraction": data_fraction, "epochs": epochs, "seeds": seeds, "modes": {}}
    for mode, split_seed in MODES.items():
        rows = []
        for s in seeds:
            cfg = TrainConfig(model=model, epochs=epochs, seed=s, split_seed=split_seed, data_fraction=data_fraction)
            run_dir = out / f"{mode}-seed{s}"
            if not (run_dir / SUMMARY_FILE).exists():
                train(cfg, data, run_dir, overwrite=True, progress=False, echo=lambda *a: None)
            net, _ = load_checkpoint(run_dir)
            r = evaluate(net, store)
            rows.append({"seed": s, "test_loss": r["loss"], "test_accuracy": r["accuracy"]})
            print(f"{mode:8s} seed {s}: test loss {r['loss']:.4f}, accuracy {r['accuracy']:.4f}", flush=True)
        losses = [r["test_loss"] for r in rows]
        doc["modes"][mode] = {"runs": rows, "mean_loss": statistics.mean(losses),
                              "sd_loss": statistics.stdev(losses) if len(losses) > 1 else 0.0,
                              "range_loss": max(losses) - min(losses)}
    for mode, m in doc["modes"].items():
        print(f"{mode:8s}: test loss {m['mean_loss']:.4f}, sd between seeds {m['sd_loss']:.4f}, "
              f"range {m['range_loss']:.4f}")
    write_json(out / "seed_split.json", doc)
    return doc


def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.seed_split", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="training dataset (collect --locations train)")
    ap.add_argument("--test", type=Path, required=True, help="held-out dataset (collect --locations test)")
    ap.add_argument("--out", type=Path, required=True, help="folder of the runs and seed_split.json")
    ap.add_argument("--model", choices=MODEL_NAMES, default="sparse")
    ap.add_argument("--data-fraction", type=fraction, default=0.1, help="of the training episodes (default 0.1)")
    ap.add_argument("--epochs", type=positive_int, default=2)
    ap.add_argument("--seeds", type=lambda t: [int(x) for x in t.split(",")], default=[0, 1, 2])
    return ap


def _run(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    run(args.data, args.test, args.out, args.model, args.data_fraction, args.epochs, args.seeds)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["MODES", "run", "main"]
