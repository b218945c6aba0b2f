"""What an object model's selector selects, and what removing its choice changes:
``python -m ocdrive_agents.selection``.

The privileged expert records, at every frame of a dataset, the object it reacts to (the
leader it follows, the road user it yields to, the signal heads it obeys) and which box rows of
each stream show it (``Dataset.relevance``). Two measures for the object models
(:data:`~ocdrive_agents.names.OBJECT_MODELS`) on those frames:

* :func:`relevance`: over the frames where the relevant object is among the stream's boxes, the
  share where the model's top-1 and top-5 boxes (by its weights ``w̄``; ties by the larger box,
  then the lower row: :func:`~ocdrive_agents.drivers.top_boxes`) hold a relevant row, beside
  chance (k boxes drawn at random among the frame's real boxes hit with probability
  ``1 - C(n - r, k) / C(n, k)`` for n real boxes of which r are relevant: :func:`chance_hits`)
  and beside the size heuristic (the k largest boxes).
* :func:`counterfactual`: over the frames with two or more real boxes, how often the greedy action
  (the argmax of the logits) changes when the top-weighted box is removed (its mask set to 0),
  and when one real box drawn at random is; the same for the model's k top boxes against k random
  ones, over the frames with more than k boxes (where the two can differ). The per-frame paired
  difference (top minus random) says whether the selector's choice matters more than any box.

Every share comes with a 95 % percentile-bootstrap interval over frames (:func:`interval`). The
closed-loop counterpart, driving with the top k boxes dropped, is a checkpoint copy executed with
``drop_top`` (:func:`~ocdrive_agents.policies.checkpoint.with_drop_top`), evaluated like any other.
"""

from __future__ import annotations

import argparse
from math import comb
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ocdrive_env.errors import OCDriveError

from ocdrive_agents import cli, console
from ocdrive_agents.drivers import top_boxes, trained_boxes
from ocdrive_agents.files import write_json
from ocdrive_env.spec import BOX_STREAMS
from ocdrive_agents.names import OBJECT_MODELS
from ocdrive_agents.training.frames import frame_fields
from ocdrive_agents.training.objective import batch_tensors, model_inputs

TOP_KS: tuple[int, ...] = (1, 5)
"""The top-k sets whose hit rates :func:`relevance` reports."""
N_BOOT = 2000
"""Bootstrap resamples of every interval."""
DEFAULT_K = 5
"""The boxes the top-k removal takes where a model has no ``k`` of its own."""
_COMB = np.array([[comb(n, k) for k in range(65)] for n in range(65)], dtype=np.float64)


class SelectionError(OCDriveError):
    """A model or dataset the selection study cannot measure (one line saying what to do)."""


# ------------------------------------------------------------------------------ arithmetic
def interval(values: np.ndarray, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """``{"mean", "ci_low", "ci_high"}`` of ``values [n]`` (per-frame numbers): their mean and a
    95 % percentile-bootstrap interval over frames (the point itself for one frame; NaNs for none)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return {"mean": float("nan"), "ci_low": float("nan"), "ci_high": float("nan")}
    m = float(v.mean())
    if v.size == 1:
        return {"mean": m, "ci_low": m, "ci_high": m}
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    step = max(1, (1 << 22) // v.size)                     # resamples a block: ~4M indices at a time
    for a in range(0, n_boot, step):
        b = min(a + step, n_boot)
        means[a:b] = v[rng.integers(0, v.size, size=(b - a, v.size))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"mean": m, "ci_low": float(min(lo, m)), "ci_high": float(max(hi, m))}


def chance_hits(n: np.ndarray, r: np.ndarray, k: int) -> np.ndarray:
    """``float [F]``: the probability that ``k`` boxes drawn at random without replacement among a
    frame's ``n [F]`` real boxes include at least one of its ``r [F]`` relevant ones,
    ``1 - C(n - r, k) / C(n, k)`` (with ``k`` at most ``n``); 0 for a frame without boxes."""
    n, r = np.asarray(n, np.int64), np.asarray(r, np.int64)
    if n.size and (n.min() < 0 or n.max() >= len(_COMB) or (r < 0).any() or (r > n).any()):
        raise SelectionError(f"box counts must satisfy 0 <= r <= n < {len(_COMB)}; got n={n}, r={r}")
    kk = np.minimum(int(k), n)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = 1.0 - _COMB[n - r, kk] / _COMB[n, kk]
    return np.where(n > 0, p, 0.0)


def hit_rates(weights: np.ndarray, mask: np.ndarray, relevant: np.ndarray, k: int,
              boxes: np.ndarray | None = None) -> np.ndarray:
    """``bool [F]``: whether the ``k`` real boxes of highest ``weights [F, K]`` (``mask [F, K]``;
    ties by the larger of ``boxes [F, K, 4]`` where given, then the lower row) include a row of
    ``relevant [F, K]``."""
    mask = np.asarray(mask, bool)
    boxes = np.zeros(mask.shape + (4,)) if boxes is None else boxes
    return (top_boxes(weights, mask, boxes, k) & np.asarray(relevant, bool) & mask).any(axis=1)


def sample_frames(n: int, frames: int | None, seed: int) -> np.ndarray:
    """``int64 [m]`` sorted row indices: all ``n`` rows, or ``frames`` of them drawn without
    replacement with ``seed`` (all of them where ``frames >= n``)."""
    if frames is not None:
        frames = cli.check_whole("frames", frames, 1, 1 << 40, error=SelectionError)
    if frames is None or frames >= n:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng([seed, 0x5E1]).choice(n, size=frames, replace=False)).astype(np.int64)


# ------------------------------------------------------------------------------ the model on frames
def check_object_model(model) -> None:
    """Raise :class:`SelectionError` (a ``ValueError``) unless ``model`` is an object model."""
    name = getattr(getattr(model, "config", None), "name", type(model).__name__)
    if name not in OBJECT_MODELS:
        raise SelectionError(f"model {name!r} has no boxes to select; the selection study takes an object model "
                             f"({', '.join(OBJECT_MODELS)})")


def _check_boxes(boxes: str) -> None:
    if boxes not in BOX_STREAMS:
        raise SelectionError(f"boxes={boxes!r} is not a box stream; choose one of {', '.join(BOX_STREAMS)}")


def _check_relevance(dataset) -> None:
    if not getattr(dataset, "has_relevance", False):
        raise SelectionError(f"{dataset.directory} was collected before datasets recorded the expert's relevant "
                             "object; collect it again (python -m ocdrive_agents.collect) to measure what a "
                             "selector selects")


def model_batches(model, dataset, indices: np.ndarray, boxes: str, batch: int = 256) -> Iterator[tuple[int, object]]:
    """``(start, Batch)`` for consecutive blocks of ``batch`` rows of ``indices`` (``start``: the
    block's first position in ``indices``), as tensors on the model's device
    (:func:`~ocdrive_agents.training.objective.batch_tensors`, with the route command where the
    model reads it)."""
    dev = next(model.parameters()).device
    fields = frame_fields(boxes, extra=("command",) if model.config.uses_command else ())
    for a in range(0, len(indices), batch):
        b = batch_tensors(dataset.get(indices[a:a + batch], fields), boxes, command=model.config.uses_command)
        yield a, b.to(dev)


def _run(model, b, mask: torch.Tensor | None = None):
    """The model's output on batch ``b``, with ``mask [b, K]`` instead of the batch's own."""
    return model(b.image, b.boxes, b.mask if mask is None else mask.to(b.mask.device), **model_inputs(b))


# ------------------------------------------------------------------------------ relevance
def _stream_relevance(dataset, indices: np.ndarray, boxes: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(relevant_id [m], relevant rows bool [m, K], real-box mask bool [m, K])`` of ``indices``."""
    rel = dataset.relevance(indices)
    name = f"{boxes}_relevant"
    if name not in rel:                    # a stream added after collection (perception.label adds the detector's)
        if name not in dataset.field_info:
            raise SelectionError(f"{dataset.directory} has no {boxes} boxes; add the learned detector's with "
                                 f"python -m ocdrive_agents.perception.label --data {dataset.directory}")
        rel[name] = dataset.get(indices, [name])[name]
    mask = dataset.get(indices, [f"{boxes}_box_mask"])[f"{boxes}_box_mask"].astype(bool)
    return np.asarray(rel["relevant_id"]), np.asarray(rel[name]).astype(bool) & mask, mask


@torch.no_grad()
def relevance(model, dataset, boxes: str = "gt", frames: int | None = None, seed: int = 0, batch: int = 256) -> dict:
    """How often ``model``'s top-1 and top-5 boxes hold the expert's relevant object (see the
    module docstring), over ``dataset``'s frames (all, or a sample of ``frames`` drawn with
    ``seed``) where it is among the ``boxes`` stream's boxes.

    Returns ``{"model", "boxes", "frames" (looked at), "frames_with_relevant" (where the expert
    reacts to an object), "frames_in_view" (of those, where a box of the stream shows it), and for
    k in :data:`TOP_KS`: "top<k>" (the model's hit rate), "size_top<k>" (the k largest boxes'),
    each an :func:`interval`, "chance_top<k>" (the mean of :func:`chance_hits`, a number) with
    "chance_top<k>_ci" (its interval)}``. The three resample the same frames.
    """
    check_object_model(model)
    _check_boxes(boxes)
    _check_relevance(dataset)
    model.eval()
    looked = sample_frames(len(dataset), frames, seed)
    rid, rel, mask = _stream_relevance(dataset, looked, boxes)
    view = rel.any(axis=1)
    idx, rel, mask = looked[view], rel[view], mask[view]
    hits = {k: [] for k in TOP_KS}
    size = {k: [] for k in TOP_KS}
    for a, b in model_batches(model, dataset, idx, boxes, batch):
        w, bx = _run(model, b).weights.cpu().numpy(), b.boxes.cpu().numpy()
        m, r = mask[a:a + len(w)], rel[a:a + len(w)]
        area = (bx[..., 2] - bx[..., 0]).clip(0) * (bx[..., 3] - bx[..., 1]).clip(0)
        for k in TOP_KS:
            hits[k].append(hit_rates(w, m, r, k, bx))
            size[k].append(hit_rates(area, m, r, k, bx))
    n, r = mask.sum(axis=1), rel.sum(axis=1)
    cat = (lambda parts: np.concatenate(parts) if parts else np.zeros(0))
    doc = {"model": model.config.name, "boxes": boxes, "frames": int(len(looked)),
           "frames_with_relevant": int((rid >= 0).sum()), "frames_in_view": int(view.sum())}
    for k in TOP_KS:                                  # one seed for all: they resample the same frames
        chance = interval(chance_hits(n, r, k), seed=seed)
        doc.update({f"top{k}": interval(cat(hits[k]), seed=seed), f"size_top{k}": interval(cat(size[k]), seed=seed),
                    f"chance_top{k}": chance["mean"], f"chance_top{k}_ci": chance})
    return doc


# ------------------------------------------------------------------------------ counterfactual
@torch.no_grad()
def action_changes(model, b, drop: np.ndarray, action: torch.Tensor | None = None) -> np.ndarray:
    """``bool [b]``: whether ``model``'s greedy action on batch ``b`` (``action [b]``, computed
    when not given) changes when the boxes of ``drop [b, K]`` are removed (their mask set to 0)."""
    if action is None:
        action = _run(model, b).logits.argmax(1)
    keep = b.mask.cpu().numpy() & ~np.asarray(drop, bool)
    return (_run(model, b, torch.from_numpy(keep)).logits.argmax(1) != action).cpu().numpy()


@torch.no_grad()
def counterfactual(model, dataset, boxes: str = "gt", frames: int | None = None, seed: int = 0,
                   batch: int = 256) -> dict:
    """How often ``model``'s greedy action changes when its top-weighted box, or one random real
    box, is removed, over ``dataset``'s frames with two or more real boxes (all, or among a sample
    of ``frames`` drawn with ``seed``); and its ``k`` top boxes against ``k`` random ones (``k``:
    the model's config's, :data:`DEFAULT_K` for ``dense``) over the frames with more than ``k``.

    Returns ``{"model", "boxes", "frames_looked", "frames" (with two or more boxes), "k",
    "frames_over_k" (with more than k), "top1", "random1", "difference1" (over ``frames``), "topk",
    "randomk", "differencek" (over ``frames_over_k``)}``: ``top*`` / ``random*`` the share of frames
    whose action changed, ``difference*`` the paired per-frame difference (top minus random), each
    an :func:`interval`. The random boxes are drawn with ``seed``, the same whatever ``batch``.
    """
    check_object_model(model)
    _check_boxes(boxes)
    model.eval()
    k = int(model.config.k) if model.config.name != "dense" else DEFAULT_K
    looked = sample_frames(len(dataset), frames, seed)
    mask = dataset.get(looked, [f"{boxes}_box_mask"])[f"{boxes}_box_mask"].astype(bool)
    idx = looked[mask.sum(axis=1) >= 2]
    draws = np.random.default_rng([seed, 0xCF]).random((len(idx), mask.shape[1]))
    changed = {name: [] for name in ("top1", "random1", "topk", "randomk")}
    for a, b in model_batches(model, dataset, idx, boxes, batch):
        out = _run(model, b)
        m, bx = b.mask.cpu().numpy(), b.boxes.cpu().numpy()
        w, u = out.weights.cpu().numpy(), draws[a:a + len(m)]
        action = out.logits.argmax(1)
        for name, drop in (("top1", top_boxes(w, m, bx, 1)), ("random1", top_boxes(u, m, bx, 1)),
                           ("topk", top_boxes(w, m, bx, k)), ("randomk", top_boxes(u, m, bx, k))):
            changed[name].append(action_changes(model, b, drop, action))
    cat = {name: np.concatenate(v) if v else np.zeros(0, bool) for name, v in changed.items()}
    over_k = mask[mask.sum(axis=1) >= 2].sum(axis=1) > k
    doc = {"model": model.config.name, "boxes": boxes, "frames_looked": int(len(looked)), "frames": int(len(idx)),
           "k": k, "frames_over_k": int(over_k.sum())}
    for tag, keep in (("1", slice(None)), ("k", over_k)):
        t, r = cat[f"top{tag}"][keep].astype(float), cat[f"random{tag}"][keep].astype(float)
        doc.update({f"top{tag}": interval(t, seed=seed), f"random{tag}": interval(r, seed=seed),
                    f"difference{tag}": interval(t - r, seed=seed)})
    return doc


# ------------------------------------------------------------------------------ tables
def _cell(s: dict, digits: int = 3) -> str:
    if not np.isfinite(s["mean"]):
        return "n/a"
    return f"{s['mean']:.{digits}f} [{s['ci_low']:.{digits}f}, {s['ci_high']:.{digits}f}]"


def format_relevance(doc: dict) -> str:
    """:func:`relevance`'s result as a Markdown table: a row per top-k, model / chance / size."""
    lines = [f"What {doc['model']} selects ({doc['boxes']} boxes): {doc['frames']} frames, "
             f"{doc['frames_with_relevant']} with a relevant object, {doc['frames_in_view']} with it among the boxes",
             "", "| relevant object in | model | chance | size heuristic |", "|---|---|---|---|"]
    for k in TOP_KS:
        lines.append(f"| top-{k} | {_cell(doc[f'top{k}'])} | {_cell(doc[f'chance_top{k}_ci'])} | "
                     f"{_cell(doc[f'size_top{k}'])} |")
    return "\n".join(lines)


def format_counterfactual(doc: dict) -> str:
    """:func:`counterfactual`'s result as a Markdown table: the share of frames whose action
    changed, for the top-weighted and for random boxes removed, and their paired difference."""
    lines = [f"What removing boxes changes ({doc['model']}, {doc['boxes']} boxes, {doc['frames_looked']} frames "
             "looked at)", "", "| removed | frames | action changed: top-weighted | random | top - random |",
             "|---|---|---|---|---|"]
    for tag, what, n in (("1", "1 box", doc["frames"]), ("k", f"{doc['k']} boxes (frames with more)",
                                                        doc["frames_over_k"])):
        lines.append(f"| {what} | {n} | {_cell(doc[f'top{tag}'])} | {_cell(doc[f'random{tag}'])} | "
                     f"{_cell(doc[f'difference{tag}'])} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the command
def build_parser() -> argparse.ArgumentParser:
    """The flags of ``python -m ocdrive_agents.selection``."""
    ap = cli.Parser(prog="python -m ocdrive_agents.selection", description=__doc__.split("\n\n")[0].replace("``", ""),
                    epilog="Exit codes: 0 done, 1 error (one line), 2 bad arguments, 130 interrupted.")
    ap.add_argument("--checkpoint", required=True, type=Path, help="the run directory of an object model")
    ap.add_argument("--data", required=True, type=Path, help="a dataset collected with the expert's relevant object")
    ap.add_argument("--boxes", choices=BOX_STREAMS, default=None,
                    help="the box stream to rank (default: the one the checkpoint was trained on, else gt)")
    ap.add_argument("--frames", type=cli.positive_int, default=None, help="a sample of this many frames (default all)")
    ap.add_argument("--seed", type=cli.seed, default=0, help="the frame sample's, random boxes' and bootstrap's seed")
    ap.add_argument("--batch", type=cli.positive_int, default=256, help="frames per forward pass")
    ap.add_argument("--json", type=Path, default=None, help="also write both results to this JSON file")
    console.add_verbosity(ap)
    return ap


def _main(args: argparse.Namespace) -> int:
    from ocdrive_agents.data.dataset import open_dataset
    from ocdrive_agents.policies import load_checkpoint

    model, extra = load_checkpoint(args.checkpoint)
    check_object_model(model)
    boxes = args.boxes or trained_boxes(extra) or "gt"
    with open_dataset(args.data) as ds:
        _check_relevance(ds)
        rel = relevance(model, ds, boxes, args.frames, args.seed, args.batch)
        cf = counterfactual(model, ds, boxes, args.frames, args.seed, args.batch)
    print(format_relevance(rel) + "\n\n" + format_counterfactual(cf))
    if args.json is not None:
        write_json(args.json, {"checkpoint": str(args.checkpoint), "data": str(args.data), "seed": args.seed,
                               "relevance": rel, "counterfactual": cf})
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.selection``: exit code 0, 1 (an error), 2 (bad flags) or 130."""
    return cli.run_main(build_parser(), argv, _main)


__all__ = ["TOP_KS", "N_BOOT", "DEFAULT_K", "SelectionError", "interval", "chance_hits", "hit_rates", "sample_frames",
           "check_object_model", "model_batches", "relevance", "action_changes", "counterfactual", "format_relevance",
           "format_counterfactual", "build_parser", "main"]
