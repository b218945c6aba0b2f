"""The report's tables: every metric as mean [ci_low, ci_high], overall, per scene and per location,
as ``table.csv`` (full precision) and ``table.md`` (GitHub markdown)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ocdrive_agents.files import atomic_write, atomic_write_text
from ocdrive_env.spec import COLLISION_KINDS
from ocdrive_agents.names import INCIDENT_CAUSES

from .load import Evaluation, protocol_note
from .style import fmt

TABLE_COLUMNS = (
    ("distance_m", "distance (m)"),
    ("collisions", "collisions"),
    ("red_lights", "red lights run"),
    ("interventions", "interventions"),
    ("collisions_per_100m", "collisions / 100 m"),
    ("red_lights_per_100m", "red lights run / 100 m"),
    ("interventions_per_100m", "interventions / 100 m"),
    ("distance_between_interventions_m", "distance between interventions (m)"),
    ("driving_score", "driving score"),
    ("route_completion", "route completion"),
)
"""The statistics of the tables, in column order: key, column title. Red lights run are
infractions beside the collisions, not interventions ("n/a" for an evaluation from before the
towns had lights)."""


def metrics_rows(evals: list[Evaluation]) -> list[dict]:
    """One row per evaluation and scope (overall, each scene, each location), every statistic as a float."""
    rows = []
    for e in evals:
        for scope, m in e.scopes():
            row = {"evaluation": e.name, "model": e.model, "boxes": e.boxes or "", "scope": scope,
                   "n_rollouts": m["n_rollouts"]}
            for key, _ in TABLE_COLUMNS:
                for part in ("mean", "ci_low", "ci_high"):
                    row[f"{key}_{part}"] = m[key][part]
            for kind in COLLISION_KINDS:
                row[f"collisions_{kind}"] = m["collisions_by_kind"].get(kind, 0)
            for cause in INCIDENT_CAUSES:
                row[f"interventions_{cause}"] = m["interventions_by_cause"].get(cause, 0)
            row["eval_dir"] = str(e.path)
            rows.append(row)
    return rows


def _cell(row: dict, key: str) -> str:
    mean, lo, hi = row[f"{key}_mean"], row[f"{key}_ci_low"], row[f"{key}_ci_high"]
    if not np.isfinite(mean):
        return "n/a"
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return fmt(mean)
    return f"{fmt(mean)} [{fmt(lo)}, {fmt(hi)}]"


def markdown_table(rows: list[dict]) -> str:
    """A GitHub markdown table of ``rows`` (means with their 95% intervals)."""
    head = ["evaluation", "scope", "rollouts"] + [name for _, name in TABLE_COLUMNS] + \
        ["collisions by kind (veh/ped/static)", "interventions by cause (coll/stuck/off-road)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + "|"]
    for r in rows:
        cells = [r["evaluation"], r["scope"], str(r["n_rollouts"])] + [_cell(r, k) for k, _ in TABLE_COLUMNS]
        cells.append("/".join(str(r[f"collisions_{k}"]) for k in COLLISION_KINDS))
        cells.append("/".join(str(r[f"interventions_{c}"]) for c in INCIDENT_CAUSES))
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


def _write_csv(rows: list[dict], path: Path) -> Path:
    """``rows`` as CSV, written atomically (a kill leaves the old table or the new one, never half of one)."""
    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(rows[0]))
            wr.writeheader()
            for r in rows:
                wr.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})

    return atomic_write(path, write)


def write_tables(evals: list[Evaluation], out: Path) -> tuple[Path, Path, str]:
    """``table.csv`` (every scope, full precision) and ``table.md``; returns both paths and the printed table."""
    rows = metrics_rows(evals)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = _write_csv(rows, out / "table.csv")
    main_rows = [r for r in rows if "/" not in r["scope"]]
    loc_rows = [r for r in rows if "/" in r["scope"]]
    printed = markdown_table(main_rows)
    note = protocol_note(evals)
    md = ["# Closed-loop evaluation", "",
          "Mean over rollouts [95% bootstrap interval]" + (f"; {note}." if note else "."), "", printed, ""]
    if loc_rows:
        md += ["## Per location", "", markdown_table(loc_rows), ""]
    md_path = out / "table.md"
    atomic_write_text(md_path, "\n".join(md))
    return md_path, csv_path, printed
