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

``--seeds N`` trains each model and fraction with the seeds ``--seed`` .. ``--seed + N - 1`` (the
first in ``<model>-<fraction>/``, the others in ``<model>-<fraction>-seed<s>/``, each reused when
finished): the tables and the plot show the mean test loss and its spread over the seeds (the
minimum and maximum for 2 seeds, a 95% Student-t interval of the mean for 3 or more). More than
one seed needs ``--test-data``: the seed also draws the validation episodes, so the validation
episodes of one seed are training episodes of another.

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
from ocdrive_agents.cli import SEED_MAX, UsageError
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.files import atomic_write, atomic_write_text, write_json
from ocdrive_env.spec import BOX_STREAMS
from ocdrive_agents.names import LABELS, MODEL_NAMES
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.policies.pretrained import BACKBONE_INITS
from ocdrive_agents.training.frames import InMemoryFrames, select_frames
from ocdrive_agents.training.config import with_legacy
from ocdrive_agents.training.speedbins import SpeedBins
from ocdrive_agents.training.train import SUMMARY_FILE, TrainConfig, data_paths, evaluate, train

FRACTIONS = (0.05, 0.1, 0.25, 0.5, 1.0)
RESULTS_FILE = "offline.json"
TABLE_FILE = "table.md"
TABLE_CSV_FILE = "table.csv"
PLOT_FILE = "offline_loss.png"
MAX_SEEDS = 100
"""The most training seeds per model and fraction (``--seeds``)."""
#: Two-sided 95% quantiles of Student's t for 1 .. 30 degrees of freedom.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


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
    """Train ``cfg`` into ``run_dir`` (unless a finished run of the same seed is there) and score it
    on ``test_store``: ``{"test_loss", "test_accuracy", "train_frames"}``."""
    if (run_dir / SUMMARY_FILE).exists():
        done_cfg = with_legacy(json.loads((run_dir / SUMMARY_FILE).read_text()).get("settings", {}).get("config", {}))
        done = done_cfg.get("seed")
        if done is not None and done != cfg.seed:
            raise OCDriveError(f"{run_dir} was trained with seed {done}, not {cfg.seed}; give another --out "
                               "or remove that folder")
        done_split = done if done_cfg["split_seed"] is None else done_cfg["split_seed"]
        if done is not None and done_split != cfg.data_seed:
            raise OCDriveError(f"{run_dir} held out the validation episodes of split seed {done_split}, not "
                               f"{cfg.data_seed}; give another --out or remove that folder")
        if done_cfg["backbone_init"] != cfg.backbone_init:
            raise OCDriveError(f"{run_dir} was trained with --backbone-init {done_cfg['backbone_init']}, not "
                               f"{cfg.backbone_init}; give another --out or remove that folder")
    else:
        train(cfg, data, run_dir, overwrite=True, progress=False, echo=lambda *a: None, device=device)
    model, _ = load_checkpoint(run_dir)
    r = evaluate(model, test_store, bins=bins)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    return {"test_loss": r["loss"], "test_accuracy": r["accuracy"], "train_frames": summary["split"]["train_frames"]}


def run_dir_of(out: Path, model: str, fraction: float, seed: int, first_seed: int) -> Path:
    """Where the run of ``model`` on ``fraction`` with ``seed`` lives: ``out/<model>-<fraction>`` for
    the study's first seed (the one-seed layout), ``out/<model>-<fraction>-seed<seed>`` for the others."""
    return out / (f"{model}-{fraction:g}" if seed == first_seed else f"{model}-{fraction:g}-seed{seed}")


def spread(losses) -> tuple[float, float, float, str]:
    """``(mean, low, high, kind)`` of the per-seed test losses ``float[n]``: for n < 3 the minimum and
    maximum (kind ``"min-max"``; n = 1: the loss itself, kind ``"none"``), for n >= 3 the 95%
    Student-t interval of the mean, mean -+ t(0.975, n - 1) * sd / sqrt(n) (kind ``"t95"``)."""
    x = np.asarray(losses, np.float64).reshape(-1)
    if x.size == 0:
        raise OCDriveError("no per-seed losses to summarise; train at least one seed")
    mean = float(x.mean())
    if x.size < 3:
        return mean, float(x.min()), float(x.max()), "none" if x.size == 1 else "min-max"
    df = x.size - 1
    z = 1.959964
    t = _T975[df - 1] if df <= len(_T975) else z + (z ** 3 + z) / (4 * df)
    half = t * float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half, "t95"


def _over_seeds(per_seed: list[dict]) -> dict:
    """One (model, fraction) cell from its per-seed results: the mean ``test_loss`` (what Table I
    shows), ``test_losses`` per seed, ``test_loss_low`` / ``test_loss_high`` (see :func:`spread`),
    the mean ``test_accuracy`` and the mean ``train_frames`` (rounded)."""
    losses = [r["test_loss"] for r in per_seed]
    mean, lo, hi, _ = spread(losses)
    acc = [r["test_accuracy"] for r in per_seed]
    frames = [r["train_frames"] for r in per_seed]
    return {"test_loss": mean, "test_accuracy": float(np.mean(acc)), "train_frames": int(round(float(np.mean(frames)))),
            "test_losses": losses, "test_loss_low": lo, "test_loss_high": hi, "test_accuracies": acc}


def _check_seeds(seeds, seed: int, test_data) -> int:
    """``seeds`` as an int in 1 .. :data:`MAX_SEEDS` whose last seed is valid; more than one needs test data."""
    cli.check_whole("seeds", seeds, 1, MAX_SEEDS, error=UsageError)
    if seed + seeds - 1 > SEED_MAX:
        raise UsageError(f"--seed {seed} with --seeds {seeds} goes past the largest seed {SEED_MAX}; "
                         "give a smaller --seed")
    if seeds > 1 and test_data is None:
        raise UsageError(f"--seeds {seeds} needs --test-data (held-out locations): the seed also draws the validation "
                         "episodes, so one seed's validation frames would be another's training frames")
    return int(seeds)


def run(models, data, out: Path, fractions=FRACTIONS, test_data=None, boxes: str = "gt",
        epochs: int = 3, seed: int = 0, progress: bool = True, device: str = "cpu", seeds: int = 1,
        backbone_init: str = "scratch") -> dict:
    """Train and score every model on every fraction with ``seeds`` training seeds; write the
    results (``offline.json``), tables and plot to ``out`` and return the results document.

    Each (model, fraction) is trained with the seeds ``seed .. seed + seeds - 1`` (see
    :func:`run_dir_of`; a finished run is reused, so a cut-off study resumes per model, fraction
    and seed). ``doc["results"][model][f"{fraction:g}"]`` holds ``test_loss``, the MEAN over the
    seeds, with ``test_losses`` (one per seed) and ``test_loss_low`` / ``test_loss_high`` (the
    minimum and maximum over the seeds for 1 or 2 seeds, the 95% Student-t interval of the mean
    for 3 or more; ``doc["spread"]`` says which: ``none``, ``min-max`` or ``t95``). More than one
    seed needs ``test_data``. With ``seeds=1`` the files and numbers are those of a one-seed study.
    """
    seeds = _check_seeds(seeds, seed, test_data)
    ds = open_dataset(data)
    _check_targets(ds, "dataset")
    base = TrainConfig(model=models[0], boxes=boxes, epochs=epochs, seed=seed, target="future", bins=(1.0, 1.0))
    train_idx, val_idx, _ = select_frames(ds, base)
    train_speeds = ds.get(train_idx, fields=("future_speed",))["future_speed"]
    bins = SpeedBins.from_data(train_speeds)
    test_store, test_name = _test_store(ds, val_idx, data, test_data, boxes)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    log = console.get_logger("offline")
    for name in models:
        for frac in fractions:
            per_seed = []
            for s in range(seed, seed + seeds):
                cfg = TrainConfig(model=name, boxes=boxes, epochs=epochs, seed=s, data_fraction=frac,
                                  target="future", bins=(bins.v_max, bins.w_max), backbone_init=backbone_init)
                per_seed.append(_train_and_score(cfg, data, run_dir_of(out, name, frac, s, seed), test_store, bins,
                                                 device))
                if progress:
                    tag = f"  seed {s}" if seeds > 1 else ""
                    log.info(f"{name:<15} {frac:>5.0%}{tag}  test cross-entropy {per_seed[-1]['test_loss']:.3f}")
            results.setdefault(name, {})[f"{frac:g}"] = _over_seeds(per_seed)
    prior = np.bincount(bins.encode(train_speeds), minlength=bins.n_classes).astype(float) + 1.0
    prior /= prior.sum()
    test_labels = bins.encode(test_store.arrays["future_speed"])
    doc = {"test_set": test_name, "test_frames": int(test_store.n), "bins": bins.to_dict(), "fractions": list(fractions),
           "epochs": epochs, "boxes": boxes, "backbone_init": backbone_init, "seed": seed, "seeds": seeds,
           "spread": spread([0.0] * seeds)[3],
           "uniform_loss": math.log(bins.n_classes), "prior_loss": float(-np.log(prior[test_labels]).mean()),
           "results": results}
    write_json(out / RESULTS_FILE, doc, indent=1)
    _tables(doc, out)
    _plot(doc, out)
    return doc


def _cell(v: dict, seeds: int, best: bool) -> str:
    """One table cell: the mean test loss (bold when best), with ``[low, high]`` over seeds when there are several."""
    x = f"**{v['test_loss']:.2f}**" if best else f"{v['test_loss']:.2f}"
    return x if seeds <= 1 else f"{x} [{v['test_loss_low']:.2f}, {v['test_loss_high']:.2f}]"


def format_table(doc: dict) -> str:
    """The results as a Markdown table: a row per model, a column per fraction, the best mean in
    bold; with several seeds each cell is ``mean [low, high]`` (the spread of ``doc["spread"]``)."""
    fr = doc["fractions"]
    seeds = int(doc.get("seeds", 1))
    head = "| % data trained on | " + " | ".join(f"{f:.0%}" for f in fr) + " |"
    lines = [head, "|---|" + "---:|" * len(fr)]
    best = {f"{f:g}": min(v[f"{f:g}"]["test_loss"] for v in doc["results"].values()) for f in fr}
    for name, row in doc["results"].items():
        cells = [_cell(row[f"{f:g}"], seeds, row[f"{f:g}"]["test_loss"] == best[f"{f:g}"]) for f in fr]
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seeds_note(doc: dict) -> str:
    """What the numbers of a several-seed study are (empty for one seed)."""
    n = int(doc.get("seeds", 1))
    if n <= 1:
        return ""
    what = "the 95% Student-t interval of the mean" if doc.get("spread") == "t95" else "the lowest and highest seed"
    return f"Mean over {n} training seeds ({doc['seed']} .. {doc['seed'] + n - 1}); brackets: {what}."


def _tables(doc: dict, out: Path) -> None:
    note = seeds_note(doc)
    text = (f"Test cross-entropy of the 900-way future-speed prediction (lower is better) on {doc['test_set']}, "
            f"{doc['test_frames']} frames; uniform guessing {doc['uniform_loss']:.2f}, the training bin frequencies "
            f"{doc['prior_loss']:.2f}. Bins: 30 x 30 over [0, {doc['bins']['v_max']}] m/s x "
            f"[-{doc['bins']['w_max']}, {doc['bins']['w_max']}] rad/s.{' ' + note if note else ''}\n\n"
            + format_table(doc) + "\n")
    atomic_write_text(out / TABLE_FILE, text)
    several = int(doc.get("seeds", 1)) > 1

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["model", "fraction", "test_loss", "test_accuracy", "train_frames"]
                       + (["test_loss_low", "test_loss_high", "test_losses"] if several else []))
            for name, row in doc["results"].items():
                for f, v in row.items():
                    extra = ([f"{v['test_loss_low']:.5f}", f"{v['test_loss_high']:.5f}",
                              " ".join(f"{x:.5f}" for x in v["test_losses"])] if several else [])
                    w.writerow([name, f, f"{v['test_loss']:.5f}", f"{v['test_accuracy']:.5f}", v["train_frames"]]
                               + extra)

    atomic_write(out / TABLE_CSV_FILE, write_csv)


def _plot(doc: dict, out: Path) -> None:
    """``offline_loss.png``: test loss against the data fraction, a line per model; with several
    seeds the mean with error bars over the seeds (models nudged apart along the log axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=150)
    fr = doc["fractions"]
    several = int(doc.get("seeds", 1)) > 1
    n = len(doc["results"])
    for j, (name, row) in enumerate(doc["results"].items()):
        y = np.array([row[f"{f:g}"]["test_loss"] for f in fr])
        if not several:
            ax.plot([100 * f for f in fr], y, marker="o", label=LABELS.get(name, name))
            continue
        x = [100 * f * 1.035 ** (j - (n - 1) / 2) for f in fr]
        lo = np.array([row[f"{f:g}"]["test_loss_low"] for f in fr])
        hi = np.array([row[f"{f:g}"]["test_loss_high"] for f in fr])
        ax.errorbar(x, y, yerr=[np.maximum(y - lo, 0), np.maximum(hi - y, 0)], marker="o", ms=4, capsize=3,
                    elinewidth=1.0, label=LABELS.get(name, name))
    ax.axhline(doc["prior_loss"], color="grey", ls="--", lw=1, label="training bin frequencies")
    ax.set_xscale("log")
    ax.set_xticks([100 * f for f in fr])
    ax.set_xticklabels([f"{f:.0%}" for f in fr])
    if several:
        ax.minorticks_off()
    ax.set_xlabel("training data used (share of episodes)")
    ax.set_ylabel("test cross-entropy (900 bins)")
    title = "Offline future-speed prediction (paper Table I)"
    if several:
        what = "bars: 95% t-interval of the mean" if doc.get("spread") == "t95" else "bars: lowest to highest seed"
        title += f"\nmean over {doc['seeds']} training seeds; {what}"
    ax.set_title(title, **({"fontsize": 10} if several else {}))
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
    ap.add_argument("--backbone-init", choices=BACKBONE_INITS, default="scratch",
                    help="every model's backbone starts from scratch or from the pretrained weights (default: scratch)")
    ap.add_argument("--seeds", type=cli.bounded_int(1, MAX_SEEDS), default=1, metavar="N",
                    help="train each model and fraction with the seeds SEED .. SEED+N-1; the tables and plot show "
                         "the mean and the spread over them (default: 1; more than 1 needs --test-data)")
    ap.add_argument("--out", type=Path, default=Path("runs/offline"), help="output directory (default: runs/offline)")
    console.add_verbosity(ap, "no progress output")
    return ap


def _run(args: argparse.Namespace) -> int:
    run(args.model, args.data, args.out, tuple(sorted(set(args.fractions))), args.test_data, args.boxes, args.epochs,
        args.seed, progress=not args.quiet, seeds=args.seeds, backbone_init=args.backbone_init)
    print((args.out / TABLE_FILE).read_text())
    return cli.EXIT_OK


def _interrupted(args: argparse.Namespace) -> str:
    return f"interrupted; run the same command again to go on: the models finished in {args.out} are reused"


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.offline``: exit code 0, 1 (an error), 2 (bad flags) or 130 (interrupted)."""
    return cli.run_main(build_parser(), argv, _run, interrupted=_interrupted)


__all__ = ["FRACTIONS", "RESULTS_FILE", "TABLE_FILE", "TABLE_CSV_FILE", "PLOT_FILE", "MAX_SEEDS", "parse_models",
           "run", "run_dir_of", "spread", "format_table", "seeds_note", "build_parser", "main"]
