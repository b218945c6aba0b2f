"""A learned object detector for the camera's frames (``boxes="detector"``).

Unlike :class:`~ocdrive_env.sensors.detector.NoisyDetector`, which draws its failures from the
ground truth, this is a real detection model that sees only the pixels: a small anchor-free
CenterNet (Zhou et al., "Objects as Points", 2019) sized for 96 x 160 frames, trained on the
world's rendered frames and ground-truth boxes (``python -m ocdrive_agents.train_detector``;
the shipped weights, ``weights/detector.safetensors``, and how they were made are in
``weights/detector.json``).

The network (:class:`CenterNet`): four stride-2 stages of two 3x3 conv + BN + ReLU each
(16, 32, 48, 64 channels; strides 2, 4, 8, 16), a top-down neck that adds the upsampled deeper
features to the stride-4 ones, and three 1x1 heads on the stride-4 map (24 x 40 cells for a
96 x 160 frame): a heatmap per class (vehicle, pedestrian, traffic light; the object's centre
is a peak), the box's log width and height in pixels, and the centre's sub-cell offset. About
0.1 M parameters.

Decoding (:meth:`LearnedDetector.detect`): the heatmap's local maxima (3x3 max pool) with a
score of at least ``score_threshold``, the ``MAX_BOXES`` best, their boxes clipped to the
image, then a class-wise greedy NMS at ``nms_iou`` (CenterNet rarely needs it; it removes the
odd double peak of a long box). Output: :class:`~ocdrive_env.sensors.detector.Detections`,
sorted by score, ``source_id`` -1 (a learned detector does not know which object it saw).

Inference is deterministic: the model (BatchNorm folded into its convs, channels-last memory:
:func:`inference_model`) is in eval mode and runs under ``torch.no_grad`` on one thread (the
thread count is set for the call and restored), so the same frame gives the same boxes bit for
bit, and an env seeded the same way gives the same observations. torch is imported only when a
learned detector is made: the other box streams do not need it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import MAX_BOXES
from ocdrive_env.world.scene import KIND_NAMES

from .detector import Detections

__all__ = ["LearnedDetectorConfig", "LearnedDetector", "WEIGHTS_PATH", "STRIDE", "build_model",
           "load_detector_weights", "decode"]

WEIGHTS_PATH = Path(__file__).with_name("weights") / "detector.safetensors"
"""The shipped weights (their recipe and data: ``detector.json`` beside them)."""

STRIDE = 4
"""Pixels of the image per cell of the output maps."""

N_CLASSES = len(KIND_NAMES)
WEIGHTS_FORMAT = "ocdrive-detector"


@dataclass(frozen=True)
class LearnedDetectorConfig:
    """Settings of ``boxes="detector"``: the weights file (``None``: the shipped ones), the
    score a detection needs (``None``: the one stored with the weights, chosen on the training
    data's validation episodes) and the class-wise NMS IoU."""

    weights: str | None = None
    score_threshold: float | None = None
    nms_iou: float = 0.6

    def __post_init__(self) -> None:
        if self.weights is not None and not isinstance(self.weights, (str, Path)):
            raise OCDriveError(f"weights={self.weights!r} must be a path to a .safetensors file or None")
        if self.score_threshold is not None and not (isinstance(self.score_threshold, (int, float))
                                                     and 0.0 < self.score_threshold < 1.0):
            raise OCDriveError(f"score_threshold={self.score_threshold!r} must be a number in (0, 1) or None")
        if not (isinstance(self.nms_iou, (int, float)) and 0.0 < self.nms_iou <= 1.0):
            raise OCDriveError(f"nms_iou={self.nms_iou!r} must be a number in (0, 1]")


def _torch():
    try:
        import torch
    except ImportError:                                         # pragma: no cover - torch is a dependency
        raise OCDriveError("boxes='detector' needs torch (pip install torch)") from None
    return torch


def build_model(width: tuple[int, ...] = (16, 32, 48, 64), neck: int = 32):
    """A :class:`CenterNet` (built on first use, so that importing this module needs no torch)."""
    return _model_class()(width=tuple(width), neck=neck)


_CLASS = None


def _model_class():
    global _CLASS
    if _CLASS is not None:
        return _CLASS
    torch = _torch()
    nn = torch.nn

    def block(cin: int, cout: int, stride: int) -> "nn.Sequential":
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    class CenterNet(nn.Module):
        """The detection network: ``forward(image float[B, 3, H, W] in [0, 1])`` -> (heatmap
        logits ``[B, C, H/4, W/4]``, log size ``[B, 2, ...]`` (log w, log h in px), offset
        ``[B, 2, ...]`` (x, y in cells, in [0, 1) once trained))."""

        def __init__(self, width: tuple[int, ...] = (16, 32, 48, 64), neck: int = 32) -> None:
            super().__init__()
            self.width, self.neck_channels = tuple(width), int(neck)
            stages, cin = [], 3
            for c in width:
                stages.append(nn.Sequential(block(cin, c, 2), block(c, c, 1)))
                cin = c
            self.stages = nn.ModuleList(stages)
            self.lateral = nn.ModuleList([nn.Conv2d(c, neck, 1) for c in width[1:]])
            self.fuse = block(neck, neck, 1)
            self.heat = nn.Conv2d(neck, N_CLASSES, 1)
            self.size = nn.Conv2d(neck, 2, 1)
            self.offset = nn.Conv2d(neck, 2, 1)
            nn.init.constant_(self.heat.bias, -4.6)       # CenterNet's prior: p = 0.01 everywhere
            nn.init.constant_(self.size.bias, 2.0)
            nn.init.zeros_(self.offset.bias)

        def forward(self, x):
            feats = []
            for s in self.stages:
                x = s(x)
                feats.append(x)
            y = self.lateral[-1](feats[-1])
            for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[1:-1])):
                y = lat(f) + nn.functional.interpolate(y, size=f.shape[-2:], mode="nearest")
            y = self.fuse(y)
            return self.heat(y), self.size(y), self.offset(y)

    _CLASS = CenterNet
    return CenterNet


def __getattr__(name: str):
    if name == "CenterNet":
        return _model_class()
    raise AttributeError(name)


def load_detector_weights(path: str | Path | None = None):
    """``(model in eval mode, metadata dict)`` from a weights file written by
    :func:`ocdrive_agents.perception.train.save_weights` (``None``: the shipped one). A missing,
    unreadable or foreign file is an :class:`OCDriveError` in one line."""
    _torch()
    from safetensors import SafetensorError
    from safetensors.torch import load_file, safe_open

    path = Path(WEIGHTS_PATH if path is None else path)
    if not path.is_file():
        hint = " (the shipped detector's weights are missing: reinstall the package)" if path == WEIGHTS_PATH else ""
        raise OCDriveError(f"detector weights {path} not found{hint}; train them with "
                           "python -m ocdrive_agents.train_detector")
    try:
        with safe_open(str(path), "pt") as f:
            meta = dict(f.metadata() or {})
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise OCDriveError(f"detector weights {path} cannot be read ({exc}); train them again with "
                           "python -m ocdrive_agents.train_detector") from None
    if meta.get("format") != WEIGHTS_FORMAT:
        raise OCDriveError(f"{path} is not a detector's weights file (format {meta.get('format')!r}, expected "
                           f"{WEIGHTS_FORMAT!r}); give the model.safetensors that train_detector wrote")
    try:
        arch = json.loads(meta["arch"])
        model = build_model(**arch)
        model.load_state_dict(state, strict=True)
        settings = json.loads(meta.get("settings", "{}"))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise OCDriveError(f"detector weights {path} do not fit the detector ({first}); train them again "
                           "with python -m ocdrive_agents.train_detector") from None
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model, {"arch": arch, "score_threshold": float(meta.get("score_threshold", 0.3)),
                   "settings": settings, "path": str(path)}


def inference_model(model):
    """A copy of ``model`` for inference: each conv + BatchNorm + ReLU fused into one conv
    (the same function up to float rounding, about 1e-5 in the logits) and channels-last
    memory, about a quarter faster on one CPU thread than the model as trained."""
    import copy

    torch = _torch()
    from torch.ao.quantization import fuse_modules

    fused = copy.deepcopy(model).eval()
    for stage in fused.stages:
        for blk in stage:
            fuse_modules(blk, [["0", "1", "2"]], inplace=True)
    fuse_modules(fused.fuse, [["0", "1", "2"]], inplace=True)
    return fused.to(memory_format=torch.channels_last)


def _nms(boxes: np.ndarray, scores: np.ndarray, cls: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by class-wise greedy NMS (``boxes`` sorted by descending score)."""
    keep: list[int] = []
    area = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    for i in range(len(boxes)):
        ok = True
        for j in keep:
            if cls[j] != cls[i]:
                continue
            iw = min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0])
            ih = min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1])
            if iw <= 0 or ih <= 0:
                continue
            inter = iw * ih
            if inter / (area[i] + area[j] - inter + 1e-9) > iou:
                ok = False
                break
        if ok:
            keep.append(i)
    return np.asarray(keep, np.int64)


def decode(heat, size, offset, image_hw: tuple[int, int], threshold: float, k: int = MAX_BOXES,
           nms_iou: float = 0.6) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per image of the batch, ``(boxes float32[N, 4] xyxy px, class int64[N], score float32[N])``
    from the network's outputs (heatmap logits), by descending score, ``N <= k``."""
    torch = _torch()
    F = torch.nn.functional
    p = torch.sigmoid(heat)
    peaks = p * (F.max_pool2d(p, 3, 1, 1) == p)
    B, C, h, w = p.shape
    n = min(2 * k, C * h * w)
    scores, idx = peaks.reshape(B, -1).topk(n, dim=1)
    scores, idx = scores.numpy(), idx.numpy()
    size, offset = size.numpy(), offset.numpy()
    H, W = image_hw
    out = []
    for b in range(B):
        sel = scores[b] >= threshold
        s, i = scores[b][sel], idx[b][sel]
        c, cell = i // (h * w), i % (h * w)
        y, x = cell // w, cell % w
        cx = (x + offset[b, 0, y, x]) * STRIDE
        cy = (y + offset[b, 1, y, x]) * STRIDE
        bw = np.exp(np.clip(size[b, 0, y, x], -2.0, 6.0))
        bh = np.exp(np.clip(size[b, 1, y, x], -2.0, 6.0))
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1).astype(np.float32)
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, W)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, H)
        good = ((boxes[:, 2] - boxes[:, 0]) >= 1) & ((boxes[:, 3] - boxes[:, 1]) >= 1)
        boxes, c, s = boxes[good], c[good], s[good]
        keep = _nms(boxes, s, c, nms_iou)[:k]
        out.append((boxes[keep], c[keep].astype(np.int64), s[keep].astype(np.float32)))
    return out


class LearnedDetector:
    """The trained detector as the env uses it: :meth:`detect` one RGB frame (or
    :meth:`detect_batch` several) into :class:`~ocdrive_env.sensors.detector.Detections`."""

    def __init__(self, config: LearnedDetectorConfig | None = None) -> None:
        self.config = config or LearnedDetectorConfig()
        model, self.meta = load_detector_weights(self.config.weights)
        self.model = inference_model(model)
        t = self.config.score_threshold
        self.score_threshold = float(self.meta["score_threshold"] if t is None else t)

    def detect_batch(self, images: np.ndarray) -> list[Detections]:
        """``images`` uint8 ``[B, H, W, 3]`` (RGB, as the camera gives them) -> one
        :class:`Detections` per image, by descending score."""
        torch = _torch()
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise OCDriveError(f"images of shape {images.shape} and dtype {images.dtype}; expected uint8 [B, H, W, 3]")
        threads = torch.get_num_threads()
        if threads != 1:
            torch.set_num_threads(1)
        try:
            with torch.no_grad():
                x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)
                heat, size, offset = self.model(x.contiguous(memory_format=torch.channels_last))
                res = decode(heat, size, offset, images.shape[1:3], self.score_threshold, MAX_BOXES,
                             self.config.nms_iou)
        finally:
            if threads != 1:
                torch.set_num_threads(threads)
        return [Detections(boxes=b, box_class=c, box_score=s, source_id=np.full(len(b), -1, np.int64),
                           is_duplicate=np.zeros(len(b), bool))
                for b, c, s in res]

    def detect(self, image: np.ndarray) -> Detections:
        """One RGB frame ``uint8 [H, W, 3]`` -> its :class:`Detections`."""
        return self.detect_batch(np.asarray(image)[None])[0]
