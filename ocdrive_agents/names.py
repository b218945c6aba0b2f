"""The agents' side's fixed names, each defined here once and imported everywhere else.

The model family of the paper and how tables label it, the reference drivers, the incident
causes of closed-loop evaluation, and the checkpoint naming scheme. The world's facts (env ids,
scenes, box streams, frame rate, collision kinds) are in :mod:`ocdrive_env.spec`; import them from
there (their old names here still work, with a :class:`DeprecationWarning`).
"""

from __future__ import annotations

import warnings
from pathlib import Path

from ocdrive_env import spec as _spec

MODEL_NAMES: tuple[str, ...] = ("baseline", "pixel_attention", "dense", "sparse", "sparse_concat", "heuristic")
"""The paper's six policies, in its order."""

OBJECT_MODELS: tuple[str, ...] = ("dense", "sparse", "sparse_concat", "heuristic")
"""The object-centric models: their heads read boxes."""

OBJECT_AGNOSTIC: tuple[str, ...] = ("baseline", "pixel_attention")
"""The models that see only pixels."""

SELECTOR_MODELS: tuple[str, ...] = ("dense", "sparse", "sparse_concat")
"""The heads with a learned per-box selector."""

TOPK_MODELS: tuple[str, ...] = ("sparse", "sparse_concat", "heuristic")
"""The heads that keep only the top k boxes."""

REFERENCE_DRIVERS: tuple[str, ...] = ("expert", "expert-pid", "expert-pid-soft", "straight-fast")
"""Drivers that need no checkpoint: the privileged expert, its discretised action through the
shared PID (the bound of every learned policy executed by its argmax), the same with soft lateral
control (the bound of a policy executed with ``lateral="expected"``: the label's speed, the
expert's curvature) and a constant straight-fast action (the floor)."""

LABELS: dict[str, str] = {
    "baseline": "baseline", "pixel_attention": "pixel attention", "dense": "dense object",
    "sparse": "sparse object", "sparse_concat": "sparse object concat", "heuristic": "heuristic selector",
    "expert": "expert", "expert-pid": "expert through PID",
    "expert-pid-soft": "expert through PID, soft lateral", "straight-fast": "straight, fast",
}
"""How tables and figures name each model and driver."""

INCIDENT_CAUSES: tuple[str, ...] = ("collision", "stuck", "offroad")
"""What starts an intervention in closed-loop evaluation."""

CAUSE_LABELS: dict[str, str] = {"collision": "collision", "stuck": "stuck", "offroad": "off-road"}
"""How tables and figures name each incident cause."""


def run_name(scene: str, model: str, boxes: str) -> str:
    """The one naming scheme of training runs and shipped checkpoints: ``<scene>-<model>-<boxes>``
    (``urban-sparse-gt``); the standard place of your own is ``runs/<run_name>``."""
    return f"{scene}-{model}-{boxes}"


SHIPPED = Path(__file__).resolve().parent / "checkpoints"
"""The package's own trained models (the medium study's, ``checkpoints/README.md``), used when there is no
run of your own."""


def shipped_checkpoint(scene: str, model: str, boxes: str = "gt") -> Path:
    """Where the package's own trained model of ``scene``/``model``/``boxes`` is (it may not exist):
    ``ocdrive_agents/checkpoints/<scene>-<model>-<boxes>``."""
    return SHIPPED / run_name(scene, model, boxes)


_FROM_SPEC = ("BOX_STREAMS", "COLLISION_KINDS", "ENV_SCENES", "FRAME_HZ", "SCENE_ENV_IDS", "SCENES")


def __getattr__(name: str):
    """The world's facts, once re-exported here: deprecated, import them from ocdrive_env.spec."""
    if name in _FROM_SPEC:
        warnings.warn(f"ocdrive_agents.names.{name} is deprecated: import it from ocdrive_env.spec",
                      DeprecationWarning, stacklevel=2)
        return getattr(_spec, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["MODEL_NAMES", "OBJECT_MODELS", "OBJECT_AGNOSTIC", "SELECTOR_MODELS", "TOPK_MODELS", "REFERENCE_DRIVERS", "LABELS",
           "INCIDENT_CAUSES", "CAUSE_LABELS", "run_name", "SHIPPED", "shipped_checkpoint"]
