"""The object-centric policy family of Wang et al. (paper section III, Algorithm 1, Figure 3).

Every model is one :class:`OCDrivePolicy`: the same convolutional backbone, then one of six
*heads* that turn its feature map into the vector a final linear layer maps to the 9 discrete
actions of :mod:`ocdrive_env.control` (and, optionally, to the 900 joint future-speed bins of the
paper's Table I). The heads are chosen by name (:data:`MODEL_NAMES`).

The room, one module per part:

* :mod:`~ocdrive_agents.policies.config`: :class:`ModelConfig` (what builds a policy) and the errors;
* :mod:`~ocdrive_agents.policies.backbones`: ``backbone="small"`` (the default), a plain CNN
  trained from scratch, sized for a 2-core CPU (:class:`SmallBackbone`); ``backbone="timm:<name>"``
  builds any ``timm`` model as a feature extractor (``timm`` is imported only then; pretrained
  weights come only from a local file, ``backbone_weights``, never from the network);
* :mod:`~ocdrive_agents.policies.heads`: the six heads, one class each, with the paper's notation;
* :mod:`~ocdrive_agents.policies.ops`: RoIAlign fast on a CPU, the masked softmax, top-k;
* :mod:`~ocdrive_agents.policies.policy`: :class:`OCDrivePolicy` (backbone + head + final layer), :func:`build_model`;
* :mod:`~ocdrive_agents.policies.checkpoint`: :func:`save_checkpoint` / :func:`load_checkpoint`
  (``model.safetensors`` + ``config.json``, no pickle);
* :mod:`~ocdrive_agents.policies.synthetic`: random batches shaped like the env's observations;
* :mod:`~ocdrive_agents.policies.bench`: the speed benchmark (not imported with the package:
  ``ocdrive_agents.policies.benchmark`` and ``format_benchmark`` load it when first used);
* :mod:`~ocdrive_agents.policies.export`: :class:`FixedShapePolicy` (the same logits with no
  data-dependent shape) and :func:`export_policy`, a policy as a TorchScript or ``torch.export``
  file that needs only torch and torchvision (``python -m ocdrive_agents.export_policy``);
* :mod:`~ocdrive_agents.policies.sb3`: the family as a Stable-Baselines3 features extractor
  (imported on its own: it needs ``stable_baselines3``).
"""

from ocdrive_agents.names import MODEL_NAMES, OBJECT_MODELS, SELECTOR_MODELS, TOPK_MODELS
from ocdrive_agents.policies.backbones import SmallBackbone, TimmBackbone, build_backbone
from ocdrive_agents.policies.checkpoint import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CONFIG_FILE, WEIGHTS_FILE,
                                                load_checkpoint, load_weights_into, read_checkpoint_config,
                                                read_checkpoint_weights, save_checkpoint)
from ocdrive_agents.policies.config import SPEED_SCALE_MPS, CheckpointError, ModelConfig, ModelError
from ocdrive_agents.policies.export import ExportError, FixedShapePolicy, export_policy, load_exported
from ocdrive_agents.policies.heads import HEADS, Head, HeadOutput, build_head
from ocdrive_agents.policies.ops import box_areas, fast_roi_align, masked_softmax, top_k_mask
from ocdrive_agents.policies.policy import OCDrivePolicy, PolicyOutput, build_model
from ocdrive_agents.policies.synthetic import synthetic_batch

__all__ = ["MODEL_NAMES", "OBJECT_MODELS", "SELECTOR_MODELS", "TOPK_MODELS", "ModelConfig", "ModelError",
           "CheckpointError", "SPEED_SCALE_MPS", "PolicyOutput", "OCDrivePolicy", "build_model", "Head", "HeadOutput",
           "HEADS", "build_head", "SmallBackbone", "TimmBackbone", "build_backbone", "fast_roi_align", "masked_softmax",
           "top_k_mask", "box_areas", "WEIGHTS_FILE", "CONFIG_FILE", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION",
           "save_checkpoint", "load_checkpoint", "read_checkpoint_config", "read_checkpoint_weights",
           "load_weights_into", "synthetic_batch", "benchmark", "format_benchmark", "FixedShapePolicy", "ExportError",
           "export_policy", "load_exported"]


def __getattr__(name: str):
    """``benchmark`` and ``format_benchmark``, from :mod:`~ocdrive_agents.policies.bench` when first
    asked for (the package does not import its benchmark)."""
    if name in ("benchmark", "format_benchmark"):
        from ocdrive_agents.policies import bench

        return getattr(bench, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
