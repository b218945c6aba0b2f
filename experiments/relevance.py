"""The study's ``selection`` stage and its tables: what the selector models select, and what
removing it changes.

For every object model trained in the town (dense, sparse, sparse concat, heuristic; both box
streams, every training seed on GT boxes) and the frames collected on the held-out towns
(``data/urban-test``), :mod:`ocdrive_agents.evaluation.selection` measures

* **relevance**: how often the model's top-1 and top-5 boxes contain the object the privileged
  expert reacts to in that frame (the leader it follows, the road user it yields to, the heads of
  the signal it obeys), against chance and against the size heuristic (the largest boxes);
* **counterfactual**: how often the model's action changes when its top-weighted box (or its top
  k) is removed, against removing a random box (or k).

``run_selection`` keeps one entry per (model, boxes, seed) in ``<work>/selection/selection.json``
as each finishes, so an interrupted stage resumes. The closed-loop counterfactual (the sparse
model driving without its top k boxes) is an evaluation of the ``evaluate`` stage; the report
pairs it with the same model's normal rollouts (:func:`experiments.paired.paired_rate`).
"""

from __future__ import annotations

import json
from pathlib import Path

from ocdrive_agents.files import write_json
from ocdrive_env.spec import BOX_STREAMS
from ocdrive_agents.names import LABELS, OBJECT_MODELS

SELECTION_FILE = "selection.json"


def entry_key(model: str, boxes: str, seed_index: int) -> str:
    """The key of one trained model in ``selection.json``: ``<model>-<boxes>-seed<k>``."""
    return f"{model}-{boxes}-seed{seed_index}"


def run_selection(runs: dict, data: Path, out: Path, frames: int | None = None, seed: int = 0) -> dict:
    """Relevance and counterfactual figures of every run in ``runs`` on the dataset ``data``.

    Args:
        runs: ``{(model, boxes, seed index): run directory}`` of object models.
        data: the held-out town frames (a dataset with the expert's relevant object).
        out: the stage's folder (``selection.json`` is written there after each run).
        frames: a seeded sample of that many frames (None: every frame).
        seed: the sample's seed (the same frames for every model).
    Returns:
        the document: ``{"data": ..., "frames": ..., "results": {key: {"model", "boxes", "seed",
        "relevance", "counterfactual"}}}``.
    """
    from ocdrive_agents.data.dataset import open_dataset
    from ocdrive_agents.evaluation.selection import counterfactual, relevance
    from ocdrive_agents.policies import load_checkpoint

    out = Path(out)
    path = out / SELECTION_FILE
    doc = json.loads(path.read_text()) if path.exists() else {"data": str(data), "frames": frames, "results": {}}
    ds = open_dataset(data)
    try:
        for (model, boxes, k), run in sorted(runs.items()):
            key = entry_key(model, boxes, k)
            if key in doc["results"]:
                continue
            net, _ = load_checkpoint(run)
            net.eval()
            doc["results"][key] = {"model": model, "boxes": boxes, "seed": k,
                                   "relevance": relevance(net, ds, boxes=boxes, frames=frames, seed=seed),
                                   "counterfactual": counterfactual(net, ds, boxes=boxes, frames=frames, seed=seed)}
            print(f"{key}: top-1 {doc['results'][key]['relevance']['top1']['mean']:.2f}", flush=True)
            out.mkdir(parents=True, exist_ok=True)
            write_json(path, doc, indent=1)
    finally:
        ds.close()
    out.mkdir(parents=True, exist_ok=True)
    write_json(path, doc, indent=1)
    return doc


def _ci(stat: dict | None, p: int = 2) -> str:
    if not stat:
        return "n/a"
    return f"{stat['mean']:.{p}f} [{stat['ci_low']:.{p}f}, {stat['ci_high']:.{p}f}]"


def _entries(doc: dict) -> list[tuple[str, str, dict]]:
    """``(model, boxes, entry)`` of the first training seed, box stream by box stream, in model order."""
    first = {(e["model"], e["boxes"]): e for e in doc["results"].values() if e["seed"] == 0}
    return [(m, b, first[(m, b)]) for b in BOX_STREAMS for m in OBJECT_MODELS if (m, b) in first]


def _over_seeds(doc: dict, model: str, boxes: str, part: str, key: str) -> str:
    """The per-seed means of ``part[key]`` of one model and box stream, e.g. ``0.28 / 0.41 / 0.20``
    (one seed: empty)."""
    vals = [e[part][key]["mean"] for e in sorted(doc["results"].values(), key=lambda e: e["seed"])
            if e["model"] == model and e["boxes"] == boxes]
    return " / ".join(f"{v:.2f}" for v in vals) if len(vals) > 1 else ""


def _table(doc: dict, head: list[str], cells) -> str:
    """A Markdown table: one row per first-seed entry (:func:`_entries`), ``cells(model, boxes,
    entry)`` giving the cells after the model and box-stream columns; columns right-aligned
    where ``head`` marks them with a leading ``>``."""
    titles = ["model", "boxes"] + [h.lstrip(">") for h in head]
    align = ["---", "---"] + ["---:" if h.startswith(">") else "---" for h in head]
    lines = ["| " + " | ".join(titles) + " |", "|" + "|".join(align) + "|"]
    lines += [f"| {LABELS[m]} | {b} | " + " | ".join(cells(m, b, e)) + " |" for m, b, e in _entries(doc)]
    return "\n".join(lines)


def relevance_table(doc: dict) -> str:
    """Top-1 / top-5 hit rates of the relevant object per model and box stream (first seed, with
    each training seed's rate beside it), against chance and the size heuristic on the same frames."""
    def cells(m, b, e):
        r = e["relevance"]
        return [f"{r['frames_in_view']:,}", _ci(r["top1"]), _over_seeds(doc, m, b, "relevance", "top1"),
                f"{r['chance_top1']:.2f}", f"{r['size_top1']['mean']:.2f}", _ci(r["top5"]),
                _over_seeds(doc, m, b, "relevance", "top5"), f"{r['chance_top5']:.2f}", f"{r['size_top5']['mean']:.2f}"]

    return _table(doc, [">frames with it in view", "top-1", "top-1, each seed", ">chance top-1", ">largest box",
                        "top-5", "top-5, each seed", ">chance top-5", ">5 largest"], cells)


def counterfactual_table(doc: dict) -> str:
    """How often the greedy action changes when the model's own top box (top k) is removed,
    against a random box (k random boxes), per model and box stream (first seed, with each
    training seed's rate beside it)."""
    def cells(m, b, e):
        c = e["counterfactual"]
        return [f"{c['frames']:,}", _ci(c["top1"]), _over_seeds(doc, m, b, "counterfactual", "top1"),
                _ci(c["random1"]), f"{_ci(c['topk'])} (k={c['k']})", _ci(c["randomk"])]

    return _table(doc, [">frames", "top box removed", "each seed", "random box removed", "top k removed",
                        "k random removed"], cells)
