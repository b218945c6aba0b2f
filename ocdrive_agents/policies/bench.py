"""Synthetic batches shaped like the env's observations, and the training / inference speed
benchmark of the policy family (frames per second on tensors already in memory)."""

from __future__ import annotations

import math
import statistics
import time
from typing import Any, Iterable, Mapping

import torch
import torch.nn.functional as F

from ocdrive_env.control import N_ACTIONS
from ocdrive_env.spec import IMAGE_SIZE, MAX_BOXES

from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies.config import N_COMMANDS
from ocdrive_agents.policies.policy import build_model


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


def benchmark(names: Iterable[str] = MODEL_NAMES, batch: int = 128, steps: int = 8, warmup: int = 2,
              image_size: tuple[int, int] = IMAGE_SIZE, seed: int = 0,
              overrides: Mapping[str, Any] | None = None) -> dict[str, dict[str, float]]:
    """Frames per second of each model on tensors already in memory (no data loading).

    ``train_fps``: one behavioural-cloning step (forward, cross-entropy, backward, Adam with
    weight decay 1e-4) on a uint8 batch of ``batch`` frames with 0..32 boxes each;
    ``forward_fps``: the same forward in eval mode under ``torch.inference_mode``. Each figure is
    the median over ``steps`` timed steps after ``warmup`` untimed ones, with torch's current
    thread count (reported as ``threads``). ``overrides`` go to every :class:`ModelConfig`
    (e.g. ``{"channels": (16, 32, 64)}``).

    Other processes on the same cores distort these figures badly: with torch's default two
    threads on a 2-core machine, one busy core from someone else made training ~4x slower
    (OpenMP threads wait for each other); ``torch.set_num_threads(1)`` is the better choice
    then. Measure on an idle machine.
    """
    results: dict[str, dict[str, float]] = {}
    for name in names:
        torch.manual_seed(seed)
        model = build_model(name, image_size=tuple(image_size), **dict(overrides or {}))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
        data = synthetic_batch(batch, tuple(image_size), generator=torch.Generator().manual_seed(seed))
        inputs = (data["image"], data["boxes"], data["box_mask"], data["speed"], data["command"])

        def train_step() -> None:
            out = model(*inputs)
            loss = F.cross_entropy(out.logits, data["action"])
            if out.speed is not None:
                loss = loss + (out.speed - data["speed"][:, 0]).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        def forward_step() -> None:
            with torch.inference_mode():
                model(*inputs)

        rates = {}
        for key, step, train in (("train_fps", train_step, True), ("forward_fps", forward_step, False)):
            model.train(train)
            times = []
            for i in range(warmup + steps):
                t = time.perf_counter()
                step()
                if i >= warmup:
                    times.append(time.perf_counter() - t)
            rates[key] = batch / statistics.median(times)
        results[name] = {**rates, "params": float(sum(p.numel() for p in model.parameters())),
                         "threads": float(torch.get_num_threads()), "batch": float(batch)}
    return results


def format_benchmark(results: Mapping[str, Mapping[str, float]]) -> str:
    """A small text table of :func:`benchmark`'s results."""
    lines = [f"{'model':<16} {'train f/s':>10} {'forward f/s':>12} {'params':>9}"]
    for name, r in results.items():
        lines.append(f"{name:<16} {r['train_fps']:>10.0f} {r['forward_fps']:>12.0f} {int(r['params']):>9d}")
    return "\n".join(lines)


__all__ = ["synthetic_batch", "benchmark", "format_benchmark"]
