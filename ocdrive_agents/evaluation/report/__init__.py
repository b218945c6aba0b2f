"""Pictures and tables of closed-loop evaluations (the paper's Figs. 4-8 and the metric tables).

The command is ``python -m ocdrive_agents.report EVAL [EVAL ...] --out DIR``; what it writes is
described in :mod:`.cli`. The room's parts, each importable on its own:

* :mod:`.load`: :class:`Evaluation`, :func:`load_evaluation`, :func:`load_frame`, the checks
  of ``metrics.json`` and the rollout records, :class:`ReportError`;
* :mod:`.frames`: :func:`draw_attention_frame` (one camera frame with its boxes coloured by
  selector weight, or its attention map, and the action), :func:`place_labels` (weight labels
  that do not overlap) and :func:`plot_frames` (contact sheets);
* :mod:`.figures`: :func:`performance_figure` / :func:`plot_performance` (Fig. 5, the distance
  panel on a log axis) and :func:`plot_interventions` (Fig. 6);
* :mod:`.maps`: :func:`plot_location_map` and :func:`plot_maps` (Fig. 7);
* :mod:`.tables`: :func:`metrics_rows`, :func:`markdown_table`, :func:`write_tables`;
* :mod:`.style`: colours, number formatting, figure helpers;
* :mod:`.cli`: :func:`write_report` (all of the above) and :func:`main`.
"""

from .cli import DPI_RANGE, build_parser, main, write_report
from .figures import LOG_METRICS, PERFORMANCE_METRICS, performance_figure, plot_interventions, plot_performance
from .frames import draw_attention_frame, place_labels, plot_frames, weight_colors
from .load import SCHEMA_VERSION, STATS, Evaluation, ReportError, load_evaluation, load_frame
from .maps import EXPERT_DASH, plot_location_map, plot_maps
from .style import CAUSE_COLORS, FAMILIES, MODEL_COLORS, NOISY_HATCH, OTHER_COLORS
from .tables import TABLE_COLUMNS, markdown_table, metrics_rows, write_tables

__all__ = ["CAUSE_COLORS", "DPI_RANGE", "EXPERT_DASH", "FAMILIES", "LOG_METRICS", "MODEL_COLORS", "NOISY_HATCH",
           "OTHER_COLORS", "PERFORMANCE_METRICS", "SCHEMA_VERSION", "STATS", "TABLE_COLUMNS", "Evaluation", "ReportError",
           "build_parser", "draw_attention_frame", "load_evaluation", "load_frame", "main", "markdown_table",
           "metrics_rows", "performance_figure", "place_labels", "plot_frames", "plot_interventions", "plot_location_map", "plot_maps",
           "plot_performance", "weight_colors", "write_report", "write_tables"]
