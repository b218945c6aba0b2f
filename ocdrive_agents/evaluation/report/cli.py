"""Pictures and tables of closed-loop evaluations: ``python -m ocdrive_agents.report EVAL [EVAL ...] --out DIR``.

Reads one or more evaluation directories written by ``python -m ocdrive_agents.rollout``
(``metrics.json``, ``rollouts/*.json`` and, with ``--video``, ``frames/*.npz``) and writes:

* ``fig5_driving_performance.png`` (the paper's Fig. 5): distance between interventions (m),
  interventions per 100 m and collisions per 100 m, one bar per evaluation with its 95%
  bootstrap interval, urban and highway side by side; object-centric models green,
  object-agnostic blue, the expert grey; noisy-detector boxes hatched.
* ``fig6_interventions.png`` (Fig. 6): the share of interventions by cause (collision, stuck,
  off-road) per evaluation and scene, and histograms of the distance driven between
  interventions (one per evaluation and scene, the median dashed).
* ``fig7_map_<location>.png`` (Fig. 7): a top-down map of each location with every rollout's
  path (dotted where the expert had taken over), collisions as red dots and the other
  interventions as yellow markers; one panel per evaluation.
* ``fig4_frames_<evaluation>.png`` (Figs. 4 and 8): a contact sheet of the saved camera frames
  with each box coloured by its selector weight (blue low, red high) or the pixel attention
  map, and the chosen action (see :func:`draw_attention_frame`).
* ``table.md`` and ``table.csv``: every metric as mean [ci_low, ci_high], overall, per scene
  and per location; the overall and per-scene rows are also printed.
* ``index.html`` (:mod:`.html`): the incident report to open in a browser, no server needed: the
  table, the figures, each location's map and every incident with its context class and the
  strip of the frames before it (copied under ``incidents/``), filtered by cause and location.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from ocdrive_agents import console
from ocdrive_agents.cli import Parser, bounded_int, positive_int, run_main

from .figures import plot_interventions, plot_performance
from .frames import plot_frames
from .html import write_html
from .load import Evaluation, ReportError, load_evaluation, unique_names
from .maps import plot_maps
from .style import slug
from .tables import write_tables

DPI_RANGE = (30, 600)
"""Resolutions ``--dpi`` accepts, in dots per inch."""


def _frame_sheets(evals: list[Evaluation], out: Path, max_frames: int, dpi: int) -> list[Path]:
    """``fig4_frames_<evaluation>.png`` for each evaluation that saved frames (names made unique)."""
    figures, used = [], set()
    for e in evals:
        name = slug(e.name)
        while name in used:
            name += "_"
        used.add(name)
        p = plot_frames(e, out / f"fig4_frames_{name}.png", max_frames=max_frames, dpi=dpi)
        if p is not None:
            figures.append(p)
    return figures


def write_report(eval_dirs: list[str | Path], out: str | Path, max_frames: int = 12, dpi: int = 150) -> dict:
    """Every figure and table of the given evaluation directories, written into ``out``.

    Returns:
        ``{"evaluations": [Evaluation], "figures": [Path], "tables": [Path], "table": str, "html": Path}``.
    Raises:
        ReportError: an evaluation directory cannot be read (nothing is written then).
    """
    if not eval_dirs:
        raise ReportError("no evaluation directory given; give at least one written by python -m ocdrive_agents.rollout")
    evals = [load_evaluation(d) for d in eval_dirs]
    unique_names(evals)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} exists and is not a directory; give a directory to write the report into")
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path, printed = write_tables(evals, out)
    figures = [plot_performance(evals, out / "fig5_driving_performance.png", dpi),
               plot_interventions(evals, out / "fig6_interventions.png", dpi)]
    figures += plot_maps(evals, out, dpi)
    figures += _frame_sheets(evals, out, max_frames, dpi)
    page = write_html(evals, out, figures)
    return {"evaluations": evals, "figures": figures, "tables": [md, csv_path], "table": printed, "html": page}


def build_parser() -> Parser:
    """The command's arguments; the description is this module's docstring."""
    doc = re.sub(r":func:`([^`]+)`", r"\1", __doc__).replace("``", "")
    ap = Parser(
        prog="python -m ocdrive_agents.report", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=doc.split("\n\n")[0].split(": ", 1)[0] + ".\n\n" + "\n\n".join(doc.split("\n\n")[1:]),
        epilog="Exit codes: 0 done, 1 an evaluation directory cannot be read (one line on stderr), 2 bad arguments, "
               "130 interrupted.")
    ap.add_argument("evals", nargs="+", metavar="EVAL",
                    help="evaluation directories written by python -m ocdrive_agents.rollout --out "
                         "(each with metrics.json; rollouts/ and frames/ are used when present)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="directory for the figures and tables, created if missing (default: EVAL/report of the "
                         "first EVAL)")
    ap.add_argument("--max-frames", type=positive_int, default=12, metavar="N",
                    help="most frames per contact sheet, evenly spaced over the saved ones (default: 12)")
    ap.add_argument("--dpi", type=bounded_int(*DPI_RANGE), default=150,
                    help="resolution of the PNG figures in dots per inch (default: 150)")
    console.add_verbosity(ap)
    return ap


def _run(args) -> int:
    out = args.out if args.out is not None else Path(args.evals[0]) / "report"
    res = write_report(args.evals, out, max_frames=args.max_frames, dpi=args.dpi)
    print(res["table"])
    print(f"\nwrote {len(res['figures'])} figures, table.md, table.csv and index.html (open it in a browser) to {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.report``; returns the exit code (see the epilog)."""
    return run_main(build_parser(), argv, _run)
