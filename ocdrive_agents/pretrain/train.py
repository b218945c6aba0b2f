"""Pretrain the policies' backbone on per-pixel classes, then export it into the package.

``python -m ocdrive_agents.pretrain train --data DIR [DIR ...] --out RUN [--export]`` trains
:class:`SegmentationNet`: the policies' own backbone (:class:`~ocdrive_agents.policies.backbones.SmallBackbone`
of the default :class:`~ocdrive_agents.policies.ModelConfig`, so its weights fit every model) with
a light head (3x3 conv, ReLU, 1x1 conv to the classes at stride 8, upsampled bilinearly to the
image) trained by a class-weighted softmax cross-entropy against the labels of
:mod:`ocdrive_agents.pretrain.data`. The head is kept small so that the backbone's feature map
``F`` has to carry the classes itself: road, lane markings, vehicles, pedestrians and the light's
state (the rare classes are weighted by ``frequency ** -0.5``, normalised to mean 1).

With ``--depth-weight W`` > 0 a second head of the same shape (3x3 conv, ReLU, 1x1 conv to one
channel at stride 8, upsampled) predicts the log of each pixel's depth (the collection's ``depth``,
clipped at :data:`~ocdrive_env.sensors.depth.DEPTH_FAR_M`), trained by an L1 loss on log depth
added with weight ``W`` to the cross-entropy; the held-out figures then also hold the depth's
abs-rel error and the fraction of pixels within 1.25 of their depth (``delta1``), over the pixels
nearer than the clip. ``W = 0`` (the default) is the class-only pretraining as it was, weight for
weight (the depth head is not even built).

Whole episodes (``--val-fraction``) are held out; each epoch logs the training loss and the
held-out pixel accuracy and per-class IoU to ``RUN/log.jsonl``. ``RUN/resume/`` holds the
model, optimizer and RNG after every epoch (the training's own resume format,
:mod:`~ocdrive_agents.training.resume`), so ``--resume`` goes on from the last finished epoch to
the weights an uninterrupted run reaches (with ``--epochs`` changed, to those of a straight run of
that many: the learning rate is constant and the batches are seeded per epoch). ``--export`` writes the backbone's weights and a JSON
of the command, the data and the figures to :data:`~ocdrive_agents.policies.pretrained.BACKBONE_FILE`
(or ``--export-to``).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ocdrive_env.sensors.depth import DEPTH_FAR_M
from ocdrive_env.sensors.labels import CLASS_NAMES, N_CLASSES

from ocdrive_agents.cli import COMMAND_LINE_KEY, recorded_command_line
from ocdrive_agents.files import write_json
from ocdrive_agents.policies import ModelConfig
from ocdrive_agents.policies.backbones import SmallBackbone
from ocdrive_agents.policies.pretrained import BACKBONE_FILE, save_backbone
from ocdrive_agents.pretrain.data import MANIFEST, load_labelled
from ocdrive_agents.training.config import TrainError
from ocdrive_agents.training.resume import has_resume, load_resume, restore, save_resume, settings_differences

LOG_FILE = "log.jsonl"
LEGACY_CONFIG = {"depth_weight": 0.0}
"""What a run started before a setting existed ran with (its resume state lacks the key)."""
MIN_DEPTH_M = 0.1
"""Predicted depths are clamped to ``[MIN_DEPTH_M, DEPTH_FAR_M]`` when scored."""


@dataclass(frozen=True)
class PretrainConfig:
    """What decides a pretraining run (checked on ``--resume``)."""

    epochs: int = 12
    lr: float = 2e-3
    weight_decay: float = 1e-4
    batch_size: int = 64
    val_fraction: float = 0.1
    seed: int = 0
    head_channels: int = 64
    """width of the head's hidden 3x3 conv"""
    depth_weight: float = 0.0
    """weight of the depth head's log-depth L1 loss beside the classes' cross-entropy (0: no depth head)"""

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "head_channels"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise TrainError(f"{name}={getattr(self, name)!r} must be a whole number >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise TrainError(f"val_fraction={self.val_fraction!r} must be in [0, 1)")
        if not (isinstance(self.depth_weight, (int, float)) and 0.0 <= self.depth_weight < float("inf")):
            raise TrainError(f"depth_weight={self.depth_weight!r} must be a number >= 0")

    @property
    def depth(self) -> bool:
        """Whether the run has a depth head."""
        return self.depth_weight > 0


class SegmentationNet(nn.Module):
    """The policies' backbone and a segmentation head: ``uint8[B, H, W, 3]`` -> logits ``[B, C, H, W]``;
    with ``depth`` also a depth head, and :meth:`forward` returns ``(logits, log_depth [B, H, W])``."""

    name = "segmentation"      # for the messages of load_weights_into

    def __init__(self, head_channels: int = 64, n_classes: int = N_CLASSES, depth: bool = False) -> None:
        super().__init__()
        self.backbone = SmallBackbone(ModelConfig(name="baseline").channels)
        c = self.backbone.out_channels
        self.head = nn.Sequential(nn.Conv2d(c, head_channels, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(head_channels, n_classes, 1))
        # built after the class head, so that a class-only run's weights start as they did
        self.depth_head = (nn.Sequential(nn.Conv2d(c, head_channels, 3, padding=1), nn.ReLU(inplace=True),
                                         nn.Conv2d(head_channels, 1, 1)) if depth else None)
        self.register_buffer("mean", torch.tensor(self.backbone.pixel_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.backbone.pixel_std).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        # the normalisation of OCDrivePolicy.normalize_image: (pixel / 255 - mean) / std
        x = (image.permute(0, 3, 1, 2).float() / 255.0 - self.mean) / self.std
        feat = self.backbone(x)
        size = image.shape[1:3]
        logits = F.interpolate(self.head(feat), size=size, mode="bilinear", align_corners=False)
        if self.depth_head is None:
            return logits
        log_depth = F.interpolate(self.depth_head(feat), size=size, mode="bilinear", align_corners=False)
        return logits, log_depth[:, 0]


def class_weights(labels: np.ndarray) -> torch.Tensor:
    """``float32[C]``: ``frequency ** -0.5`` of each class in ``labels`` (absent classes: 0),
    scaled to a pixel-weighted mean of 1."""
    counts = np.bincount(labels.reshape(-1), minlength=N_CLASSES).astype(np.float64)
    freq = counts / counts.sum()
    w = np.where(counts > 0, np.maximum(freq, 1e-12) ** -0.5, 0.0)
    w /= (w * freq).sum()
    return torch.tensor(w, dtype=torch.float32)


def split_episodes(episode: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices of the training and the held-out episodes (whole episodes, drawn with ``seed``)."""
    eps = np.unique(episode)
    rng = np.random.default_rng(seed)
    n_val = int(round(len(eps) * val_fraction))
    val_eps = rng.choice(eps, n_val, replace=False) if n_val else np.zeros(0, eps.dtype)
    is_val = np.isin(episode, val_eps)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def depth_loss(log_depth: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Mean L1 between the predicted log depth and the log of ``depth`` (metres, every pixel; the
    sky and anything beyond the clip are :data:`DEPTH_FAR_M`)."""
    return (log_depth - torch.log(depth.float().clamp(MIN_DEPTH_M, DEPTH_FAR_M))).abs().mean()


@torch.no_grad()
def score(net: SegmentationNet, images: np.ndarray, labels: np.ndarray, batch: int = 128,
          depth: np.ndarray | None = None) -> dict:
    """Pixel accuracy, per-class IoU (None for a class in neither the labels nor the guesses) and their mean;
    with ``depth`` (and a depth head) also ``depth``: abs-rel error, ``delta1`` (the fraction of pixels
    whose predicted depth is within a factor 1.25 of theirs) and the log-depth L1, over the pixels nearer
    than :data:`DEPTH_FAR_M` (the clipped sky and haze are left out), and that L1 over every pixel."""
    net.eval()
    with_depth = depth is not None and net.depth_head is not None
    conf = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    sums = np.zeros(5)                         # pixels, abs-rel, delta1, log L1 (near pixels); log L1 of all
    for i in range(0, len(images), batch):
        out = net(torch.from_numpy(images[i:i + batch]))
        logits = out[0] if isinstance(out, tuple) else out
        pred = logits.argmax(1).numpy()
        conf += np.bincount(labels[i:i + batch].reshape(-1).astype(np.int64) * N_CLASSES + pred.reshape(-1),
                            minlength=N_CLASSES ** 2).reshape(N_CLASSES, N_CLASSES)
        if with_depth:
            gt = torch.from_numpy(depth[i:i + batch]).float()
            sums[4] += float(depth_loss(out[1], gt)) * gt.numel()
            est = out[1].exp().clamp(MIN_DEPTH_M, DEPTH_FAR_M)
            near = gt < DEPTH_FAR_M
            g, e = gt[near].clamp(min=MIN_DEPTH_M), est[near]
            sums[0] += g.numel()
            sums[1] += float(((e - g).abs() / g).sum())
            sums[2] += float((torch.maximum(e / g, g / e) < 1.25).sum())
            sums[3] += float((e.log() - g.log()).abs().sum())
    net.train()
    tp = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    iou = {name: (float(tp[k] / union[k]) if union[k] else None) for k, name in enumerate(CLASS_NAMES)}
    seen = [v for v in iou.values() if v is not None]
    doc = {"pixel_accuracy": float(tp.sum() / max(conf.sum(), 1)), "mean_iou": float(np.mean(seen)) if seen else None,
           "iou": iou}
    if with_depth:
        n = max(sums[0], 1.0)
        doc["depth"] = {"abs_rel": sums[1] / n, "delta1": sums[2] / n, "log_l1": sums[3] / n,
                        "log_l1_all": sums[4] / max(conf.sum(), 1), "pixels": int(sums[0]), "far_m": DEPTH_FAR_M}
    return doc


def _settings(cfg: PretrainConfig, data: Sequence[Path]) -> dict:
    manifests = [json.loads((Path(d) / MANIFEST).read_text()) for d in data]
    return {"config": asdict(cfg), "data": [str(Path(d).resolve()) for d in data],
            "collections": [recorded_command_line(m) for m in manifests]}   # manifests of either key name


def _without_epochs(settings: dict) -> dict:
    config = {**LEGACY_CONFIG, **settings["config"]}      # a run started before a setting existed ran without it
    return dict(settings, config={k: v for k, v in config.items() if k != "epochs"})


def pretrain(cfg: PretrainConfig, data: Sequence[str | Path], out: str | Path, resume: bool = False,
             echo: Callable[[str], object] = print, stop_after_epochs: int | None = None) -> dict:
    """Train (or with ``resume`` go on training) and return ``RUN/pretrain.json``'s document.

    ``stop_after_epochs`` stops after that many epochs of this call, as an interruption would
    (for tests of ``resume``)."""
    out, data = Path(out), [Path(d) for d in data]
    loaded = load_labelled(data, depth=cfg.depth)
    images, labels, episode = loaded[:3]
    depth = loaded[3] if cfg.depth else None
    settings = _settings(cfg, data)
    if out.exists() and any(out.iterdir()) and not resume:
        raise TrainError(f"{out} is not empty; give --resume to go on with its run or another --out")
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    net = SegmentationNet(cfg.head_channels, depth=cfg.depth)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    tr, va = split_episodes(episode, cfg.val_fraction, cfg.seed)
    weights = class_weights(labels[tr])
    if depth is not None and len(tr):
        # the depth head starts at the median log depth (an L1 loss moves a bias by about lr a step)
        sample = depth[tr[::max(1, len(tr) // 256)]].astype(np.float32)
        with torch.no_grad():
            net.depth_head[-1].bias.fill_(float(np.median(np.log(np.clip(sample, MIN_DEPTH_M, DEPTH_FAR_M)))))
    start, history = 0, []
    if resume and has_resume(out):
        saved = load_resume(out)
        # the epochs only say where to stop (a constant learning rate, batches seeded per epoch): a
        # resumed run may be given more or fewer, and reaches what a straight run of as many does
        diff = settings_differences(_without_epochs(saved.doc["settings"]), _without_epochs(settings))
        if diff:
            raise TrainError(f"--resume with other settings than {out} was started with ({'; '.join(diff)})")
        restore(saved, net, opt, f"the resume state of {out}")
        start, history = saved.doc["epoch"], saved.doc["history"]
        if start > cfg.epochs:
            raise TrainError(f"{out} has trained {start} epochs already, more than --epochs {cfg.epochs}")
        echo(f"resuming {out} after epoch {start}")
    t0 = time.perf_counter()
    for epoch in range(start, cfg.epochs):
        if stop_after_epochs is not None and epoch - start >= stop_after_epochs:
            raise KeyboardInterrupt
        order = tr[np.random.default_rng([cfg.seed, epoch]).permutation(len(tr))]
        total, total_depth, n = 0.0, 0.0, 0
        for i in range(0, len(order), cfg.batch_size):
            idx = np.sort(order[i:i + cfg.batch_size])
            pred = net(torch.from_numpy(images[idx]))
            logits = pred[0] if depth is not None else pred
            loss = F.cross_entropy(logits, torch.from_numpy(labels[idx]).long(), weight=weights)
            if depth is not None:
                d_loss = depth_loss(pred[1], torch.from_numpy(depth[idx]))
                loss = loss + cfg.depth_weight * d_loss
                total_depth += float(d_loss.detach()) * len(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            n += len(idx)
        row = {"epoch": epoch + 1, "train_loss": total / max(n, 1), "seconds": time.perf_counter() - t0}
        if depth is not None:
            row["train_depth_loss"] = total_depth / max(n, 1)
        if len(va):
            row["val"] = score(net, images[va], labels[va], depth=None if depth is None else depth[va])
        history.append(row)
        with (out / LOG_FILE).open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        save_resume(out, net, opt, {"epoch": epoch + 1, "step": epoch + 1, "settings": settings, "history": history})
        echo(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['train_loss']:.3f}, {held_out_line(row.get('val'))}")
    doc = {"settings": settings, "targets": ["classes", "depth"] if cfg.depth else ["classes"],
           "frames": {"train": int(len(tr)), "val": int(len(va))},
           "class_weights": dict(zip(CLASS_NAMES, weights.tolist())), "history": history}
    write_json(out / "pretrain.json", doc)
    from safetensors.torch import save_file
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(out / "net.safetensors"))
    return doc


def held_out_line(val: dict | None) -> str:
    """``held-out pixel accuracy A, mean IoU M`` (and ``, depth abs-rel R, delta<1.25 D`` with depth)."""
    val = val or {}
    line = (f"held-out pixel accuracy {val.get('pixel_accuracy', float('nan')):.3f}, "
            f"mean IoU {val.get('mean_iou') or float('nan'):.3f}")
    if val.get("depth"):
        line += f", depth abs-rel {val['depth']['abs_rel']:.3f}, delta<1.25 {val['depth']['delta1']:.3f}"
    return line


def export(out: str | Path, command: str, to: str | Path = BACKBONE_FILE) -> Path:
    """Write the backbone of the finished run ``out`` to ``to`` (and its JSON beside it)."""
    from safetensors.torch import load_file

    out = Path(out)
    if not (out / "pretrain.json").is_file():
        raise TrainError(f"{out} has no finished pretraining run (pretrain.json); train it first")
    doc = json.loads((out / "pretrain.json").read_text())
    state = load_file(str(out / "net.safetensors"))
    backbone = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
    last = doc["history"][-1] if doc["history"] else {}
    info = {COMMAND_LINE_KEY: command, "collections": doc["settings"]["collections"], "config": doc["settings"]["config"],
            "frames": doc["frames"], "targets": doc.get("targets", ["classes"]), "classes": list(CLASS_NAMES),
            "held_out": last.get("val"),
            "train_seconds": last.get("seconds")}
    return save_backbone(backbone, info, to)


__all__ = ["PretrainConfig", "SegmentationNet", "class_weights", "split_episodes", "score", "depth_loss", "pretrain",
           "export", "held_out_line", "LOG_FILE", "LEGACY_CONFIG", "MIN_DEPTH_M"]
