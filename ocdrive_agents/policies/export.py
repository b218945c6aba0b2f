"""A trained policy as one file that runs without the training code:
``python -m ocdrive_agents.export_policy --checkpoint runs/urban-sparse-gt --format torchscript --out sparse.pt``
(or ``--format onnx --out sparse.onnx``, for onnxruntime alone).

``torch.jit.trace`` and ``torch.export`` fail on :class:`~ocdrive_agents.policies.policy.OCDrivePolicy`
itself: its object heads gather the *real* boxes of a batch before RoIAlign, a shape that depends
on the data. :class:`FixedShapePolicy` is the same network with no such shape: RoIAlign runs on
all ``K`` box rows and the padding's features are masked to zero afterwards
(:meth:`~ocdrive_agents.policies.heads.ObjectHead.padded_box_features`), the softmax is masked
and the top-k keeps a fixed ``k``. It shares the policy's weights and gives the same logits (to
float rounding: 5e-6 at most on the shipped models). It is not the training path: RoIAlign over
the padding costs the object models 22 to 40 % of their training speed.

The exported file takes the env's observation as it is, batched, and returns the action logits:

* ``image``: ``uint8 [B, H, W, 3]`` (``--image hwc``, the default) or ``float32 [B, 3, H, W]`` in
  [0, 1] (``--image chw``), at the model's own image size (recorded in the file);
* ``boxes``: ``float32 [B, K, 4]`` xyxy pixels, ``K`` = 32 rows (the env's ``boxes``);
* ``box_mask``: ``[B, K]`` (uint8 or bool; nonzero marks a real box, the env's ``box_mask``);
* ``speed``: ``float32 [B, 1]`` m/s (the env's ``speed``; read only by models trained with it);
* ``command``: ``uint8 [B, 1]`` route command 0..3 (the env's ``command``; read only by models
  trained with it);
* -> ``logits``: ``float32 [B, 9]``; the action is their argmax (names in the file's metadata).

The file refuses (raises) what the package's policy refuses, and what its fixed shapes cannot
take, in the exported graph itself: an image of another size, layout or dtype, inputs of other
shapes or dtypes than the list above, a real box (``box_mask`` nonzero) that is NaN or infinite
(torchvision's RoIAlign kernel crashes the process on one), and, in a model that reads it, a
command outside 0..3 (it used to be clipped onto command 3). A ``torchscript`` file checks them in
a scripted wrapper around the traced network (:class:`TorchScriptInputCheck`, a ``RuntimeError``
naming the input); an ``exported-program`` file by ``torch.export``'s own shape and dtype guards
and the policy's value checks recorded as graph operators
(:func:`~ocdrive_agents.policies.policy.require`). Files of format version 2 had none of these
checks; they still load.

Formats: ``torchscript`` (``torch.jit.trace``; load with ``torch.jit.load``) and
``exported-program`` (``torch.export``; load with ``torch.export.load(...).module()``). Both
record the metadata (:data:`METADATA_FILE`, JSON: model, image size, K, action names, inputs) and
need ``import torchvision`` before loading (RoIAlign is torchvision's registered operator
``torchvision::roi_align``); nothing of this package is needed. ``onnx`` (opset 18, through
torch's ``torch.export``-based exporter; needs ``pip install -e ".[onnx]"``) runs in onnxruntime
with neither torch nor this package; it takes the same inputs but a ``uint8`` ``box_mask`` only,
records the metadata as its ``ocdrive.json`` metadata entry, and refuses the same bad inputs in
onnxruntime: shapes and dtypes by onnxruntime's own input checks, NaN boxes and the command's
range by checks built into the graph (:mod:`ocdrive_agents.policies.onnx_file` says how, and
what a runtime other than onnxruntime may not refuse; ``docs/onnx.md`` drives the env with it).
Every export is read back and compared with the Python policy on frames with 0, 1,
some and K boxes, and shown bad inputs that it must refuse, before it is renamed into place. A checkpoint executed with ``drop_top`` (the
counterfactual ablation's copy, :func:`~ocdrive_agents.policies.checkpoint.with_drop_top`) is
refused: its second pass without the top boxes is not part of the exported graph.
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable, List, Mapping

import numpy as np
import torch
import torch.nn as nn
import torchvision

from ocdrive_env.control import ACTION_NAMES
from ocdrive_env.spec import MAX_BOXES

from ocdrive_agents import console
from ocdrive_agents.cli import EXIT_OK, Parser, UsageError, run_main
from ocdrive_agents.files import atomic_write
from ocdrive_env.spec import BOX_STREAMS, SCENES
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.names import shipped_checkpoint
from ocdrive_agents.policies.checkpoint import WEIGHTS_FILE, file_sha256, load_checkpoint
from ocdrive_agents.policies.config import N_COMMANDS, ExportError, ModelError, renamed_keys
from ocdrive_agents.policies.policy import OCDrivePolicy
from ocdrive_agents.policies.synthetic import synthetic_batch

EXPORT_FORMATS: tuple[str, ...] = ("torchscript", "exported-program", "onnx")
"""The formats ``--format`` names (customary file suffixes: ``.pt``, ``.pt2``, ``.onnx``)."""
IMAGE_LAYOUTS: dict[str, str] = {"hwc": "uint8 [B, H, W, 3], 0..255 (the env's image)",
                                 "chw": "float32 [B, 3, H, W], 0..1"}
"""The image inputs an exported file can take (one per file)."""
METADATA_FILE = "ocdrive.json"
"""The extra file of the exported archive that holds its metadata (JSON)."""
EXPORT_FORMAT = "ocdrive-exported-policy"
EXPORT_VERSION = 3
"""3: the files refuse bad inputs in their graph (:class:`TorchScriptInputCheck`); 2: the route command as
the fifth input. :func:`load_exported` reads every version. The metadata names the model's command mode
``command_mode`` (files written before the rename: ``command``, read as ``command_mode`` by
:func:`load_exported`, :func:`read_names`)."""
TOLERANCE = 1e-5
"""An export's logits may differ from the Python policy's by this much times ``1 + |logit|`` (:func:`compare`)."""
INPUT_KEYS = ("image", "boxes", "box_mask", "speed", "command")
"""The observation keys a policy reads, in the order of its inputs (any other key is ignored)."""


class FixedShapePolicy(nn.Module):
    """``policy``'s logits with no data-dependent shape, for tracing and export.

    ``forward(image, boxes, box_mask, speed, command) -> logits [B, n_actions]``, inputs as
    :class:`~ocdrive_agents.policies.policy.OCDrivePolicy` takes them (``speed`` is read only
    by a ``use_speed`` model, ``command`` by a model that reads the route command). The weights are
    ``policy``'s own (shared, not copied); only the
    head is a copy, set to :attr:`~ocdrive_agents.policies.heads.Head.fixed_shape`.
    """

    def __init__(self, policy: OCDrivePolicy) -> None:
        super().__init__()
        if not isinstance(policy, OCDrivePolicy):
            raise ModelError(f"FixedShapePolicy wraps an OCDrivePolicy, got {type(policy).__name__}")
        self.policy = policy
        self.head = copy.copy(policy.head)       # a plain object: its layers stay the policy's
        self.head.fixed_shape = True

    def forward(self, image: torch.Tensor, boxes: torch.Tensor, box_mask: torch.Tensor,
                speed: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        x, _ = self.policy.encode(image, boxes, box_mask, speed, head=self.head, command=command)
        return self.policy.action_logits(self.policy.dropout(x), command)


class TorchScriptInputCheck(nn.Module):
    """The top module of a ``torchscript`` export: checks the five inputs against what the file
    takes (shapes, dtypes, finite real boxes, the command's range where the model reads it) and
    raises a ``RuntimeError`` naming the input, then calls ``traced`` (the traced
    :class:`FixedShapePolicy`). Compiled with ``torch.jit.script``, so that the checks are code
    of the file: a trace records neither Python's ``if`` nor an operator whose result nothing
    reads. ``torch.export`` checks shapes and dtypes itself (guards of the exported program)."""

    def __init__(self, traced: nn.Module, policy: OCDrivePolicy, layout: str) -> None:
        super().__init__()
        check_layout(layout)
        H, W = (int(v) for v in policy.config.image_size)
        self.traced = traced
        self.float_image = layout == "chw"
        self.frame_shape: List[int] = [3, H, W] if self.float_image else [H, W, 3]
        self.max_boxes = MAX_BOXES
        self.reads_command = bool(policy.config.uses_command)
        self.n_commands = N_COMMANDS
        self.image_error = (f"image must be {IMAGE_LAYOUTS[layout].replace('H, W', f'{H}, {W}')} for this exported "
                            f"{policy.config.name!r} policy (its image size and layout are fixed)")
        self.boxes_error = f"boxes must be float32 [B, {MAX_BOXES}, 4], xyxy pixels, B as the image's"
        self.mask_error = f"box_mask must be uint8 or bool [B, {MAX_BOXES}], B as the image's"
        self.speed_error = "speed must be float32 [B, 1] (m/s), B as the image's"
        self.command_error = "command must be uint8 [B, 1], route command 0..3, B as the image's"
        self.finite_error = "boxes must be finite where box_mask marks a real box (xyxy pixels); got NaN or inf"
        self.range_error = (f"command must hold route commands 0..{N_COMMANDS - 1} (the env's 'command' "
                            "observation: 0 follow, 1 left, 2 straight, 3 right); got another value")

    def forward(self, image: torch.Tensor, boxes: torch.Tensor, box_mask: torch.Tensor,
                speed: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        image_dtype_ok = image.dtype == torch.float32 if self.float_image else image.dtype == torch.uint8
        if image.dim() != 4 or not image_dtype_ok or image.shape[1:] != self.frame_shape:
            raise RuntimeError(self.image_error + "; got " + ("" if image_dtype_ok else "another dtype, ")
                               + "shape " + str(image.shape))
        B = image.shape[0]
        if boxes.dtype != torch.float32 or boxes.shape != [B, self.max_boxes, 4]:
            raise RuntimeError(self.boxes_error + "; got shape " + str(boxes.shape))
        if (box_mask.dtype != torch.uint8 and box_mask.dtype != torch.bool) or box_mask.shape != [B, self.max_boxes]:
            raise RuntimeError(self.mask_error + "; got shape " + str(box_mask.shape))
        if speed.dtype != torch.float32 or speed.shape != [B, 1]:
            raise RuntimeError(self.speed_error + "; got shape " + str(speed.shape))
        if command.dtype != torch.uint8 or command.shape != [B, 1]:
            raise RuntimeError(self.command_error + "; got shape " + str(command.shape))
        if not bool((torch.isfinite(boxes).all(dim=2) | (box_mask == 0)).all()):
            raise RuntimeError(self.finite_error)
        if self.reads_command and not bool((command < self.n_commands).all()):
            raise RuntimeError(self.range_error)
        return self.traced(image, boxes, box_mask, speed, command)


def observation_inputs(obs: Mapping[str, Any]) -> tuple[torch.Tensor, ...]:
    """``(image, boxes, box_mask, speed, command)`` tensors of an env observation (a dict of arrays, one
    frame or a batch); keys other than :data:`INPUT_KEYS` are ignored. One frame gets a batch
    dimension of 1."""
    batched = np.ndim(obs["image"]) == 4
    return tuple(torch.as_tensor(np.asarray(obs[k]) if batched else np.asarray(obs[k])[None]) for k in INPUT_KEYS)


def check_inputs(policy: OCDrivePolicy, layout: str = "hwc", counts: tuple[int, ...] = (0, 1, 7, MAX_BOXES),
                 seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Synthetic frames at the policy's image size with ``counts`` real boxes each, in ``layout``:
    ``(image, boxes, box_mask, speed, command)`` like :func:`observation_inputs`."""
    data = synthetic_batch(len(counts), tuple(policy.config.image_size), MAX_BOXES,
                           generator=torch.Generator().manual_seed(seed), n_boxes=counts)
    return (layout_image(data["image"], layout), data["boxes"], data["box_mask"], data["speed"], data["command"])


def check_layout(layout: str) -> None:
    """:class:`ExportError` unless ``layout`` is one of :data:`IMAGE_LAYOUTS`."""
    if layout not in IMAGE_LAYOUTS:
        raise ExportError(f"image layout {layout!r} is not one of {', '.join(IMAGE_LAYOUTS)}")


def layout_image(image: torch.Tensor, layout: str) -> torch.Tensor:
    """The env's ``uint8 [B, H, W, 3]`` image as ``layout`` (:data:`IMAGE_LAYOUTS`) takes it."""
    check_layout(layout)
    return image if layout == "hwc" else image.permute(0, 3, 1, 2).float().div(255.0).contiguous()


# ------------------------------------------------------------------------------ writing
def metadata(policy: OCDrivePolicy, export_format: str, layout: str,
             checkpoint: str | os.PathLike | None = None) -> dict[str, Any]:
    """What an exported file records about itself (:data:`METADATA_FILE`)."""
    H, W = policy.config.image_size
    doc: dict[str, Any] = {
        "format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "export_format": export_format,
        "model": policy.config.name, "image_size": [H, W], "max_boxes": MAX_BOXES,
        "n_actions": policy.config.n_actions, "action_names": list(ACTION_NAMES), "use_speed": policy.config.use_speed,
        "command_mode": policy.config.command_mode, "lateral": policy.config.lateral,
        "image_layout": layout,
        "inputs": {"image": IMAGE_LAYOUTS[layout].replace("H, W", f"H={H}, W={W}"),
                   "boxes": f"float32 [B, {MAX_BOXES}, 4], xyxy pixels",
                   "box_mask": f"uint8 or bool [B, {MAX_BOXES}], nonzero = a real box",
                   "speed": "float32 [B, 1], m/s" + ("" if policy.config.use_speed else " (not read by this model)"),
                   "command": "uint8 [B, 1], route command 0..3" + ("" if policy.config.uses_command
                                                                     else " (not read by this model)")},
        "outputs": {"logits": f"float32 [B, {policy.config.n_actions}], action = argmax"},
        "config": policy.config.to_dict(), "torch": torch.__version__, "torchvision": torchvision.__version__}
    if checkpoint is not None:
        doc["checkpoint"] = str(checkpoint)
        doc["weights_sha256"] = file_sha256(Path(checkpoint) / WEIGHTS_FILE)
    return doc


def _trace_quietly(fn: Callable[[], Any]) -> Any:
    """``fn()`` without the tracer's warnings: they say that shapes (the image size, K, the
    layout) become constants of the graph, which is what a fixed-shape export is; and that
    ``torch.jit.trace`` is deprecated in favour of ``torch.export`` (both formats are offered)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=r".*torch\.jit\.(trace|trace_method|script|save|load).* deprecated")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        return fn()


def _torchscript_bytes(module: FixedShapePolicy, example: tuple[torch.Tensor, ...], meta: str) -> bytes:
    traced = _trace_quietly(lambda: torch.jit.trace(module, example, check_trace=False))
    layout = json.loads(meta)["image_layout"]
    checked = _trace_quietly(lambda: torch.jit.script(TorchScriptInputCheck(traced, module.policy, layout)))
    buffer = io.BytesIO()
    _trace_quietly(lambda: torch.jit.save(checked, buffer, _extra_files={METADATA_FILE: meta}))
    return buffer.getvalue()


def _exported_program_bytes(module: FixedShapePolicy, example: tuple[torch.Tensor, ...], meta: str) -> bytes:
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    program = _trace_quietly(lambda: torch.export.export(module, example, dynamic_shapes=tuple({0: batch}
                                                                                              for _ in example)))
    buffer = io.BytesIO()
    torch.export.save(program, buffer, extra_files={METADATA_FILE: meta})
    return buffer.getvalue()


def _onnx_bytes(module: FixedShapePolicy, example: tuple[torch.Tensor, ...], meta: str) -> bytes:
    from ocdrive_agents.policies.onnx_file import onnx_bytes

    return onnx_bytes(module, example, meta)


WRITERS: dict[str, Callable[[FixedShapePolicy, tuple[torch.Tensor, ...], str], bytes]] = {
    "torchscript": _torchscript_bytes, "exported-program": _exported_program_bytes, "onnx": _onnx_bytes}
"""Each format's file, as bytes (so that a path's suffix, or a folder that cannot be written, is
the file system's business: an ``OSError``)."""


def export_policy(policy: OCDrivePolicy, out: str | os.PathLike, export_format: str = "torchscript",
                  layout: str = "hwc", checkpoint: str | os.PathLike | None = None) -> dict[str, Any]:
    """Write ``policy`` to ``out`` as ``export_format`` (:data:`EXPORT_FORMATS`) taking images in
    ``layout`` (:data:`IMAGE_LAYOUTS`); returns the file's metadata plus ``max_abs_diff``, the
    largest logit difference to the Python policy on :func:`check_inputs` (within
    :data:`TOLERANCE` as :func:`compare` says, else :class:`ExportError` and nothing is
    written). The file is written under a temporary name, read back, checked, then renamed over
    ``out``. ``policy`` is left in the mode (train or eval) it was in."""
    if export_format not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {export_format!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    check_layout(layout)
    if policy.config.drop_top:
        k = policy.config.drop_top
        raise ExportError(f"this checkpoint acts without its top {k} boxes (drop_top={k}, the counterfactual "
                          f"ablation's variant), a second pass an exported file does not make; export the "
                          f"checkpoint it was copied from")
    if any(p.device.type != "cpu" for p in policy.parameters()):
        raise ExportError("export a policy on the CPU (policy.cpu()); the exported file is traced and checked there")
    if export_format == "onnx":
        from ocdrive_agents.policies.onnx_file import missing_packages

        missing = missing_packages()
        if missing:
            raise ExportError(f"--format onnx needs the onnx extra (pip install -e \".[onnx]\"); this install has no "
                              f"{', '.join(missing)}; or use --format torchscript or exported-program")
    meta = metadata(policy, export_format, layout, checkpoint)
    example = check_inputs(policy, layout, counts=(3, 5), seed=1)   # the batch size stays free
    checks = check_inputs(policy, layout)
    result: dict[str, Any] = {}

    def write(tmp: Path) -> None:
        with torch.no_grad():
            blob = WRITERS[export_format](FixedShapePolicy(policy).eval(), example, json.dumps(meta, indent=2))
        tmp.write_bytes(blob)
        module = load_exported(tmp)[0]
        result["max_abs_diff"] = compare(policy, module, checks)
        check_refusals(policy, module, checks)

    was_training = policy.training
    try:
        policy.eval()
        atomic_write(Path(out), write)
    finally:
        policy.train(was_training)
    return {**meta, **result}


def compare(policy: OCDrivePolicy, exported: Callable[..., torch.Tensor], inputs: tuple[torch.Tensor, ...]) -> float:
    """The largest ``|logit|`` difference between ``exported`` and ``policy`` on ``inputs``.

    :class:`ExportError` where a logit differs by more than :data:`TOLERANCE` times ``1 +
    |logit|`` (float32 rounding grows with the logit; the shipped models' logits reach ~20 and
    differ by at most 5e-6), or where the actions differ on a frame whose best two logits are
    further apart than that.
    """
    with torch.no_grad():
        want = policy(*inputs).logits
        got = exported(*inputs)
    bound = TOLERANCE * (1.0 + want.abs())
    diff = float((got - want).abs().max())
    same = bool(((got - want).abs() <= bound).all())
    if want.shape[1] > 1:
        top2 = want.topk(2, dim=1).values
        decisive = (top2[:, 0] - top2[:, 1]) > 2 * bound.max(dim=1).values
        same = same and torch.equal(got.argmax(1)[decisive], want.argmax(1)[decisive])
    if not same:
        raise ExportError(f"the exported {policy.config.name!r} policy does not reproduce the Python policy "
                          f"(largest logit difference {diff:.3g}, allowed {TOLERANCE:g} x (1 + |logit|)); "
                          "nothing was written")
    return diff


def bad_inputs(policy: OCDrivePolicy, inputs: tuple[torch.Tensor, ...]) -> dict[str, tuple[torch.Tensor, ...]]:
    """Inputs that an exported file of ``policy`` must refuse, made from good ``inputs`` (one
    layout's :func:`check_inputs`), by what is wrong with them: the image at twice and half its
    size, as the other dtype, NaN and infinite real boxes and, for a model that reads the command,
    commands 4, 7 and 255."""
    image, boxes, mask, speed, command = inputs
    chw = image.is_floating_point()
    hw = (2, 3) if chw else (1, 2)
    big = image.repeat_interleave(2, dim=hw[0]).repeat_interleave(2, dim=hw[1])
    small = image[:, :, ::2, ::2] if chw else image[:, ::2, ::2]
    other = image.mul(255).to(torch.uint8) if chw else image.float()
    real = mask.bool()
    cases = {"image twice the size": (big, boxes, mask, speed, command),
             "image half the size": (small.contiguous(), boxes, mask, speed, command),
             "image of the other dtype": (other, boxes, mask, speed, command),
             "NaN real boxes": (image, boxes.masked_fill(real[:, :, None], float("nan")), mask, speed, command),
             "infinite real box": (image, boxes.masked_fill(real[:, :, None], float("inf")), mask, speed, command)}
    if policy.config.uses_command:
        for value in (N_COMMANDS, 7, 255):
            cases[f"command {value}"] = (image, boxes, mask, speed, torch.full_like(command, value))
    return cases


def check_refusals(policy: OCDrivePolicy, exported: Callable[..., torch.Tensor],
                   inputs: tuple[torch.Tensor, ...]) -> None:
    """:class:`ExportError` unless ``exported`` raises on every one of :func:`bad_inputs`."""
    taken = []
    with torch.no_grad():
        for what, args in bad_inputs(policy, inputs).items():
            try:
                exported(*args)
            except Exception:
                continue
            taken.append(what)
    if taken:
        raise ExportError(f"the exported {policy.config.name!r} policy takes inputs the policy refuses "
                          f"({', '.join(taken)}); nothing was written")


# ------------------------------------------------------------------------------ reading
def read_names(meta: dict[str, Any]) -> dict[str, Any]:
    """An exported file's metadata under today's names: a file written before the command mode
    was renamed has ``command`` (top level and in ``config``) where newer ones have
    ``command_mode`` (:data:`~ocdrive_agents.policies.config.RENAMED`); ``inputs["command"]`` is
    the route command input and keeps its name."""
    if not isinstance(meta, dict):
        return meta
    out = renamed_keys(meta) if isinstance(meta.get("command"), str) else dict(meta)
    if isinstance(out.get("config"), dict):
        out["config"] = renamed_keys(out["config"])
    return out


def load_exported(path: str | os.PathLike) -> tuple[Callable[..., torch.Tensor], dict[str, Any]]:
    """An exported file as ``(module, metadata)``: ``module(image, boxes, box_mask, speed, command) ->
    logits`` (an ``.onnx`` file: an :class:`~ocdrive_agents.policies.onnx_file.OnnxPolicy` in
    onnxruntime). What a deployment needs is only this much (torch and torchvision)::

        import json, torch, torchvision          # torchvision registers roi_align
        extra = {"ocdrive.json": ""}
        policy = torch.jit.load("sparse.pt", _extra_files=extra)
        info = json.loads(extra["ocdrive.json"])
    """
    path = Path(path)
    kind = exported_kind(path)
    if kind == "onnx":
        return _load_onnx(path)
    extra = {METADATA_FILE: ""}
    try:
        if kind == "torchscript":
            module = _trace_quietly(lambda: torch.jit.load(str(path), _extra_files=extra))
        else:
            module = torch.export.load(io.BytesIO(path.read_bytes()), extra_files=extra).module()
        return module, read_names(json.loads(extra[METADATA_FILE]))
    except Exception as exc:  # torch raises RuntimeError, KeyError, ValueError... on damaged archives
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise ExportError(f"{str(path)!r} is a damaged {kind} file ({type(exc).__name__}: {first[:200]})") from None


def _load_onnx(path: Path) -> tuple[Callable[..., torch.Tensor], dict[str, Any]]:
    """An ``.onnx`` export as ``(OnnxPolicy, metadata)`` (:func:`load_exported`)."""
    from ocdrive_agents.policies.onnx_file import OnnxPolicy, missing_packages, read_metadata

    if missing_packages(("onnxruntime",)):
        raise ExportError(f"{str(path)!r} is an ONNX file; running it needs onnxruntime (pip install -e \".[onnx]\")")
    try:
        return OnnxPolicy(path), read_names(read_metadata(path))
    except Exception as exc:  # onnxruntime's own errors on a file it cannot load
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise ExportError(f"{str(path)!r} is a damaged onnx file ({type(exc).__name__}: {first[:200]})") from None


def exported_kind(path: str | os.PathLike) -> str:
    """``"torchscript"``, ``"exported-program"`` (zip archives, told apart by their members) or
    ``"onnx"`` (an ONNX model holding the metadata entry; known where the ``onnx`` package is
    installed); :class:`ExportError` for a file that is none of them."""
    if Path(path).is_file() and not zipfile.is_zipfile(path):
        from ocdrive_agents.policies.onnx_file import read_metadata

        if read_metadata(path) is not None:
            return "onnx"
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (OSError, zipfile.BadZipFile) as exc:
        raise ExportError(f"{str(path)!r} is not an exported policy ({exc})") from None
    if not any(n.endswith(f"/extra/{METADATA_FILE}") for n in names):
        raise ExportError(f"{str(path)!r} is not an exported OCDrive policy (no {METADATA_FILE} inside)")
    return "exported-program" if any(n.endswith("/archive_format") for n in names) else "torchscript"


# ------------------------------------------------------------------------------ the command
def build_parser() -> Parser:
    """The flags of ``python -m ocdrive_agents.export_policy``."""
    ap = Parser(prog="python -m ocdrive_agents.export_policy", description=__doc__.split("\n\n")[0].replace("``", ""),
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Exit codes: 0 done, 1 error (one line), 2 bad arguments.")
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", type=Path, metavar="DIR",
                       help="a checkpoint directory (ocdrive_agents.train --out, or ocdrive_agents/checkpoints/...)")
    which.add_argument("--model", choices=MODEL_NAMES,
                       help="a model shipped with the package, with --scene and --boxes "
                            "(ocdrive_agents/checkpoints/<scene>-<model>-<boxes>)")
    ap.add_argument("--scene", choices=SCENES, default="urban", help="the shipped model's scene (default: urban)")
    ap.add_argument("--boxes", choices=BOX_STREAMS, default="gt",
                    help="the box stream the shipped model was trained on (default: gt)")
    ap.add_argument("--format", default="torchscript", choices=tuple(EXPORT_FORMATS),
                    help="torchscript (torch.jit.load), exported-program (torch.export.load) or onnx "
                         "(onnxruntime alone, no torch; needs pip install -e \".[onnx]\"; see docs/onnx.md) "
                         "(default: torchscript)")
    ap.add_argument("--out", required=True, type=Path, metavar="FILE", help="the file to write (replaced if it exists)")
    ap.add_argument("--image", default="hwc", choices=tuple(IMAGE_LAYOUTS),
                    help="image input: hwc = the env's uint8 [B, H, W, 3] (default), "
                         "chw = float [B, 3, H, W] in [0, 1]")
    console.add_verbosity(ap)
    return ap


def _run(args: argparse.Namespace) -> int:
    if args.out.is_dir():
        raise UsageError(f"--out {str(args.out)!r} is a directory; give the file to write")
    if args.checkpoint is None:                 # --model: the shipped model of that name
        args.checkpoint = shipped_checkpoint(args.scene, args.model, args.boxes)
        if not args.checkpoint.is_dir():
            raise UsageError(f"no shipped model {args.checkpoint.name} (in {args.checkpoint.parent}); "
                             "give --checkpoint DIR for a run of your own")
    policy, _ = load_checkpoint(args.checkpoint)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    info = export_policy(policy, args.out, args.format, args.image, checkpoint=args.checkpoint)
    H, W = info["image_size"]
    print(f"wrote {args.out} ({args.format}, model {info['model']}, image {H}x{W} {args.image}, "
          f"K={info['max_boxes']}); "
          f"largest logit difference to the Python policy {info['max_abs_diff']:.2g}")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.export_policy``: exit code 0, 1 (an error) or 2 (bad flags)."""
    return run_main(build_parser(), argv, _run)


__all__ = ["EXPORT_FORMATS", "IMAGE_LAYOUTS", "METADATA_FILE", "EXPORT_FORMAT", "EXPORT_VERSION", "TOLERANCE",
           "INPUT_KEYS", "ExportError", "FixedShapePolicy", "TorchScriptInputCheck", "observation_inputs",
           "check_inputs", "check_layout", "layout_image", "metadata", "export_policy", "compare", "bad_inputs",
           "check_refusals", "read_names", "load_exported", "exported_kind", "build_parser", "main"]
