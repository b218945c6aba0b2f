"""A trained policy as one file that runs without the training code:
``python -m ocdrive_agents.export_policy --checkpoint runs/urban-sparse-gt --format torchscript --out sparse.pt``.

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

Formats: ``torchscript`` (``torch.jit.trace``; load with ``torch.jit.load``) and
``exported-program`` (``torch.export``; load with ``torch.export.load(...).module()``). Both
record the metadata (:data:`METADATA_FILE`, JSON: model, image size, K, action names, inputs) and
need ``import torchvision`` before loading (RoIAlign is torchvision's registered operator
``torchvision::roi_align``); nothing of this package is needed. ``onnx`` is refused (not
implemented: the install this was written on had no ``onnx`` package to build or check such a
file with). Every export is read back and compared with the Python policy on frames with 0, 1,
some and K boxes before it is renamed into place. A checkpoint executed with ``drop_top`` (the
counterfactual ablation's copy, :func:`~ocdrive_agents.policies.checkpoint.with_drop_top`) is
refused: its second pass without the top boxes is not part of the exported graph.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import io
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
import torch.nn as nn
import torchvision

from ocdrive_env.control import ACTION_NAMES
from ocdrive_env.spec import MAX_BOXES

from ocdrive_agents import console
from ocdrive_agents.cli import EXIT_OK, Parser, UsageError, run_main
from ocdrive_agents.files import atomic_write
from ocdrive_agents.policies.bench import synthetic_batch
from ocdrive_agents.policies.checkpoint import WEIGHTS_FILE, file_sha256, load_checkpoint
from ocdrive_agents.policies.config import ModelError
from ocdrive_agents.policies.policy import OCDrivePolicy

EXPORT_FORMATS: tuple[str, ...] = ("torchscript", "exported-program", "onnx")
"""The formats ``--format`` names (customary file suffixes: ``.pt``, ``.pt2``, ``.onnx``)."""
IMAGE_LAYOUTS: dict[str, str] = {"hwc": "uint8 [B, H, W, 3], 0..255 (the env's image)",
                                 "chw": "float32 [B, 3, H, W], 0..1"}
"""The image inputs an exported file can take (one per file)."""
METADATA_FILE = "ocdrive.json"
"""The extra file of the exported archive that holds its metadata (JSON)."""
EXPORT_FORMAT = "ocdrive-exported-policy"
EXPORT_VERSION = 2
TOLERANCE = 1e-5
"""An export's logits may differ from the Python policy's by this much times ``1 + |logit|`` (:func:`compare`)."""
INPUT_KEYS = ("image", "boxes", "box_mask", "speed", "command")
"""The observation keys a policy reads, in the order of its inputs (any other key is ignored)."""


class ExportError(ModelError):
    """An export that cannot be written: a format this install cannot make, or a file that does
    not reproduce the policy."""


class FixedShapePolicy(nn.Module):
    """``policy``'s logits with no data-dependent shape, for tracing and export.

    ``forward(image, boxes, box_mask, speed, command) -> logits [B, n_actions]``, inputs as
    :class:`~ocdrive_agents.policies.policy.OCDrivePolicy` takes them (``speed`` is read only
    by a ``use_speed`` model, ``command`` by a model that reads the route command). The weights are ``policy``'s own (shared, not copied); only the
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
        "command": policy.config.command, "lateral": policy.config.lateral,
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
        warnings.filterwarnings("ignore", message=r".*torch\.jit\.(trace|trace_method|save|load).* deprecated")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        return fn()


def _torchscript_bytes(module: FixedShapePolicy, example: tuple[torch.Tensor, ...], meta: str) -> bytes:
    traced = _trace_quietly(lambda: torch.jit.trace(module, example, check_trace=False))
    buffer = io.BytesIO()
    _trace_quietly(lambda: torch.jit.save(traced, buffer, _extra_files={METADATA_FILE: meta}))
    return buffer.getvalue()


def _exported_program_bytes(module: FixedShapePolicy, example: tuple[torch.Tensor, ...], meta: str) -> bytes:
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    program = _trace_quietly(lambda: torch.export.export(module, example, dynamic_shapes=tuple({0: batch}
                                                                                              for _ in example)))
    buffer = io.BytesIO()
    torch.export.save(program, buffer, extra_files={METADATA_FILE: meta})
    return buffer.getvalue()


WRITERS: dict[str, Callable[[FixedShapePolicy, tuple[torch.Tensor, ...], str], bytes]] = {
    "torchscript": _torchscript_bytes, "exported-program": _exported_program_bytes}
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
        why = ("this install has no onnx package to write and check ONNX files with"
               if importlib.util.find_spec("onnx") is None else "ONNX export is not implemented yet")
        raise ExportError(f"--format onnx is not available: {why}; use --format torchscript or exported-program")
    meta = metadata(policy, export_format, layout, checkpoint)
    example = check_inputs(policy, layout, counts=(3, 5), seed=1)   # the batch size stays free
    checks = check_inputs(policy, layout)
    result: dict[str, Any] = {}

    def write(tmp: Path) -> None:
        with torch.no_grad():
            blob = WRITERS[export_format](FixedShapePolicy(policy).eval(), example, json.dumps(meta, indent=2))
        tmp.write_bytes(blob)
        result["max_abs_diff"] = compare(policy, load_exported(tmp)[0], checks)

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


# ------------------------------------------------------------------------------ reading
def load_exported(path: str | os.PathLike) -> tuple[Callable[..., torch.Tensor], dict[str, Any]]:
    """An exported file as ``(module, metadata)``: ``module(image, boxes, box_mask, speed, command) ->
    logits``. What a deployment needs is only this much (torch and torchvision)::

        import json, torch, torchvision          # torchvision registers roi_align
        extra = {"ocdrive.json": ""}
        policy = torch.jit.load("sparse.pt", _extra_files=extra)
        info = json.loads(extra["ocdrive.json"])
    """
    path = Path(path)
    kind = exported_kind(path)
    extra = {METADATA_FILE: ""}
    try:
        if kind == "torchscript":
            module = _trace_quietly(lambda: torch.jit.load(str(path), _extra_files=extra))
        else:
            module = torch.export.load(io.BytesIO(path.read_bytes()), extra_files=extra).module()
        return module, json.loads(extra[METADATA_FILE])
    except Exception as exc:  # torch raises RuntimeError, KeyError, ValueError... on damaged archives
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise ExportError(f"{str(path)!r} is a damaged {kind} file ({type(exc).__name__}: {first[:200]})") from None


def exported_kind(path: str | os.PathLike) -> str:
    """``"torchscript"`` or ``"exported-program"``: what an exported file is, from its zip members;
    :class:`ExportError` for a file that is neither."""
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
    ap.add_argument("--checkpoint", required=True, type=Path, metavar="DIR",
                    help="a checkpoint directory (ocdrive_agents.train --out, or ocdrive_agents/checkpoints/...)")
    ap.add_argument("--format", default="torchscript", choices=tuple(EXPORT_FORMATS),
                    help="torchscript (torch.jit.load), exported-program (torch.export.load) or onnx "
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
           "INPUT_KEYS", "ExportError", "FixedShapePolicy", "observation_inputs", "check_inputs", "check_layout",
           "layout_image",
           "metadata", "export_policy", "compare", "load_exported", "exported_kind", "build_parser", "main"]
