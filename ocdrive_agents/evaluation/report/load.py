"""Reading the report's inputs: evaluation directories and saved frames, checked on the way in.

An evaluation directory is what ``python -m ocdrive_agents.rollout --out DIR`` writes:
``metrics.json`` (schema version :data:`SCHEMA_VERSION`), ``rollouts/*.json`` and, with
``--video``, ``frames/*.npz``. Everything malformed is a :class:`ReportError` that names the file.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocdrive_env.spec import BOX_STREAMS, COLLISION_KINDS, SCENES

from ocdrive_agents.names import INCIDENT_CAUSES
from ocdrive_env.errors import OCDriveError

SCHEMA_VERSION = 1
STATS = ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
         "distance_between_interventions_m")
"""The statistics every scope of ``metrics.json`` holds, each ``{"mean", "ci_low", "ci_high"}``."""
OPTIONAL_STATS = ("red_lights", "red_lights_per_100m", "driving_score", "route_completion", "infraction_penalty")
"""Statistics added later (red lights run, since the towns have lights): an older ``metrics.json``
without them still loads, and they read as NaN ("n/a" in the tables)."""

_BOX_SUFFIX = re.compile(r"\s*\((" + "|".join(map(re.escape, BOX_STREAMS)) + r")\)\s*$")
_HINT = "give a directory written by python -m ocdrive_agents.rollout --out DIR"


class ReportError(OCDriveError):
    """An evaluation directory (or a frame) the report cannot read: the message names the file and what to do."""


@dataclass
class Evaluation:
    """One evaluation directory, read and checked.

    Attributes:
        path: the directory.
        metrics: the parsed ``metrics.json`` (missing statistics read as NaN).
        rollouts: the rollout records (``rollouts/*.json``, else ``metrics.json``'s ``rollouts``).
        frames: the saved frames ``frames/*.npz``, sorted by name.
        name: the label shown in figures (``metrics["label"]``, made unique by the report).
    """

    path: Path
    metrics: dict
    rollouts: list[dict] = field(default_factory=list)
    frames: list[Path] = field(default_factory=list)
    name: str = ""

    @property
    def model(self) -> str:
        return str(self.metrics.get("model") or "unknown")

    @property
    def boxes(self) -> str | None:
        b = self.metrics.get("boxes")
        return None if b is None else str(b)

    @property
    def group(self) -> str:
        """The label without its box suffix: "sparse (gt)" -> "sparse" (bars of one group sit together)."""
        return _BOX_SUFFIX.sub("", self.name) or self.model

    def scopes(self) -> list[tuple[str, dict]]:
        """``[("overall", M), ("urban", M), ("highway", M), ("urban/test-0", M), ...]``."""
        m = self.metrics
        out = [("overall", m["overall"])]
        out += [(k, m["per_scene"][k]) for k in scene_order(m.get("per_scene", {}))]
        out += [(k, v) for k, v in sorted(m.get("per_location", {}).items())]
        return out


def scene_order(keys) -> list[str]:
    """``keys`` with the known scenes first, in :data:`~ocdrive_env.spec.SCENES` order, then the rest sorted."""
    return [s for s in SCENES if s in keys] + sorted(k for k in keys if k not in SCENES)


# ------------------------------------------------------------------------------ checks
def _number(where: str, value) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ReportError(f"{where} is {value!r}; expected a number")
    return float(value)


def _check_m(src: Path, where: str, m) -> dict:
    """One scope's metrics, in place: statistics as floats (NaN when missing), counts as ints."""
    if not isinstance(m, dict):
        raise ReportError(f"{src}: {where} is {type(m).__name__}, expected an object of metrics "
                          f"(schema_version {SCHEMA_VERSION}, see ocdrive_agents.evaluate)")
    for key in STATS:
        st = m.get(key)
        if not isinstance(st, dict) or "mean" not in st:
            raise ReportError(f"{src}: {where}.{key} is missing or has no 'mean'; expected "
                              f'{{"mean": x, "ci_low": x, "ci_high": x}} (schema_version {SCHEMA_VERSION}); '
                              "rerun python -m ocdrive_agents.rollout to rewrite it")
        for part in ("mean", "ci_low", "ci_high"):
            st[part] = _number(f"{src}: {where}.{key}.{part}", st.get(part))
    for key in OPTIONAL_STATS:
        st = m.get(key)
        if not isinstance(st, dict):
            st = m[key] = {}
        for part in ("mean", "ci_low", "ci_high"):
            st[part] = _number(f"{src}: {where}.{key}.{part}", st.get(part))
    m["n_rollouts"] = int(_number(f"{src}: {where}.n_rollouts", m.get("n_rollouts", 0)) or 0)
    for key, names in (("collisions_by_kind", COLLISION_KINDS), ("interventions_by_cause", INCIDENT_CAUSES)):
        d = m.get(key) or {}
        if not isinstance(d, dict):
            raise ReportError(f"{src}: {where}.{key} is {d!r}; expected counts by {', '.join(names)}")
        m[key] = {n: int(_number(f"{src}: {where}.{key}.{n}", d.get(n, 0)) or 0) for n in names} | \
            {n: int(_number(f"{src}: {where}.{key}.{n}", v) or 0) for n, v in d.items() if n not in names}
    lst = m.get("distance_between_interventions_list") or []
    if not isinstance(lst, list):
        raise ReportError(f"{src}: {where}.distance_between_interventions_list is {lst!r}; expected a list of metres")
    m["distance_between_interventions_list"] = [_number(f"{src}: {where}.distance_between_interventions_list", v)
                                                for v in lst]
    return m


def _read_json(path: Path, what: str):
    try:
        text = path.read_text()
    except OSError as exc:
        raise ReportError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}); "
                          f"it should be the {what} written by python -m ocdrive_agents.rollout") from None


def _check_rollout(src: Path, r) -> dict:
    if not isinstance(r, dict) or not isinstance(r.get("location"), str):
        raise ReportError(f"{src}: a rollout record has no 'location'; expected the rollout JSON written by "
                          "python -m ocdrive_agents.rollout")
    traj = r.get("trajectory")
    if traj is not None:
        if not isinstance(traj, dict):
            raise ReportError(f"{src}: trajectory is {type(traj).__name__}; expected {{t, x, y, intervened}} lists")
        n = {k: len(traj.get(k) or []) for k in ("x", "y")}
        if n["x"] != n["y"]:
            raise ReportError(f"{src}: trajectory has {n['x']} x but {n['y']} y values; they must be equally long")
        iv = traj.get("intervened") or []
        if iv and len(iv) != n["x"]:
            raise ReportError(f"{src}: trajectory has {n['x']} points but {len(iv)} intervened flags")
    inc = r.get("incidents") or []
    if not isinstance(inc, list) or not all(isinstance(i, dict) for i in inc):
        raise ReportError(f"{src}: incidents is not a list of objects")
    r.setdefault("scene", r["location"].split("/")[0])
    return r


# ------------------------------------------------------------------------------ reading
def _read_metrics(p: Path) -> dict:
    """``p/metrics.json``, checked: the overall, per-scene and per-location metrics."""
    mpath = p / "metrics.json"
    if not mpath.is_file():
        raise ReportError(f"{p} has no metrics.json; {_HINT} (an unfinished rollout writes it at the end)")
    m = _read_json(mpath, "metrics")
    if not isinstance(m, dict):
        raise ReportError(f"{mpath} holds a {type(m).__name__}; expected an object with overall, per_scene, "
                          "per_location and rollouts")
    version = m.get("schema_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise ReportError(f"{mpath} has schema_version {version!r}; this report reads version {SCHEMA_VERSION}")
    if "overall" not in m:
        raise ReportError(f"{mpath} has no 'overall' metrics; expected schema_version {SCHEMA_VERSION} "
                          "(overall, per_scene, per_location, rollouts)")
    _check_m(mpath, "overall", m["overall"])
    for key in ("per_scene", "per_location"):
        d = m.setdefault(key, {})
        if not isinstance(d, dict):
            raise ReportError(f"{mpath}: {key} is {type(d).__name__}; expected an object of metrics by name")
        for name, mm in d.items():
            _check_m(mpath, f"{key}[{name!r}]", mm)
    return m


def _read_rollouts(p: Path, m: dict) -> list[dict]:
    """The rollout records of ``p/rollouts/*.json``, else of ``metrics.json``, by location and index."""
    rdir = p / "rollouts"
    if rdir.is_dir():
        rollouts = [_check_rollout(f, _read_json(f, "rollout record")) for f in sorted(rdir.glob("*.json"))]
    else:
        mpath = p / "metrics.json"
        rs = m.get("rollouts") or []
        if not isinstance(rs, list):
            raise ReportError(f"{mpath}: rollouts is {type(rs).__name__}; expected a list of rollout records")
        rollouts = [_check_rollout(mpath, r) for r in rs]
    rollouts.sort(key=lambda r: (r["location"], r.get("rollout", 0)))
    return rollouts


def load_evaluation(path: str | Path) -> Evaluation:
    """Read and check one evaluation directory.

    Raises:
        ReportError: the directory, its ``metrics.json`` or a rollout file is missing or malformed.
    """
    p = Path(path)
    if not p.exists():
        raise ReportError(f"evaluation directory {p} does not exist; {_HINT}")
    if not p.is_dir():
        raise ReportError(f"{p} is not a directory; {_HINT}")
    m = _read_metrics(p)
    rollouts = _read_rollouts(p, m)
    frames = sorted((p / "frames").glob("*.npz")) if (p / "frames").is_dir() else []
    label = m.get("label") or (f"{m.get('model')} ({m.get('boxes')})" if m.get("model") and m.get("boxes")
                               else m.get("model") or p.name)
    return Evaluation(path=p, metrics=m, rollouts=rollouts, frames=frames, name=str(label))


def load_frame(path: str | Path) -> dict:
    """One saved frame (``frames/*.npz``) as keyword arguments of
    :func:`~ocdrive_agents.evaluation.report.frames.draw_attention_frame`."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ReportError(f"cannot read frame {p}: {exc}") from None
    missing = [k for k in ("image", "boxes", "box_mask") if k not in d]
    if missing:
        raise ReportError(f"frame {p} has no {', '.join(missing)}; expected image, boxes, box_mask "
                          "(and optionally weights, kept, attention, action, speed, intervened)")
    out = {k: d[k] for k in ("image", "boxes", "box_mask", "weights", "kept", "attention") if k in d}
    if "action" in d:
        out["action"] = int(d["action"])
    if "speed" in d:
        out["speed"] = float(np.asarray(d["speed"]).reshape(-1)[0])
    out["intervened"] = bool(d["intervened"]) if "intervened" in d else False
    return out


def unique_names(evals: list[Evaluation]) -> None:
    """Make the evaluations' names unique, in place: a repeated name gets its directory appended."""
    seen: dict[str, int] = {}
    for e in evals:
        seen[e.name] = seen.get(e.name, 0) + 1
    for e in evals:
        if seen[e.name] > 1:
            e.name = f"{e.name} [{e.path.parent.name + '/' if e.path.parent.name else ''}{e.path.name}]"


def protocol_note(evals: list[Evaluation]) -> str:
    """The protocol the evaluations share ("3 rollouts x 2 min per location"), a note when they differ,
    or "" when unknown."""
    ps = {json.dumps(e.metrics.get("protocol") or {}, sort_keys=True) for e in evals}
    if len(ps) != 1:
        return "protocols differ between evaluations"
    p = json.loads(ps.pop())
    if not p:
        return ""
    return f"{p.get('rollouts', '?')} rollouts x {p.get('minutes', '?'):g} min per location" \
        if isinstance(p.get("minutes"), (int, float)) else ""
