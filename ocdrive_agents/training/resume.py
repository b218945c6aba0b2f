"""The resume state of a run, ``<out>/resume/``: where an interrupted run goes on from.

* a checkpoint of the model (:func:`~ocdrive_agents.policies.save_checkpoint`, ``extra={"resume": true}``);
* ``optimizer.safetensors``: every tensor of the optimizer's state as ``state.<param id>.<name>``,
  and torch's RNG state as ``torch_rng``;
* ``state.json``: the position (``epoch``, ``batch``, ``step``), the run's ``settings`` and
  ``history``, and the optimizer's ``param_groups``.

Each file is written atomically (:func:`ocdrive_agents.files.atomic_write`), in that order.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ocdrive_env.errors import OCDriveError

from ocdrive_agents.files import atomic_write, write_json
from ocdrive_agents.policies import OCDrivePolicy, load_checkpoint, save_checkpoint
from ocdrive_agents.training.config import TrainError

RESUME_DIR = "resume"
STATE_FILE = "state.json"
OPTIMIZER_FILE = "optimizer.safetensors"


def save_resume(out: Path, model: OCDrivePolicy, opt: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """Write ``<out>/resume/``: the model, ``opt``'s state and torch's RNG, and ``state`` (the
    position, settings and history) with the optimizer's param groups."""
    from safetensors.torch import save_file

    d = out / RESUME_DIR
    save_checkpoint(d, model, extra={"resume": True})
    flat, groups = {}, []
    sd = opt.state_dict()
    for pid, st in sd["state"].items():
        for k, v in st.items():
            t = v if torch.is_tensor(v) else torch.tensor(v)
            flat[f"state.{pid}.{k}"] = t.detach().cpu().contiguous()
    for g in sd["param_groups"]:
        groups.append({k: v for k, v in g.items()})
    flat["torch_rng"] = torch.get_rng_state()
    atomic_write(d / OPTIMIZER_FILE, lambda tmp: save_file(flat, str(tmp)))
    write_json(d / STATE_FILE, dict(state, param_groups=groups))


def load_resume(out: Path) -> tuple[OCDrivePolicy, dict[str, Any]]:
    """The model of ``<out>/resume/`` and ``{"doc": state.json, "flat": optimizer tensors}``."""
    from safetensors import safe_open

    d = out / RESUME_DIR
    try:
        model, _ = load_checkpoint(d)
        doc = json.loads((d / STATE_FILE).read_text())
        with safe_open(str(d / OPTIMIZER_FILE), framework="pt", device="cpu") as fh:
            flat = {k: fh.get_tensor(k) for k in fh.keys()}
    except (OSError, ValueError, json.JSONDecodeError, OCDriveError) as exc:
        raise TrainError(f"cannot resume from {d}: {str(exc).splitlines()[0]}; start again with --overwrite") from None
    return model, {"doc": doc, "flat": flat}


def restore_optimizer(opt: torch.optim.Optimizer, saved: dict[str, Any]) -> None:
    """Put the optimizer state and torch's RNG of :func:`load_resume`'s ``saved`` back."""
    flat, doc = saved["flat"], saved["doc"]
    state: dict = {}
    for key, t in flat.items():
        if not key.startswith("state."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = t
    opt.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
    if "torch_rng" in flat:
        torch.set_rng_state(flat["torch_rng"])


def settings_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """One line per key whose value differs between the settings ``a`` (there) and ``b`` (here)."""
    return [f"{k} {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


__all__ = ["RESUME_DIR", "STATE_FILE", "OPTIMIZER_FILE", "save_resume", "load_resume", "restore_optimizer",
           "settings_differences"]
