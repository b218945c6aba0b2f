"""The levers of a policy that drives, each on and off: ``python -m experiments.ablation``.

Every row is a training recipe (:data:`~ocdrive_agents.training.config.RECIPES` plus single
changes of it), trained for each model on the same demonstrations and driven through the rollout
protocol on the held-out locations, the same (location, seed) starts for every row. The rows:

* ``paper``: the paper's recipe (no route command, no speed, argmax actions, ``G`` alone);
* ``drive``: every lever on (route-command branches, the speed input with its auxiliary
  speed-prediction loss, soft lateral labels executed as the expected curvature, the layout grid);
* ``drive - <lever>``: ``drive`` with one lever off; ``drive - speed loss`` keeps the speed input
  but drops the auxiliary loss that guards against the inertia trap;
* ``paper + <lever>``: the paper's recipe with one lever on.

On the highway the route command is always ``follow``, so the command rows are not run there.

It writes, in ``--out`` (default ``experiments/results/ablation``): ``ablation.json`` (every
row's metrics, with 95 % bootstrap intervals), ``ablation.md`` (the table) and, per row, the
run and evaluation folders under ``--work``. It resumes: a row's training or evaluation already
done in ``--work`` is reused.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

from ocdrive_agents import console
from ocdrive_agents.cli import Parser, UsageError, positive_int, run_main, seed
from ocdrive_agents.evaluation.paired import paired_difference as paired
from ocdrive_agents.evaluation.protocol import Protocol, add_protocol_arguments
from ocdrive_agents.files import atomic_write_text, write_json
from ocdrive_env.spec import SCENE_ENV_IDS, SCENES
from ocdrive_agents.training.config import recipe

LEVER_OFF: dict[str, dict] = {
    "command": {"command_mode": "none"},
    "speed": {"use_speed": False, "speed_loss": 0.0},
    "speed loss": {"speed_loss": 0.0},
    "soft lateral": {"soft_lateral": False},
    "layout": {"layout": (0, 0)},
}
"""What turns each lever of the ``drive`` recipe off."""

LEVER_ON: dict[str, dict] = {
    "command": {"command_mode": "branch"},
    "speed": {"use_speed": True, "speed_loss": 0.5},
    "soft lateral": {"soft_lateral": True},
    "layout": {"layout": (3, 5)},
}
"""What turns each lever on, over the ``paper`` recipe."""

VARIANTS: dict[str, dict] = {
    "drive + expected execution": {"lateral": "expected"},
    "drive + hybrid execution": {"lateral": "hybrid"},
    "drive + wait weight 0.2": {"wait_weight": 0.2},
    "drive + turn weight 5": {"turn_weight": 5.0},
}
"""Other changes of ``drive`` that were measured: how its output is executed, the waiting frames' weight."""


def rows() -> dict[str, dict]:
    """Row name -> the :class:`~ocdrive_agents.training.config.TrainConfig` levers it trains with."""
    out = {"paper": recipe("paper"), "drive": recipe("drive")}
    out.update({f"drive - {k}": {**recipe("drive"), **v} for k, v in LEVER_OFF.items()})
    out.update({name: {**recipe("drive"), **v} for name, v in VARIANTS.items()})
    out.update({f"paper + {k}": {**recipe("paper"), **v} for k, v in LEVER_ON.items()})
    return out


def applies(row: str, scene: str) -> bool:
    """Whether ``row`` is run in ``scene`` (the command rows are urban only)."""
    return not (scene == "highway" and row.endswith("command"))


def slug(row: str) -> str:
    """A folder name for ``row``."""
    return row.replace(" + ", "+").replace(" - ", "-").replace(" ", "_")


def training_levers(levers: dict) -> dict:
    """``levers`` without how the model is executed (``lateral``: it does not change training, so
    rows that differ only there share one trained model)."""
    return {k: v for k, v in levers.items() if k != "lateral"}


def with_execution(run: Path, lateral: str, out: Path) -> Path:
    """A copy of the checkpoint ``run`` in ``out`` executed with ``lateral`` (same weights;
    :func:`~ocdrive_agents.policies.checkpoint.executed_copy`)."""
    from ocdrive_agents.policies.checkpoint import executed_copy

    return executed_copy(run, out, extra={"executed_as": lateral}, lateral=lateral)


FOLDER_NAMES: dict[str, str] = {"command_mode": "command"}
"""Levers renamed since the run folders were first named: their digest keeps the old name, so a
``--work`` folder made before the rename still holds (and resumes) its runs."""


def trained_folder(work: Path, scene: str, model: str, levers: dict) -> Path:
    """Where the model of ``levers`` is trained: named by a digest of its training levers (under
    the names of :data:`FOLDER_NAMES`)."""
    named = {FOLDER_NAMES.get(k, k): v for k, v in training_levers(levers).items()}
    key = json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in sorted(named.items())})
    return work / "runs" / f"{scene}-{model}-{hashlib.sha256(key.encode()).hexdigest()[:10]}"


def train_row(work: Path, data: Path, scene: str, model: str, levers: dict, epochs: int, seed: int) -> Path:
    """Train (or reuse) the model of ``levers`` and return the run folder to evaluate: it, or a
    copy executed as ``levers["lateral"]`` says (training does not depend on the execution)."""
    from ocdrive_agents.training.train import SUMMARY_FILE, TrainConfig, train

    out = trained_folder(work, scene, model, levers)
    if not (out / SUMMARY_FILE).exists():
        resume = (out / "resume").exists()
        cfg = TrainConfig(model=model, epochs=epochs, seed=seed, **training_levers(levers))
        train(cfg, data, out, resume=resume, overwrite=not resume, progress=False, echo=lambda *a: None)
    lateral = levers.get("lateral", "argmax")
    if lateral == "argmax":
        return out
    return with_execution(out, lateral, out.with_name(f"{out.name}-{lateral}"))


def eval_folder(work: Path, scene: str, model: str, row: str, locations: str = "test") -> Path:
    """Where one row's evaluation on ``locations`` is written."""
    where = "" if locations == "test" else "-at-" + hashlib.sha256(locations.encode()).hexdigest()[:8]
    return work / "eval" / f"{scene}-{model}-{slug(row)}{where}"


def evaluate_row(work: Path, run: Path, scene: str, model: str, row: str, protocol: Protocol, workers: int,
                 seed: int, locations: str = "test") -> dict:
    """Drive one row's model on ``locations`` of ``scene`` (``test``: its held-out ones); returns
    its ``metrics.json``."""
    from ocdrive_agents.evaluation.rollout import resolve_locations, run_evaluation

    out = eval_folder(work, scene, model, row, locations)
    done = out / "metrics.json"
    if done.exists():
        return json.loads(done.read_text())
    return run_evaluation(model, resolve_locations(locations, SCENE_ENV_IDS[scene]), "gt", protocol, out,
                          checkpoint=run, seed=seed, workers=workers, progress=False)


METRICS = ("distance_between_interventions_m", "interventions_per_100m", "collisions_per_100m",
           "red_lights_per_100m", "driving_score")


def summary_row(doc: dict, train_summary: dict) -> dict:
    """The figures of one (row, model, scene) for the table."""
    m = doc["overall"]
    val = (train_summary.get("history") or [{}])[-1].get("val") or {}
    starts = {f"{r['location']}#{r.get('rollout', 0)}": [sum(r["interventions"].values()), r["distance_m"]]
              for r in doc["rollouts"]}
    return {**{k: m[k] for k in METRICS}, "km": sum(r["distance_m"] for r in doc["rollouts"]) / 1000.0,
            "by_cause": dict(m["interventions_by_cause"]), "red_lights": int(round(m["red_lights"]["mean"] * m["n_rollouts"])),
            "val_accuracy": val.get("accuracy"), "train_fps": train_summary.get("step_frames_per_s"), "starts": starts}


def paired_difference(a: dict, b: dict, n_boot: int = 2000, seed: int = 0) -> dict | None:
    """Interventions per 100 m of row ``a`` minus row ``b`` over the starts both drove (the same
    location and rollout, so the same seed), with a 95 % bootstrap interval over those starts;
    None where they share none (:func:`ocdrive_agents.evaluation.paired.paired_difference`)."""
    return paired(a.get("starts", {}), b.get("starts", {}), n_boot=n_boot, seed=seed)


def _ci(v: dict, fmt: str = "{:.0f}") -> str:
    if v.get("mean") is None:           # a rate of no distance driven
        return "n/a"
    return f"{fmt.format(v['mean'])} [{fmt.format(v['ci_low'])}, {fmt.format(v['ci_high'])}]"


def table(results: dict) -> str:
    """``ablation.md``: one line per (scene, model, row); ``vs drive``: the paired difference of
    interventions per 100 m to the same model's ``drive`` row (negative: fewer than ``drive``)."""
    lines = ["| scene | model | recipe | km | m between interventions | interventions /100 m | vs drive (paired) "
             "| collisions /100 m | red lights /100 m | collision / stuck / off-road | driving score | val acc |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in results.items():
        scene, model, row = key.split("|")
        c = r["by_cause"]
        acc = "" if r["val_accuracy"] is None else f"{r['val_accuracy']:.3f}"
        ref = results.get(f"{scene}|{model}|drive")
        d = paired_difference(r, ref) if ref is not None and row != "drive" else None
        vs = "" if d is None else f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"
        lines.append(f"| {scene} | {model} | {row} | {r['km']:.2f} | {_ci(r['distance_between_interventions_m'])} | "
                     f"{_ci(r['interventions_per_100m'], '{:.2f}')} | {vs} | {_ci(r['collisions_per_100m'], '{:.2f}')} | "
                     f"{_ci(r['red_lights_per_100m'], '{:.2f}')} | {c['collision']} / {c['stuck']} / {c['offroad']} | "
                     f"{_ci(r['driving_score'], '{:.2f}')} | {acc} |")
    return "\n".join(lines) + "\n"


def row_result(args: argparse.Namespace, levers: dict, scene: str, model: str, row: str,
               protocol: Protocol) -> dict | None:
    """One row's figures: trained and driven now if need be (None with ``--report-only`` when
    it was not driven yet)."""
    from ocdrive_agents.training.train import SUMMARY_FILE

    work = Path(args.work)
    if args.report_only:
        done = eval_folder(work, scene, model, row) / "metrics.json"
        if not done.exists():
            return None
        doc, run_dir = json.loads(done.read_text()), trained_folder(work, scene, model, levers)
    else:
        run_dir = train_row(work, Path(args.data) / scene, scene, model, levers, args.epochs, args.seed)
        doc = evaluate_row(work, run_dir, scene, model, row, protocol, args.workers, args.seed)
    return summary_row(doc, json.loads((run_dir / SUMMARY_FILE).read_text()))


def run(args: argparse.Namespace) -> int:
    all_rows = rows()
    wanted = list(all_rows) if args.rows == "all" else [r.strip() for r in args.rows.split(",")]
    unknown = [r for r in wanted if r not in all_rows]
    if unknown:
        raise UsageError(f"unknown row(s) {', '.join(map(repr, unknown))}; choose among {', '.join(all_rows)}")
    protocol = Protocol(rollouts=args.rollouts, minutes=args.minutes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    found = out / "ablation.json"
    results = json.loads(found.read_text())["results"] if found.exists() else {}
    for scene in [s.strip() for s in args.scenes.split(",")]:
        for model in [m.strip() for m in args.models.split(",")]:
            for row in (r for r in wanted if applies(r, scene)):
                result = row_result(args, all_rows[row], scene, model, row, protocol)
                if result is None:
                    continue
                results[f"{scene}|{model}|{row}"] = result
                if not args.report_only:
                    print(f"{scene} {model} {row}: {result['distance_between_interventions_m']['mean']:.0f} m "
                          "between interventions", flush=True)
                    _write(out, args, all_rows, results)
    _write(out, args, all_rows, results)
    return 0


def _write(out: Path, args: argparse.Namespace, all_rows: dict, results: dict) -> None:
    """``ablation.json`` and ``ablation.md`` of the results so far."""
    write_json(out / "ablation.json", {"protocol": {"rollouts": args.rollouts, "minutes": args.minutes, "seed": args.seed,
                                                    "epochs": args.epochs, "data": str(args.data)},
                                       "rows": {k: {kk: list(vv) if isinstance(vv, tuple) else vv for kk, vv in v.items()}
                                                for k, v in all_rows.items()},
                                       "results": results})
    atomic_write_text(out / "ablation.md", table(results))


def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.ablation", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="folder with the datasets <scene>/ (ocdrive_agents.collect)")
    ap.add_argument("--work", required=True, help="folder for the runs and evaluations (reused on a rerun)")
    ap.add_argument("--out", default="experiments/results/ablation", help="where ablation.json and ablation.md go")
    ap.add_argument("--rows", default="all", help="comma-separated rows (default: all)")
    ap.add_argument("--models", default="sparse,baseline", help="comma-separated models (default: sparse,baseline)")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scenes (default: urban,highway)")
    ap.add_argument("--epochs", type=positive_int, default=3)
    add_protocol_arguments(ap)
    ap.add_argument("--seed", type=seed, default=0, help="seed of the trainings and the rollouts (default 0)")
    ap.add_argument("--report-only", action="store_true",
                    help="train and drive nothing: rewrite the table from the evaluations already in --work")
    console.add_verbosity(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, run)


if __name__ == "__main__":
    raise SystemExit(main())
