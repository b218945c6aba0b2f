"""The convolutional backbones: ``F = CNN(I)``, an image to a feature map ``[B, C, h, w]``.

Each backbone has ``out_channels`` (C), ``stride`` (s, so ``h = H / s``) and the ``pixel_mean`` /
``pixel_std`` its inputs are normalised with (:meth:`~ocdrive_agents.policies.policy.OCDrivePolicy.normalize_image`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ocdrive_agents.policies.config import ModelConfig, ModelError


class SmallBackbone(nn.Module):
    """A plain CNN for a CPU, trained from scratch; output stride 8.

    With the default ``channels=(16, 32, 48)``:

    ==============================  ===================  ===============
    layer                           output at 96 x 160   receptive field
    ==============================  ===================  ===============
    conv 4x4 / 4, 3 -> 16, ReLU     16 x 24 x 40         4 px
    conv 3x3 / 2, 16 -> 32, ReLU    32 x 12 x 20         12 px
    conv 3x3 / 1, dilation 2, ReLU  48 x 12 x 20 (= F)   44 px
    ==============================  ===================  ===============

    More widths add more stride-8 layers, with dilation 1, 2, 1, ... after it (each adds 16 or 32 px of
    receptive field). The first layer cuts the image into 4 x 4 patches: full-resolution
    activations (a stride-1 or stride-2 first layer) would cost more memory traffic on a CPU
    than the rest of the net. The dilation lets each 12 x 20 cell see about a quarter of the
    image's width, which matters because G is an average of cells. No normalisation layers:
    they cost ~20 % on a CPU and complicate RL fine-tuning (train/eval statistics); Kaiming
    initialisation and Adam train this depth fine. Sizing: on the 2-core development CPU the
    ``sparse`` model trains at about 1150 frames/s (batch 128, forward + backward + Adam),
    ``(16, 32, 64)`` at about 1000 (see :func:`~ocdrive_agents.policies.bench.benchmark`).
    """

    stride = 8

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(3, channels[0], 4, stride=4), nn.ReLU(inplace=True),
                                   nn.Conv2d(channels[0], channels[1], 3, stride=2, padding=1), nn.ReLU(inplace=True)]
        for i, (c_in, c_out) in enumerate(zip(channels[1:-1], channels[2:])):
            d = 2 if i % 2 == 0 else 1
            layers += [nn.Conv2d(c_in, c_out, 3, padding=d, dilation=d), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*layers)
        self.out_channels = channels[-1]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # pixels in [0, 1] -> roughly zero-mean, unit-variance (applied by OCDrivePolicy.normalize_image)
        self.pixel_mean = (0.5, 0.5, 0.5)
        self.pixel_std = (0.25, 0.25, 0.25)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``Tensor[B, 3, H, W]``, pixels normalised by ``pixel_mean`` and ``pixel_std`` (see
        :meth:`~ocdrive_agents.policies.policy.OCDrivePolicy.normalize_image`) -> ``Tensor[B, C, H/8, W/8]``."""
        return self.net(x)


class TimmBackbone(nn.Module):
    """Any ``timm`` model as a feature-map extractor (``features_only``), weights from a local file.

    The feature map used is the deepest level with stride <= 16 (the shallowest if none is), so
    that RoIAlign still has a few cells per object at 96 x 160; ``stride`` and ``out_channels``
    are read from timm's ``feature_info``. Inputs are normalised with the model's pretrained
    mean and std (ImageNet's by default).
    """

    MAX_STRIDE = 16

    def __init__(self, model_name: str, weights: str | None) -> None:
        super().__init__()
        try:
            import timm
        except ImportError:
            raise ModelError(f"backbone 'timm:{model_name}' needs the timm package, which is not installed "
                             "(pip install timm), or use backbone='small'") from None
        known = timm.is_model(model_name) if hasattr(timm, "is_model") else model_name in timm.list_models()
        if not known:
            raise ModelError(f"timm has no model {model_name!r} (see timm.list_models())")
        kwargs: dict[str, Any] = {"features_only": True, "pretrained": False}
        if weights is not None:
            path = Path(weights)
            if not path.is_file():
                raise ModelError(f"backbone_weights={weights!r} is not a file; give a local weights file "
                                 "(weights are never downloaded)")
            # timm reads a local file when the pretrained config names one; nothing is fetched
            kwargs.update(pretrained=True, pretrained_cfg_overlay={"file": str(path)})
        # a weightless probe tells the levels' strides and widths; then the one level we use
        probe = timm.create_model(model_name, features_only=True, pretrained=False)
        reductions = [int(r) for r in probe.feature_info.reduction()]
        usable = [i for i, r in enumerate(reductions) if r <= self.MAX_STRIDE]
        level = usable[-1] if usable else 0
        self.stride = reductions[level]
        self.out_channels = int(probe.feature_info.channels()[level])
        cfg = getattr(probe, "pretrained_cfg", None) or {}
        del probe
        self.net = timm.create_model(model_name, out_indices=(level,), **kwargs)
        self.pixel_mean = tuple(float(v) for v in cfg.get("mean", (0.485, 0.456, 0.406)))
        self.pixel_std = tuple(float(v) for v in cfg.get("std", (0.229, 0.224, 0.225)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: normalised by ``pixel_mean`` and ``pixel_std`` -> the chosen feature map ``[B, C, h, w]``."""
        return self.net(x)[-1]


def build_backbone(config: ModelConfig) -> nn.Module:
    """The backbone a config names; it has ``out_channels`` and ``stride`` attributes."""
    if config.backbone == "small":
        return SmallBackbone(config.channels)
    return TimmBackbone(config.backbone[len("timm:"):], config.backbone_weights)


__all__ = ["SmallBackbone", "TimmBackbone", "build_backbone"]
