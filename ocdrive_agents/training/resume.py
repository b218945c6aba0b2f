"""The resume state of a run, ``<out>/resume/state.safetensors``: where an interrupted run goes on from.

It is one file, written atomically (:func:`ocdrive_agents.files.atomic_write`), so a kill at any
moment leaves the state of the last save or of the one before, never parts of two:

* tensors ``model.<name>`` (the model's state dict), ``optim.<param id>.<name>`` (every tensor
  of the optimizer's state) and ``torch_rng`` (torch's RNG);
* metadata ``format`` (``ocdrive-resume``), ``format_version``, ``step`` (the step the state was
  saved at), ``state`` (JSON: the position ``epoch``, ``batch``, ``step``, the run's
  ``settings`` and ``history``, the training log's ``window`` and the optimizer's
  ``param_groups``) and ``sha256``, a digest of the state and of every tensor's name, dtype,
  shape and bytes, checked on load with the step stamp.

A state written by the previous version (``resume/`` holding ``model.safetensors``,
``config.json``, ``optimizer.safetensors`` and ``state.json``, each renamed on its own) is still
read, when its parts are those of one save (the optimizer's step count is the state's step and
the files were written in their order); otherwise it is refused. The next save replaces it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import torch

from ocdrive_agents.files import TMP_SUFFIX, atomic_write
from ocdrive_agents.policies import CONFIG_FILE, WEIGHTS_FILE, OCDrivePolicy, load_weights_into
from ocdrive_agents.policies.checkpoint import read_checkpoint_weights
from ocdrive_agents.training.config import TrainError

RESUME_DIR = "resume"
STATE_FILE = "state.safetensors"
RESUME_FORMAT = "ocdrive-resume"
RESUME_VERSION = "2"
LEGACY_STATE_FILE = "state.json"
LEGACY_OPTIMIZER_FILE = "optimizer.safetensors"
LEGACY_FILES = (WEIGHTS_FILE, CONFIG_FILE, LEGACY_OPTIMIZER_FILE, LEGACY_STATE_FILE)
"""The files of the previous version's ``resume/``, in the order it wrote them."""
OPTIMIZER_FILE = LEGACY_OPTIMIZER_FILE           # the name the previous version exported


class Saved(NamedTuple):
    """A loaded resume state: the JSON state, the model's tensors, the optimizer's per-parameter
    state (param id -> name -> tensor) and torch's RNG state (or None)."""

    doc: dict[str, Any]
    model: dict[str, torch.Tensor]
    optim: dict[int, dict[str, torch.Tensor]]
    rng: torch.Tensor | None


def _digest(tensors: Mapping[str, torch.Tensor], text: str) -> str:
    """SHA-256 of ``text`` and of every tensor's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256(text.encode())
    for k in sorted(tensors):
        t = tensors[k]
        h.update(f"\0{k}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_resume(out: Path, model: OCDrivePolicy, opt: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """Write ``<out>/resume/state.safetensors`` in one atomic rename: the model, ``opt``'s state
    and param groups, torch's RNG, and ``state`` (the position, settings, history and log window)."""
    from safetensors.torch import save

    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    sd = opt.state_dict()
    for pid, st in sd["state"].items():
        for k, v in st.items():
            t = v if torch.is_tensor(v) else torch.tensor(v)
            tensors[f"optim.{pid}.{k}"] = t.detach().cpu().contiguous()
    tensors["torch_rng"] = torch.get_rng_state()
    text = json.dumps(dict(state, param_groups=[dict(g) for g in sd["param_groups"]]))
    blob = save(tensors, metadata={"format": RESUME_FORMAT, "format_version": RESUME_VERSION,
                                   "step": str(state["step"]), "state": text, "sha256": _digest(tensors, text)})
    d = out / RESUME_DIR
    d.mkdir(exist_ok=True)
    atomic_write(d / STATE_FILE, lambda tmp: tmp.write_bytes(blob))
    for name in LEGACY_FILES:                     # a state of the previous version, now replaced
        for p in (d / name, d / (name + TMP_SUFFIX)):
            p.unlink(missing_ok=True)


def has_resume(out: Path) -> bool:
    """Whether ``out`` holds a resume state (of this version or the previous one). Only the state
    file counts, never the folder: :func:`save_resume` creates ``resume/`` before it writes the
    first state, so a kill in between leaves the folder empty or holding only the state's
    ``.tmp``: a run that never saved (train starts it again), not one to resume."""
    d = out / RESUME_DIR
    return (d / STATE_FILE).is_file() or (d / LEGACY_STATE_FILE).is_file()


def load_resume(out: Path) -> Saved:
    """The resume state of ``out`` (see the module docstring), or :class:`TrainError` in one
    line when it is damaged or its parts do not belong together."""
    d = out / RESUME_DIR
    if not (d / STATE_FILE).is_file() and (d / LEGACY_STATE_FILE).is_file():
        return _load_legacy(d)
    path = d / STATE_FILE
    try:
        meta, tensors = _read(path)
        if meta.get("format") != RESUME_FORMAT or meta.get("format_version") != RESUME_VERSION:
            raise ValueError(f"format {meta.get('format')!r} version {meta.get('format_version')!r}, "
                             f"expected {RESUME_FORMAT!r} version {RESUME_VERSION}")
        text = meta.get("state", "")
        if meta.get("sha256") != _digest(tensors, text):
            raise ValueError("its contents do not match their sha256")
        doc = json.loads(text)
        if str(doc.get("step")) != meta.get("step"):
            raise ValueError(f"its step stamp {meta.get('step')!r} is not the state's step {doc.get('step')!r}")
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise TrainError(f"cannot resume from {path}: it is damaged ({str(exc).splitlines()[0]}); "
                         "start again with --overwrite") from None
    optim: dict[int, dict[str, torch.Tensor]] = {}
    for key, t in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            optim.setdefault(int(pid), {})[name] = t
    model = {k[len("model."):]: t for k, t in tensors.items() if k.startswith("model.")}
    return Saved(doc, model, optim, tensors.get("torch_rng"))


def _read(path: Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """The metadata and tensors of a safetensors file; ``ValueError`` when it is not one."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            return dict(fh.metadata() or {}), {k: fh.get_tensor(k) for k in fh.keys()}
    except OSError:
        raise
    except Exception as exc:  # safetensors raises its own SafetensorError
        raise ValueError(f"not a complete safetensors file: {exc}") from None


def _load_legacy(d: Path) -> Saved:
    """The previous version's ``resume/`` (four files renamed one by one), when they are of one save."""
    refuse = f"cannot resume from {d} (written by the previous version): "
    again = "; start again with --overwrite"
    try:
        doc = json.loads((d / LEGACY_STATE_FILE).read_text())
        model, _ = read_checkpoint_weights(d)
        _, flat = _read(d / LEGACY_OPTIMIZER_FILE)
        times = [(d / name).stat().st_mtime_ns for name in (WEIGHTS_FILE, LEGACY_OPTIMIZER_FILE, LEGACY_STATE_FILE)]
    except (OSError, ValueError, TypeError) as exc:   # a CheckpointError of its model is a ValueError
        raise TrainError(f"{refuse}{str(exc).splitlines()[0]}{again}") from None
    steps = [int(t.item()) for k, t in flat.items() if k.startswith("state.") and k.endswith(".step")]
    if (steps and max(steps) != doc.get("step")) or times != sorted(times):
        raise TrainError(f"{refuse}its model, optimizer and state.json are from different saves (it was cut "
                         f"off while saving){again}")
    optim: dict[int, dict[str, torch.Tensor]] = {}
    for key, t in flat.items():
        if key.startswith("state."):
            _, pid, name = key.split(".", 2)
            optim.setdefault(int(pid), {})[name] = t
    return Saved(doc, model, optim, flat.get("torch_rng"))


def restore(saved: Saved, model: OCDrivePolicy, opt: torch.optim.Optimizer, source: str) -> None:
    """Put the model, the optimizer state and torch's RNG of ``saved`` back."""
    load_weights_into(model, saved.model, source)
    opt.load_state_dict({"state": saved.optim, "param_groups": saved.doc["param_groups"]})
    if saved.rng is not None:
        torch.set_rng_state(saved.rng)


def settings_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """One line per key whose value differs between the settings ``a`` (there) and ``b`` (here)."""
    return [f"{k} {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


__all__ = ["RESUME_DIR", "STATE_FILE", "OPTIMIZER_FILE", "LEGACY_FILES", "Saved", "save_resume", "has_resume",
           "load_resume", "restore", "settings_differences"]
