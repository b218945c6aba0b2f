"""Paired comparison of closed-loop evaluations: ``python -m experiments.compare REF EVAL [EVAL ...]``.

Each argument is an evaluation folder (``python -m ocdrive_agents.rollout --out``, a DAgger
round's ``round-<i>/eval``, a study's evaluation); the first is the reference. For every scene the
evaluations drove, it prints one line per evaluation: kilometres, metres between interventions
and interventions per 100 m (pooled over the rollouts; with no intervention, the whole distance
is shown as a lower bound), the interventions by cause, the distance per minute as a share of
``--expert``'s (when given: progress, which a policy that stands still does not make), and the
paired difference of interventions per 100 m to the reference over the starts both drove (the
same location, rollout and seed; bootstrapped over
those starts: negative is fewer interventions than the reference, and an interval that excludes 0
is a difference this design detects). ``--json`` writes the same figures to a file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ocdrive_agents import console
from ocdrive_agents.cli import Parser, UsageError, run_main
from ocdrive_agents.evaluation.paired import paired_difference, start_table
from ocdrive_agents.files import atomic_write_text, write_json



def load(folder: Path) -> dict:
    """An evaluation's ``metrics.json``; a one-line error when there is none."""
    path = Path(folder) / "metrics.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{folder} holds no metrics.json; give folders written by python -m ocdrive_agents.rollout") from None
    except ValueError as exc:
        raise UsageError(f"{path} cannot be read ({exc}); evaluate again") from None


def scene_row(doc: dict, scene: str) -> dict | None:
    """The figures of ``doc``'s rollouts in ``scene`` (None: it drove none there)."""
    rolls = [r for r in doc["rollouts"] if r["scene"] == scene]
    if not rolls:
        return None
    metres = sum(r["distance_m"] for r in rolls)
    minutes = sum(r["minutes"] for r in rolls)
    causes: dict[str, int] = {}
    for r in rolls:
        for k, v in r["interventions"].items():
            causes[k] = causes.get(k, 0) + int(v)
    n = sum(causes.values())
    return {"rollouts": len(rolls), "km": metres / 1000.0, "m_per_min": metres / minutes,
            "interventions": n, "by_cause": causes,
            "m_between": metres / max(n, 1),      # the protocol's: the whole distance when there were none
            "per_100m": 100.0 * n / metres if metres > 0 else None,
            "starts": start_table(rolls)}


def compare(folders: list[Path], expert: Path | None = None) -> dict:
    """``{scene: {folder: row}}`` with each row's paired difference to the first folder's."""
    docs = {str(f): load(f) for f in folders}
    ref_doc = load(expert) if expert is not None else None
    scenes = sorted({r["scene"] for d in docs.values() for r in d["rollouts"]})
    out: dict = {}
    for scene in scenes:
        rows = {name: scene_row(d, scene) for name, d in docs.items()}
        ex = scene_row(ref_doc, scene) if ref_doc is not None else None
        first = rows[str(folders[0])]
        for name, row in rows.items():
            if row is None:
                continue
            row["progress_vs_expert"] = row["m_per_min"] / ex["m_per_min"] if ex and ex["m_per_min"] > 0 else None
            row["vs_reference"] = (paired_difference(row["starts"], first["starts"])
                                   if first is not None and name != str(folders[0]) else None)
        out[scene] = rows
    return out


def _fmt(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def print_table(result: dict, names: dict[str, str] | None = None) -> None:
    names = names or {}
    for scene, rows in result.items():
        print(f"{scene}:")
        for folder, r in rows.items():
            name = names.get(folder, folder)
            if r is None:
                print(f"  {name}: no rollouts here")
                continue
            d = r["vs_reference"]
            vs = "reference" if d is None else f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}] over {d['starts']} starts"
            causes = ", ".join(f"{k} {v}" for k, v in r["by_cause"].items() if v) or "none"
            prog = "" if r["progress_vs_expert"] is None else f", {r['progress_vs_expert']:.0%} of the expert's m/min"
            at_least = "" if r["interventions"] else ">= "
            print(f"  {name}: {r['km']:.2f} km in {r['rollouts']} rollouts, {at_least}{r['m_between']:.0f} m between "
                  f"interventions, {_fmt(r['per_100m'], '.2f')} /100 m ({causes}), {r['m_per_min']:.0f} m/min{prog}; "
                  f"vs reference {vs}")


def markdown(result: dict, names: dict[str, str] | None = None) -> str:
    """The figures as a Markdown table, one line per (scene, evaluation); ``names`` maps a folder
    to the label its line shows (default: the folder)."""
    names = names or {}
    lines = ["| scene | agent | km | m between interventions | interventions /100 m | vs reference (paired) "
             "| collision / stuck / off-road | m/min | of the expert's m/min |", "|---|---|---|---|---|---|---|---|---|"]
    for scene, rows in result.items():
        for name, r in rows.items():
            if r is None:
                continue
            d, c = r["vs_reference"], r["by_cause"]
            vs = "reference" if d is None else f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"
            prog = "" if r["progress_vs_expert"] is None else f"{r['progress_vs_expert']:.0%}"
            at_least = "" if r["interventions"] else ">= "
            lines.append(f"| {scene} | {names.get(name, name)} | {r['km']:.2f} | {at_least}{r['m_between']:.0f} | "
                         f"{_fmt(r['per_100m'], '.2f')} | {vs} | {c.get('collision', 0)} / {c.get('stuck', 0)} / "
                         f"{c.get('offroad', 0)} | {r['m_per_min']:.0f} | {prog} |")
    return "\n".join(lines) + "\n"


def _labelled(items: list[str]) -> tuple[list[Path], dict[str, str]]:
    """``LABEL=FOLDER`` or ``FOLDER`` arguments -> the folders and their labels."""
    folders, names = [], {}
    for item in items:
        label, sep, folder = item.partition("=")
        path = Path(folder if sep else item)
        folders.append(path)
        if sep:
            names[str(path)] = label
    return folders, names


def run(args: argparse.Namespace) -> int:
    folders, names = _labelled(args.folders)
    result = compare(folders, args.expert)
    print_table(result, names)
    if args.json is not None:
        write_json(args.json, result, indent=1)
    if args.md is not None:
        atomic_write_text(args.md, markdown(result, names))
    return 0


def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", help="evaluation folders, each optionally as LABEL=FOLDER; the first is "
                                               "the reference")
    ap.add_argument("--expert", type=Path, default=None, help="the expert's evaluation on the same starts (progress)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    ap.add_argument("--md", type=Path, default=None, help="also write them as a Markdown table to this file")
    console.add_verbosity(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, run)


if __name__ == "__main__":
    raise SystemExit(main())
