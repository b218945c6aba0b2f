"""The offline study (the paper's Table I): ``python -m ocdrive_agents.offline --model all --data data/urban``.

Each model is trained (the BC recipe of :mod:`ocdrive_agents.training.train`, 3 epochs) to predict the
expert's future linear and angular speed over the next 1/3 s as one of 900 joint bins
(:mod:`ocdrive_agents.training.speedbins`), on 5, 10, 25, 50 and 100% of the training episodes, and scored
by the softmax cross-entropy (the paper's "perplexity") on held-out data:

* ``--test-data DIR``: a dataset collected on the *held-out locations*
  (``python -m ocdrive_agents.collect --locations test ...``), the paper's protocol;
* otherwise the validation episodes of ``--data`` (other episodes, but training towns); the
  table says which.

The bin edges are fixed once from the training data's range (all of ``--data``'s training
episodes) and used for every model and fraction. Writes ``offline.json``, ``table.md``,
``table.csv`` and ``offline_loss.png`` (loss against fraction, one line per model) to ``--out``;
each trained model stays in ``--out/<model>-<fraction>/`` (an existing one is reused, so an
interrupted study resumes).

Bring your own data: any directory in the dataset format of :mod:`ocdrive_agents.data.dataset` with
``image``, ``<boxes>_boxes``, ``<boxes>_box_mask``, ``speed`` and ``future_speed`` per frame works
(for dash-cam footage: frames at 12 Hz, the speed from the car, the future speeds from the
logged speed and course; boxes from any detector, mask 0 for empty slots).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from ocdrive_env.errors import OCDriveError

from ocdrive_agents import cli, console
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.files import atomic_write, atomic_write_text, write_json
from ocdrive_agents.names import BOX_STREAMS, LABELS, MODEL_NAMES
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.training.frames import InMemoryFrames, select_frames
from ocdrive_agents.training.speedbins import SpeedBins
from ocdrive_agents.training.train import SUMMARY_FILE, TrainConfig, data_paths, evaluate, train

FRACTIONS = (0.05, 0.1, 0.25, 0.5, 1.0)
RESULTS_FILE = "offline.json"
TABLE_FILE = "table.md"
TABLE_CSV_FILE = "table.csv"
PLOT_FILE = "offline_loss.png"


def parse_models(text: str) -> tuple[str, ...]:
    """``all`` or a comma-separated list of model names (an ``argparse`` type)."""
    names = MODEL_NAMES if text == "all" else tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in MODEL_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown model {bad[0] if bad else text!r}; choose all or some of "
                                         f"{', '.join(MODEL_NAMES)}")
    return names


def _check_targets(ds, what: str) -> None:
    if "future_speed" not in ds.fields:
        raise OCDriveError(f"{what} {_names([src.directory for src in ds.sources])} has no future_speed targets; collect it with "
                           "python -m ocdrive_agents.collect (or add the field, see --help)")


def _names(data) -> str:
    """``--data`` for a table: the directory, or the directories joined by ``+``."""
    return " + ".join(str(d) for d in data_paths(data))


def _test_store(ds, val_idx: np.ndarray, data, test_data, boxes: str) -> tuple[InMemoryFrames, str]:
    """The frames every model is scored on, and how the table names them."""
    if test_data is not None:
        tds = open_dataset(test_data)
        _check_targets(tds, "test dataset")
        store = InMemoryFrames(tds, tds.indices(drop_flagged=True), boxes, target="future")
        name = f"held-out locations ({_names(test_data)})"
    else:
        store = InMemoryFrames(ds, val_idx, boxes, target="future")
        name = f"validation episodes of {_names(data)} (training towns)"
    if store.n == 0:
        raise OCDriveError("the test set has no frames")
    return store, name


def _train_and_score(cfg: TrainConfig, data: Path, run_dir: Path, test_store: InMemoryFrames, bins: SpeedBins,
                     device: str) -> dict:
    """Train ``cfg`` into ``run_dir`` (unless a finished run is there) and score it on ``test_store``."""
    if not (run_dir / SUMMARY_FILE).exists():
        train(cfg, data, run_dir, overwrite=True, progress=False, echo=lambda *a: None, device=device)
    model, _ = load_checkpoint(run_dir)
    r = evaluate(model, test_store, bins=bins)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    return {"test_loss": r["loss"], "test_accuracy": r["accuracy"], "train_frames": summary["split"]["train_frames"]}


def run(models, data, out: Path, fractions=FRACTIONS, test_data=None, boxes: str = "gt",
        epochs: int = 3, seed: int = 0, progress: bool = True, device: str = "cpu") -> dict:
    """Train and score every model on every fraction; write the results, tables and plot to ``out``."""
    ds = open_dataset(data)
    _check_targets(ds, "dataset")
    base = TrainConfig(model=models[0], boxes=boxes, epochs=epochs, seed=seed, target="future", bins=(1.0, 1.0))
    train_idx, val_idx, _ = select_frames(ds, base)
    train_speeds = ds.get(train_idx, fields=("future_speed",))["future_speed"]
    bins = SpeedBins.from_data(train_speeds)
    test_store, test_name = _test_store(ds, val_idx, data, test_data, boxes)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    for name in models:
        for frac in fractions:
            cfg = TrainConfig(model=name, boxes=boxes, epochs=epochs, seed=seed, data_fraction=frac,
                              target="future", bins=(bins.v_max, bins.w_max))
            r = _train_and_score(cfg, data, out / f"{name}-{frac:g}", test_store, bins, device)
            results.setdefault(name, {})[f"{frac:g}"] = r
            if progress:
                console.get_logger("offline").info(f"{name:<15} {frac:>5.0%}  test cross-entropy {r['test_loss']:.3f}")
    prior = np.bincount(bins.encode(train_speeds), minlength=bins.n_classes).astype(float) + 1.0
    prior /= prior.sum()
    test_labels = bins.encode(test_store.arrays["future_speed"])
    doc = {"test_set": test_name, "test_frames": int(test_store.n), "bins": bins.to_dict(), "fractions": list(fractions),
           "epochs": epochs, "boxes": boxes, "seed": seed, "uniform_loss": math.log(bins.n_classes),
           "prior_loss": float(-np.log(prior[test_labels]).mean()), "results": results}
    write_json(out / RESULTS_FILE, doc, indent=1)
    _tables(doc, out)
    _plot(doc, out)
    return doc


def format_table(doc: dict) -> str:
    """The results as a Markdown table: a row per model, a column per fraction, the best in bold."""
    fr = doc["fractions"]
    head = "| % data trained on | " + " | ".join(f"{f:.0%}" for f in fr) + " |"
    lines = [head, "|---|" + "---:|" * len(fr)]
    best = {f"{f:g}": min(v[f"{f:g}"]["test_loss"] for v in doc["results"].values()) for f in fr}
    for name, row in doc["results"].items():
        cells = []
        for f in fr:
            x = row[f"{f:g}"]["test_loss"]
            cells.append(f"**{x:.2f}**" if x == best[f"{f:g}"] else f"{x:.2f}")
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _tables(doc: dict, out: Path) -> None:
    text = (f"Test cross-entropy of the 900-way future-speed prediction (lower is better) on {doc['test_set']}, "
            f"{doc['test_frames']} frames; uniform guessing {doc['uniform_loss']:.2f}, the training bin frequencies "
            f"{doc['prior_loss']:.2f}. Bins: 30 x 30 over [0, {doc['bins']['v_max']}] m/s x "
            f"[-{doc['bins']['w_max']}, {doc['bins']['w_max']}] rad/s.\n\n" + format_table(doc) + "\n")
    atomic_write_text(out / TABLE_FILE, text)

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["model", "fraction", "test_loss", "test_accuracy", "train_frames"])
            for name, row in doc["results"].items():
                for f, v in row.items():
                    w.writerow([name, f, f"{v['test_loss']:.5f}", f"{v['test_accuracy']:.5f}", v["train_frames"]])

    atomic_write(out / TABLE_CSV_FILE, write_csv)


def _plot(doc: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=150)
    fr = doc["fractions"]
    for name, row in doc["results"].items():
        ax.plot([100 * f for f in fr], [row[f"{f:g}"]["test_loss"] for f in fr], marker="o", label=LABELS.get(name, name))
    ax.axhline(doc["prior_loss"], color="grey", ls="--", lw=1, label="training bin frequencies")
    ax.set_xscale("log")
    ax.set_xticks([100 * f for f in fr])
    ax.set_xticklabels([f"{f:.0%}" for f in fr])
    ax.set_xlabel("training data used (share of episodes)")
    ax.set_ylabel("test cross-entropy (900 bins)")
    ax.set_title("Offline future-speed prediction (paper Table I)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(out / PLOT_FILE, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def build_parser() -> cli.Parser:
    """The flags of ``python -m ocdrive_agents.offline``."""
    ap = cli.Parser(prog="python -m ocdrive_agents.offline", description=__doc__.split("\n\n")[0].replace("``", ""),
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Exit codes: 0 done, 1 error (one line), 2 bad arguments, 130 interrupted (rerun to go on).")
    ap.add_argument("--model", type=parse_models, default="all",
                    help="a model, a comma-separated list, or all (default: all)")
    ap.add_argument("--data", required=True, type=Path, nargs="+", metavar="DIR",
                    help="training dataset (ocdrive_agents.collect); several of the same settings are read as one")
    ap.add_argument("--test-data", type=Path, nargs="+", default=None, metavar="DIR",
                    help="held-out dataset (collect --locations test); default: the validation episodes of --data")
    ap.add_argument("--fractions", type=cli.fractions, default="0.05,0.1,0.25,0.5,1",
                    help="shares of the training episodes, each in (0, 1] (default: 0.05,0.1,0.25,0.5,1)")
    ap.add_argument("--boxes", default="gt", choices=BOX_STREAMS, help="box stream (default: gt)")
    ap.add_argument("--epochs", type=cli.positive_int, default=3, help="epochs per training (default: 3, the paper's)")
    ap.add_argument("--seed", type=cli.seed, default=0, help="seed (default: 0)")
    ap.add_argument("--out", type=Path, default=Path("runs/offline"), help="output directory (default: runs/offline)")
    console.add_verbosity(ap, "no progress output")
    return ap


def _run(args: argparse.Namespace) -> int:
    run(args.model, args.data, args.out, tuple(sorted(set(args.fractions))), args.test_data, args.boxes, args.epochs,
        args.seed, progress=not args.quiet)
    print((args.out / TABLE_FILE).read_text())
    return cli.EXIT_OK


def _interrupted(args: argparse.Namespace) -> str:
    return f"interrupted; run the same command again to go on: the models finished in {args.out} are reused"


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.offline``: exit code 0, 1 (an error), 2 (bad flags) or 130 (interrupted)."""
    return cli.run_main(build_parser(), argv, _run, interrupted=_interrupted)


__all__ = ["FRACTIONS", "RESULTS_FILE", "TABLE_FILE", "TABLE_CSV_FILE", "PLOT_FILE", "parse_models", "run",
           "format_table", "build_parser", "main"]
