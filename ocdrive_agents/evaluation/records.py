"""The rollout folder of an evaluation: one record per rollout, each naming the agent that drove it.

``OUT/rollouts/<scene>_<location>_r<k>.json`` holds rollout ``k`` of a location (the schema of
:meth:`~ocdrive_agents.evaluation.protocol.RolloutLog.to_record`) plus

* ``rollout`` (``k``) and ``agent``: what drove it, :func:`agent_record`: the model name, the
  SHA-256 of its checkpoint's weights file (``None`` for a reference driver, which has none), how
  its output is executed (``execution``, only where it is not the argmax on every box), the box stream, the
  camera size and the protocol of one rollout (all of it but the number of rollouts);
* ``wall_s`` and ``frames_per_s``: how long it took (:data:`TIMING_KEYS`, the only fields that
  differ between two runs of the same rollout);
* ``sha256``: the SHA-256 of the rest of the record but the timing (:func:`seal`), so a damaged
  file is told from a finished rollout.

:func:`survey` reads what a folder holds before an evaluation starts. A finished rollout is
reused only when its record names the same agent and the planned seed; a damaged one of the plan
is driven again. A record of another evaluation (another agent, protocol or seed, or one written
before records named their agent, which cannot be verified) stops the evaluation with one line,
unless ``overwrite``: then those records, with their incident strips
(:mod:`~ocdrive_agents.evaluation.incidents`), the video and frames of a first rollout, and
``metrics.json`` / ``metrics.csv`` are deleted (nothing else is: only rollout records this tool
wrote) and the rollouts are driven again.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ocdrive_env.errors import OCDriveError

RECORD_DIR = "rollouts"
TIMING_KEYS: tuple[str, ...] = ("wall_s", "frames_per_s")
"""Fields of a record that say how long it took (left out of its checksum and of any comparison)."""
DIGEST_KEY = "sha256"
AGENT_KEYS: tuple[str, ...] = ("model", "checkpoint_sha256", "execution", "boxes", "image_size", "protocol")
"""What names the agent of a rollout, in the order a difference is reported."""
SCENE_FREE_KEYS: tuple[str, ...] = ("model", "boxes", "protocol")
"""The part of :data:`AGENT_KEYS` that does not depend on the scene's checkpoint."""
METRICS_FILES: tuple[str, ...] = ("metrics.json", "metrics.csv")
_NAME = re.compile(r"(?P<stem>[a-z]+_.+)_r(?P<k>\d+)\.json")


def rollout_file(out: Path, location: str, k: int) -> Path:
    """Where rollout ``k`` of ``location`` (``urban/test-2``) is kept under ``out``."""
    return Path(out) / RECORD_DIR / f"{location.replace('/', '_')}_r{k}.json"


def agent_record(model: str, checkpoint_sha256: str | None, boxes: str, image_size: tuple[int, int],
                 protocol: dict, execution: dict | None = None) -> dict:
    """The ``agent`` of a rollout record (see the module docstring); ``protocol`` is
    :func:`~ocdrive_agents.evaluation.protocol.rollout_protocol`; ``execution``: how a policy's
    output is executed where that is not the paper's argmax on every box (its config's ``lateral``
    and ``corner_accel``, and ``drop_top``: :func:`~ocdrive_agents.drivers.execution`): the same
    weights executed otherwise are another agent."""
    record = {"model": model, "checkpoint_sha256": checkpoint_sha256, "boxes": boxes,
              "image_size": [int(image_size[0]), int(image_size[1])], "protocol": dict(protocol)}
    if execution:
        record["execution"] = dict(execution)
    return record


def _digest(rec: dict) -> str:
    body = {k: v for k, v in rec.items() if k != DIGEST_KEY and k not in TIMING_KEYS}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def seal(rec: dict) -> dict:
    """``rec`` with its checksum (``sha256``) as the last field."""
    rec = {k: v for k, v in rec.items() if k != DIGEST_KEY}
    rec[DIGEST_KEY] = _digest(rec)
    return rec


def read_record(path: Path) -> tuple[str, dict | None]:
    """``("ok", record)``; ``("damaged", None)`` for a file that is not valid JSON or does not
    match its checksum; ``("foreign", None)`` for JSON that is not a rollout record."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return "damaged", None
    if not isinstance(rec, dict) or not isinstance(rec.get("location"), str) or "frames" not in rec:
        return "foreign", None
    if DIGEST_KEY in rec and rec[DIGEST_KEY] != _digest(rec):
        return "damaged", None
    return "ok", rec


def _show(key: str, value: Any) -> str:
    if key == "execution":
        if not value:
            return "the argmax execution"
        dropped = f" without its top {value['drop_top']} boxes" if value.get("drop_top") else ""
        lateral = value.get("lateral")
        return (f"{lateral} execution" if lateral else "the argmax execution") + dropped
    if key == "checkpoint_sha256":
        return "no checkpoint" if value is None else f"weights sha256 {str(value)[:12]}"
    if key == "image_size" and isinstance(value, list) and len(value) == 2:
        return f"image size {value[0]}x{value[1]}"
    if key == "boxes":
        return f"{value} boxes"
    return f"model {value}" if key == "model" else f"{key} {value!r}"


def difference(found: Any, expected: dict, keys: tuple[str, ...] = AGENT_KEYS) -> str | None:
    """How the ``agent`` of a record differs from ``expected`` (one phrase), or ``None``."""
    if not isinstance(found, dict):
        return "written before rollout records named their agent, so it cannot be verified"
    for key in keys:
        if key == "protocol" and isinstance(found.get(key), dict):
            for name, value in expected[key].items():
                if found[key].get(name) != value:
                    return f"a rollout with {name}={found[key].get(name)!r}, not {value!r}"
        elif found.get(key) != expected.get(key):
            return f"a rollout of {_show(key, found.get(key))}, not {_show(key, expected.get(key))}"
    return None


@dataclass
class Survey:
    """What a rollout folder holds for an evaluation (:func:`survey`)."""

    finished: dict[str, dict] = field(default_factory=dict)
    """The records to reuse, by file name."""
    damaged: list[Path] = field(default_factory=list)
    """Files of the plan that are damaged: their rollouts are driven again."""
    removed: list[Path] = field(default_factory=list)
    """Files of another evaluation deleted by ``overwrite``."""


def _conflict(rec: dict, planned: tuple[int, dict] | None, agents: dict[str, dict]) -> str | None:
    """Why ``rec`` does not belong to this evaluation, or ``None``."""
    if planned is not None:
        seed, agent = planned
        why = difference(rec.get("agent"), agent)
        if why is None and rec.get("seed") != seed:
            why = f"a rollout of seed {rec.get('seed')}, not {seed} (another --seed, or --locations in another order)"
        return why
    scene = rec.get("scene") or rec["location"].split("/")[0]
    if scene in agents:
        return difference(rec.get("agent"), agents[scene])
    return difference(rec.get("agent"), next(iter(agents.values())), SCENE_FREE_KEYS)


def _remove(out: Path, paths: list[Path]) -> None:
    """Delete rollout records of another evaluation, their incident strips, the video and frames
    of a first rollout, and the metrics written from them."""
    from ocdrive_agents.evaluation.incidents import rollout_files

    for path in paths:
        path.unlink(missing_ok=True)
        for strip in rollout_files(out, path.stem):
            strip.unlink(missing_ok=True)
        m = _NAME.fullmatch(path.name)
        if m and int(m.group("k")) == 0:
            (out / "videos" / f"{m.group('stem')}.mp4").unlink(missing_ok=True)
            own = re.compile(rf"{re.escape(m.group('stem'))}_\d+\.npz")
            for frame in (out / "frames").glob("*.npz"):
                if own.fullmatch(frame.name):
                    frame.unlink()
    for name in METRICS_FILES:
        (out / name).unlink(missing_ok=True)


def survey(out: Path, planned: dict[str, tuple[int, dict]], agents: dict[str, dict], overwrite: bool = False) -> Survey:
    """Read ``out``'s rollout records for an evaluation whose rollouts are ``planned``
    (``{file name: (seed, agent)}``) with ``agents`` (``{scene: agent}``, one per scene evaluated).

    Raises :class:`~ocdrive_env.errors.OCDriveError` (one line) when a record belongs to another
    evaluation, unless ``overwrite`` (see the module docstring).
    """
    out, result, conflicts = Path(out), Survey(), []
    for path in sorted((out / RECORD_DIR).glob("*.json")) if (out / RECORD_DIR).is_dir() else []:
        if not _NAME.fullmatch(path.name):
            continue
        status, rec = read_record(path)
        if status == "foreign" and path.name in planned:
            raise OCDriveError(f"{path} is not a rollout record written by python -m ocdrive_agents.rollout; move it "
                               "away or choose another --out")
        if status != "ok":
            if status == "damaged" and path.name in planned:
                result.damaged.append(path)
            continue
        why = _conflict(rec, planned.get(path.name), agents)
        if why is not None:
            conflicts.append((path, why))
        elif path.name in planned:
            result.finished[path.name] = rec
    if conflicts and not overwrite:
        path, why = conflicts[0]
        more = f" (and {len(conflicts) - 1} more)" if len(conflicts) > 1 else ""
        raise OCDriveError(f"{out} holds rollouts of another evaluation: {path.name} is {why}{more}; choose another "
                           f"--out, or pass --overwrite (overwrite=True) to delete them and drive these rollouts again")
    result.removed = [p for p, _ in conflicts]
    if result.removed:
        _remove(out, result.removed)
    return result


__all__ = ["RECORD_DIR", "TIMING_KEYS", "DIGEST_KEY", "AGENT_KEYS", "rollout_file", "agent_record", "seal",
           "read_record", "difference", "Survey", "survey"]
