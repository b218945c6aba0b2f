"""Synthetic batches shaped like the env's observations (for tests, export checks and the speed
benchmark, :mod:`ocdrive_agents.policies.bench`)."""

from __future__ import annotations

import math
from typing import Iterable

import torch

from ocdrive_env.control import N_ACTIONS
from ocdrive_env.spec import IMAGE_SIZE, MAX_BOXES

from ocdrive_agents.policies.config import N_COMMANDS


def synthetic_batch(batch: int, image_size: tuple[int, int] = IMAGE_SIZE, max_boxes: int = MAX_BOXES,
                    generator: torch.Generator | None = None, n_boxes: Iterable[int] | None = None) -> dict[str, torch.Tensor]:
    """A random batch shaped like the env's observations: ``image [B, H, W, 3]`` uint8, ``boxes
    [B, K, 4]``, ``box_mask [B, K]``, ``speed [B, 1]``, ``action [B]``, ``command [B, 1]`` uint8.

    Each frame has ``n_boxes[b]`` boxes (default uniform in 0..K); box sizes are log-uniform from
    4 to ~H/1.5 pixels, aspect 0.4..2.5, placed inside the image, as a camera's boxes would be.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    H, W = image_size
    K = max_boxes
    counts = (torch.randint(0, K + 1, (batch,), generator=g) if n_boxes is None
              else torch.as_tensor(list(n_boxes), dtype=torch.long))
    mask = torch.arange(K)[None, :] < counts[:, None]
    size = torch.exp(torch.empty(batch, K).uniform_(math.log(4.0), math.log(H / 1.5), generator=g))
    aspect = torch.exp(torch.empty(batch, K).uniform_(math.log(0.4), math.log(2.5), generator=g))
    bw = (size * aspect.sqrt()).clamp(2, W - 1)
    bh = (size / aspect.sqrt()).clamp(2, H - 1)
    x1 = torch.rand(batch, K, generator=g) * (W - bw)
    y1 = torch.rand(batch, K, generator=g) * (H - bh)
    boxes = torch.stack([x1, y1, x1 + bw, y1 + bh], dim=2) * mask[:, :, None]
    return {"image": torch.randint(0, 256, (batch, H, W, 3), dtype=torch.uint8, generator=g),
            "boxes": boxes.float(), "box_mask": mask.to(torch.uint8),
            "speed": torch.rand(batch, 1, generator=g) * 6.0,
            "action": torch.randint(0, N_ACTIONS, (batch,), generator=g),
            "command": torch.randint(0, N_COMMANDS, (batch, 1), generator=g).to(torch.uint8)}


__all__ = ["synthetic_batch"]
