"""What happened before each incident of a rollout: its context class and a strip of frames.

**Context classes** (:func:`classify`; ``experiments.diagnose`` counts them too): each incident
of the protocol (:mod:`ocdrive_agents.evaluation.protocol`) is put in a class from the frames up
to it (:class:`Frame`):

* ``stuck``: ``red light`` (the light that governs the ego was red or yellow), ``expert would go``
  (the expert's own label was fast or slow, on green or without a light: the go cue was there),
  ``expert waits too`` (the expert would stop as well: a queue, crossing traffic);
* ``offroad`` and ``collision``: ``turn`` (a left or right command within 3 s), ``straight
  through`` (a straight command), ``lane`` (follow-the-lane, away from intersections), and with
  ``wrong way`` when the route was left (a route deviation) in the 5 s before.

**Frame strips** (:class:`IncidentRecorder`, a hook of the rollout's driving loop): while the
agent drives, the recorder keeps the last :data:`STRIP_SECONDS` of observations with what the
driver made of them (its action; for a policy with a selector its weights and the boxes it
selected, :func:`~ocdrive_agents.evaluation.report.frames.model_view`; a pixel-attention map) and the
privileged expert's label of each frame, and at every incident draws
:data:`STRIP_TILES` frames over those seconds plus the frame of the incident itself, each as the
evaluation's videos draw it
(:func:`~ocdrive_agents.evaluation.report.frames.draw_attention_frame`), into one JPEG. Under
``OUT/incidents/`` an evaluation holds, for rollout ``k`` of a location (the stem of its record
``rollouts/<scene>_<location>_r<k>.json``):

* ``<stem>_r<k>_<i>.jpg``: the strip of its ``i``-th incident;
* ``<stem>_r<k>.json``: every incident's context class, command, light, the strip's name and,
  per frame of the strip, its time before the incident, the action, the expert's label and the
  selected boxes' weights (:func:`incidents_file`; written when the rollout ends, before its
  record, so a record written by this version always has one; an older record has none).

Every file is written atomically; nothing here touches the world, the driver or the rollout's
record, so the metrics are those of a rollout without the recorder. What it costs is nearly all
the expert's label (0.7-1.3 ms, the expert planning the frame as it would drive it, about a
fifth of a learned model's whole frame on one core): so the expert is asked only on the frames
the agent drives and there every :data:`LABEL_EVERY` th frame (a quarter of a second), its label
carried in between, and its timers run at the world's pace (:class:`_EveryKth`). The strips are
drawn only at an incident (about 50 kB each).
"""

from __future__ import annotations

import json
import math
from collections import deque
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ocdrive_env.control import ACTION_NAMES, STOP
from ocdrive_env.spec import COMMANDS, FRAME_HZ

from ocdrive_agents.driving import Hooks

TURN_WINDOW_S = 3.0
WRONG_WAY_WINDOW_S = 5.0
STRIP_SECONDS = 3.0
"""How far back a strip reaches before the incident."""
STRIP_TILES = 5
"""Frames of a strip over :data:`STRIP_SECONDS` (the first that far back, the last the frame the
agent acted on before the incident), followed by the frame of the incident itself."""
STRIP_SCALE = 2
JPEG_QUALITY = 80
INCIDENT_DIR = "incidents"
LABEL_EVERY = 3
"""The expert is asked for its label every this many frames the agent drives (its label carried
in between): the label is nearly all the recorder's cost."""


class Frame(NamedTuple):
    """What the context of an incident is read from, for one frame."""

    t: int
    command: int            #: route command index (:data:`~ocdrive_env.spec.COMMANDS`)
    intersection_m: float   #: to the next stop line (negative: past it, in the box)
    light: str              #: the governing light's state, or "none"
    speed: float
    lon: int                #: the driver's longitudinal action, -1 while the expert drives
    driver_acted: bool
    expert_lon: int         #: the expert's longitudinal label here (-1: not asked)
    deviations: int         #: route deviations so far


def frames_of(seconds: float) -> int:
    return int(round(seconds * FRAME_HZ))


def classify(incident: dict, rows: Sequence[Frame]) -> str:
    """The context class of one incident (``rows``: the :class:`Frame` s up to it, the last the
    frame whose step ended in the incident; the last :func:`frames_of` ``(WRONG_WAY_WINDOW_S)``
    + 1 of them are enough)."""
    now = rows[-1]
    if incident["cause"] == "stuck":
        if now.light in ("red", "yellow"):
            return "red light"
        return "expert would go" if now.expert_lon != STOP else "expert waits too"
    t = len(rows) - 1
    commands = {COMMANDS[r.command] for r in rows[max(0, t - frames_of(TURN_WINDOW_S)):]}
    where = "turn" if commands & {"left", "right"} else "straight through" if "straight" in commands else "lane"
    before = rows[max(0, t - frames_of(WRONG_WAY_WINDOW_S))].deviations
    return where + (", wrong way" if now.deviations > before else "")


def context_of(incident: dict, rows: Sequence[Frame]) -> dict:
    """The incident's ``context`` class with the ``command``, ``light`` and ``intersection_m``
    (None where there is no stop line ahead) of its last frame."""
    now = rows[-1]
    m = float(now.intersection_m)
    return {"context": classify(incident, rows), "command": COMMANDS[now.command], "light": now.light,
            "intersection_m": round(m, 1) if math.isfinite(m) else None}


# ------------------------------------------------------------------------------ files
def _stem(location: str) -> str:
    return location.replace("/", "_")


def incidents_file(out: str | Path, location: str, k: int) -> Path:
    """``OUT/incidents/<scene>_<location>_r<k>.json`` of rollout ``k`` of ``location``."""
    return Path(out) / INCIDENT_DIR / f"{_stem(location)}_r{k}.json"


def strip_file(out: str | Path, location: str, k: int, i: int) -> Path:
    """``OUT/incidents/<scene>_<location>_r<k>_<i>.jpg``: the strip of incident ``i``."""
    return Path(out) / INCIDENT_DIR / f"{_stem(location)}_r{k}_{i}.jpg"


def rollout_files(out: str | Path, stem: str) -> list[Path]:
    """The incident files of the rollout whose record stem is ``stem`` (``urban_test-0_r2``)."""
    folder = Path(out) / INCIDENT_DIR
    if not folder.is_dir():
        return []
    return [folder / f"{stem}.json"] * (folder / f"{stem}.json").exists() + sorted(folder.glob(f"{stem}_*.jpg"))


def read_incidents(out: str | Path, record: dict) -> list[dict] | None:
    """The incident entries written for ``record`` (a rollout record of ``out``), one per
    incident of the record in its order, or None when there are none of this rollout (a
    rollout driven by an older version, or files that do not match the record)."""
    path = incidents_file(out, record["location"], int(record.get("rollout", 0)))
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    entries, incidents = doc.get("incidents"), record.get("incidents") or []
    if doc.get("seed") != record.get("seed") or not isinstance(entries, list) or len(entries) != len(incidents):
        return None
    for e, inc in zip(entries, incidents):
        if not isinstance(e, dict) or e.get("cause") != inc.get("cause") or e.get("time_s") != inc.get("time_s"):
            return None
    return entries


# ------------------------------------------------------------------------------ drawing
def _caption(tile: np.ndarray, lines: list[str], height: int) -> np.ndarray:
    import cv2

    band = np.full((height, tile.shape[1], 3), 16, np.uint8)
    for j, line in enumerate(lines):
        cv2.putText(band, line, (4, 13 + 14 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (235, 235, 235), 1, cv2.LINE_AA)
    return np.concatenate([band, tile], axis=0)


def _name(action) -> str:
    return "-" if action is None or action < 0 else ACTION_NAMES[action]


def draw_strip(frames: list[dict], incident_frame: dict | None = None) -> np.ndarray:
    """The strip ``uint8 [H, W, 3]`` RGB: each of ``frames`` (``image``, ``boxes``, ``box_mask``,
    ``weights``, ``kept``, ``attention``, ``action``, ``speed``, ``intervened``, ``dt_s`` (<= 0,
    seconds to the incident) and ``expert``, the expert's label or -1) drawn by
    :func:`~ocdrive_agents.evaluation.report.frames.draw_attention_frame` under a caption of its
    time and the expert's label, then ``incident_frame`` (the observation after the step of the
    incident), side by side."""
    from ocdrive_agents.evaluation.report.frames import draw_attention_frame

    tiles = []
    for f in frames + ([incident_frame] if incident_frame is not None else []):
        tile = draw_attention_frame(f["image"], f["boxes"], f["box_mask"], weights=f.get("weights"),
                                    kept=f.get("kept"), attention=f.get("attention"), action=f.get("action"),
                                    scale=STRIP_SCALE, intervened=bool(f.get("intervened")), speed=f.get("speed"))
        if f is incident_frame:
            lines = ["incident", "after the step"]
        else:
            lines = [f"{f['dt_s']:+.2f} s", f"expert: {_name(f.get('expert'))}" if f.get("expert", -1) >= 0
                     else "expert driving" if f.get("intervened") else "expert: -"]
        tiles.append(_caption(tile, lines, 32))
    gap = np.full((tiles[0].shape[0], 4, 3), 60, np.uint8)
    parts = []
    for j, tile in enumerate(tiles):
        parts += [gap, tile] if j else [tile]
    return np.concatenate(parts, axis=1)


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """``image`` (``uint8 [H, W, 3]`` RGB) as JPEG bytes."""
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("the strip could not be encoded as JPEG")
    return buf.tobytes()


# ------------------------------------------------------------------------------ the recorder
class _Config:
    """A world's config whose frame lasts ``k`` frames (``dt`` times ``k``)."""

    def __init__(self, config, k: int) -> None:
        self._config, self.dt = config, config.dt * k

    def __getattr__(self, name):
        return getattr(self._config, name)


class _EveryKth:
    """The world as an expert asked every ``k``-th frame sees it: the same world, each of its
    frames ``k`` frames long, so that the expert's timers (how long it waited at a stop line, a
    lane change) run at the world's pace."""

    def __init__(self, world, k: int) -> None:
        self._world, self.config = world, _Config(world.config, k)

    def __getattr__(self, name):
        return getattr(self._world, name)


def _top(weights, kept) -> list[float]:
    """The weights of the selected boxes, largest first (rounded)."""
    if weights is None:
        return []
    w = np.asarray(weights, np.float64)
    idx = np.flatnonzero(kept) if kept is not None else np.argsort(-w)[:0]
    return [round(float(v), 3) for v in sorted(w[idx], reverse=True)]


class IncidentRecorder(Hooks):
    """A hook of :func:`~ocdrive_agents.evaluation.protocol.drive_rollout` that writes, at every
    incident ``log`` (the rollout's :class:`~ocdrive_agents.evaluation.protocol.RolloutLog`)
    records, the strip of the seconds before it, and with :meth:`finish` the rollout's incident
    entries (see the module docstring). Put it after the protocol's own hooks: it reads the
    incidents the :class:`~ocdrive_agents.evaluation.protocol.Intervener` has just counted."""

    def __init__(self, env, agent, log, seed: int, out: str | Path, location: str, k: int) -> None:
        from ocdrive_env.expert import Expert, world_of

        from ocdrive_agents.evaluation.report.frames import model_view

        self.model_view = model_view
        self.env, self.agent, self.log, self.seed = env, agent, log, int(seed)
        self.out, self.location, self.k = Path(out), location, int(k)
        self.expert = Expert()
        self.expert.reset(env, seed=self.seed)
        self.world = _EveryKth(world_of(env), LABEL_EVERY)
        self.agent_frames, self.label = 0, -1
        self.rows: deque[Frame] = deque(maxlen=frames_of(WRONG_WAY_WINDOW_S) + 1)
        self.frames: deque[dict] = deque(maxlen=frames_of(STRIP_SECONDS) + 1)
        self.entries: list[dict] = []
        self.written: list[Path] = []

    def record(self, t, obs, info, action, command, driver_acted) -> None:
        if driver_acted:
            if self.rows and not self.rows[-1].driver_acted:
                self.expert.reset(self.env, seed=self.seed)     # after a take-over, as the protocol's own expert
                self.agent_frames = 0
            if self.agent_frames % LABEL_EVERY == 0:
                self.label = int(self.expert.label(self.world))
            self.agent_frames += 1
            expert = self.label
        else:
            expert = -1
        act = int(action) if driver_acted and isinstance(action, (int, np.integer)) else None
        self.rows.append(Frame(t, int(obs["command"][0]), float(info["intersection_m"]), str(info["light_state"]),
                               float(obs["speed"][0]), -1 if act is None else act % 3, bool(driver_acted),
                               -1 if expert < 0 else expert % 3, int(info["route_deviations"])))
        weights, kept, attention = self.model_view(self.agent, obs, not driver_acted)
        self.frames.append({"t": t, "image": np.array(obs["image"]), "boxes": np.array(obs["boxes"]),
                            "box_mask": np.array(obs["box_mask"]), "weights": weights, "kept": kept,
                            "attention": attention, "action": act, "speed": float(obs["speed"][0]),
                            "intervened": not driver_acted, "expert": expert})

    def stepped(self, t, obs, info):
        while len(self.entries) < len(self.log.incidents):
            self._incident(len(self.entries), self.log.incidents[len(self.entries)], obs)
        return obs, info

    def _strip_frames(self) -> list[dict]:
        now = self.frames[-1]["t"]
        by_t = {f["t"]: f for f in self.frames}
        span = frames_of(STRIP_SECONDS)
        wanted = dict.fromkeys(now - round(span * j / (STRIP_TILES - 1)) for j in range(STRIP_TILES - 1, -1, -1))
        return [{**by_t[t], "dt_s": (t - now) / FRAME_HZ} for t in wanted if t in by_t]

    def _incident(self, i: int, incident: dict, obs) -> None:
        entry = {"index": i, "cause": incident["cause"], "kind": incident.get("kind"), "time_s": incident["time_s"],
                 **context_of(incident, list(self.rows))}
        frames = self._strip_frames()
        after = {"image": obs["image"], "boxes": obs["boxes"], "box_mask": obs["box_mask"],
                 "speed": float(obs["speed"][0])}
        from ocdrive_agents.files import atomic_write

        path = strip_file(self.out, self.location, self.k, i)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = encode_jpeg(draw_strip(frames, after))
        atomic_write(path, lambda tmp: tmp.write_bytes(data))
        self.written.append(path)
        entry["strip"] = path.name
        entry["frames"] = [{"dt_s": round(f["dt_s"], 3), "action": _name(f["action"]), "expert": _name(f["expert"]),
                            "speed": round(f["speed"], 2), "intervened": f["intervened"],
                            "selected": _top(f["weights"], f["kept"])} for f in frames]
        self.entries.append(entry)

    def finish(self, record: dict) -> Path:
        """Write the rollout's incident entries (``incidents/<stem>_r<k>.json``) for its ``record``."""
        from ocdrive_agents.files import write_json

        path = incidents_file(self.out, self.location, self.k)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"location": self.location, "rollout": self.k, "seed": record.get("seed"),
               "strip": {"seconds": STRIP_SECONDS, "tiles": STRIP_TILES, "scale": STRIP_SCALE},
               "incidents": self.entries}
        return write_json(path, doc, indent=1)


__all__ = ["TURN_WINDOW_S", "WRONG_WAY_WINDOW_S", "STRIP_SECONDS", "STRIP_TILES", "INCIDENT_DIR", "Frame",
           "frames_of", "classify", "context_of", "incidents_file", "strip_file", "rollout_files", "read_incidents",
           "draw_strip", "encode_jpeg", "IncidentRecorder"]
