"""The shipped pretrained backbone and how a model starts from it (``--backbone-init pretrained``).

:data:`BACKBONE_FILE` (``ocdrive_agents/policies/pretrained/backbone.safetensors``) holds the weights
of the small backbone (:class:`~ocdrive_agents.policies.backbones.SmallBackbone` with the default
``channels``) pretrained in the world on the renderer's per-pixel classes
(:mod:`ocdrive_agents.pretrain`); :data:`INFO_FILE` beside it says which commands and data made
them and how well the pretrained network segments held-out frames. Every model of the family has
this backbone, so all six start from the same weights; only the backbone is loaded, the heads
start from their usual initialisation.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import torch

from ocdrive_agents.policies.config import ModelError

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
BACKBONE_FILE = PRETRAINED_DIR / "backbone.safetensors"
"""The shipped pretrained backbone weights."""
INFO_FILE = PRETRAINED_DIR / "backbone.json"
"""What made them: the commands, the data, the held-out figures and the weights' SHA-256."""
BACKBONE_INITS: tuple[str, ...] = ("scratch", "pretrained")
"""How a model's backbone starts (``TrainConfig.backbone_init``): ``scratch`` (Kaiming, the
default) or ``pretrained`` (:data:`BACKBONE_FILE`)."""


def info_path(weights: str | Path) -> Path:
    """The JSON that goes with a backbone weights file."""
    return Path(weights).with_suffix(".json")


def save_backbone(state: Mapping[str, torch.Tensor], info: dict[str, Any], to: str | Path = BACKBONE_FILE) -> Path:
    """Write backbone weights ``state`` (keys of the backbone module, e.g. ``net.0.weight``) to
    ``to`` and ``info`` with the weights' SHA-256 to :func:`info_path` of it."""
    from safetensors.torch import save

    to = Path(to)
    to.parent.mkdir(parents=True, exist_ok=True)
    blob = save({k: v.detach().cpu().contiguous() for k, v in state.items()})
    to.write_bytes(blob)
    doc = dict(info, weights=to.name, weights_sha256=hashlib.sha256(blob).hexdigest())
    info_path(to).write_text(json.dumps(doc, indent=2) + "\n")
    return to


def read_backbone(path: str | Path | None = None) -> dict[str, torch.Tensor]:
    """The backbone weights of ``path`` (None: :data:`BACKBONE_FILE`), checked against the SHA-256
    of their JSON; :class:`~ocdrive_agents.policies.ModelError` in one line when missing or damaged."""
    from safetensors.torch import load

    path = Path(BACKBONE_FILE if path is None else path)
    meta = info_path(path)
    if not path.is_file() or not meta.is_file():
        raise ModelError(f"pretrained backbone {path} (or its {meta.name}) is missing; reinstall the package, "
                         "make it with python -m ocdrive_agents.pretrain, or train with --backbone-init scratch")
    blob = path.read_bytes()
    try:
        expected = json.loads(meta.read_text()).get("weights_sha256")
    except (OSError, ValueError) as exc:
        raise ModelError(f"pretrained backbone info {meta} is not JSON ({exc}); reinstall the package") from None
    if expected != hashlib.sha256(blob).hexdigest():
        raise ModelError(f"pretrained backbone {path} is damaged (its SHA-256 is not the one {meta.name} records); "
                         "reinstall the package or train with --backbone-init scratch")
    try:
        return load(blob)
    except Exception as exc:  # safetensors raises its own SafetensorError
        raise ModelError(f"pretrained backbone {path} is not a safetensors file ({exc})") from None


def load_pretrained_backbone(model: torch.nn.Module, path: str | Path | None = None) -> None:
    """Copy the pretrained backbone of ``path`` (None: :data:`BACKBONE_FILE`) into ``model.backbone`` (an
    :class:`~ocdrive_agents.policies.OCDrivePolicy`); :class:`~ocdrive_agents.policies.ModelError`
    if the model's backbone is not the one the weights were trained for."""
    state = read_backbone(path)
    own = model.backbone.state_dict()
    if set(own) != set(state) or any(tuple(own[k].shape) != tuple(state[k].shape) for k in own):
        shapes = {k: tuple(v.shape) for k, v in own.items()}
        raise ModelError(f"the pretrained backbone {Path(BACKBONE_FILE if path is None else path).name} does not fit this model's backbone "
                         f"({getattr(model, 'config', None) and model.config.backbone} {shapes}); it is the small "
                         "backbone of the default channels: train with --backbone-init scratch")
    with torch.no_grad():
        for k, v in own.items():
            v.copy_(state[k])


__all__ = ["BACKBONE_FILE", "INFO_FILE", "BACKBONE_INITS", "PRETRAINED_DIR", "info_path", "save_backbone",
           "read_backbone", "load_pretrained_backbone"]
