"""The training / inference speed benchmark of the policy family (frames per second on synthetic
batches already in memory, :func:`~ocdrive_agents.policies.synthetic.synthetic_batch`, which
lived here before)."""

from __future__ import annotations

import statistics
import time
from typing import Any, Iterable, Mapping

import torch
import torch.nn.functional as F

from ocdrive_env.spec import IMAGE_SIZE

from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies.policy import build_model
from ocdrive_agents.policies.synthetic import synthetic_batch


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
