"""The ``onnx`` format of ``python -m ocdrive_agents.export_policy`` (:mod:`ocdrive_agents.policies.export`):
a policy as one ``.onnx`` file that onnxruntime runs with nothing else (no torch, no package).

Needs the optional extra ``pip install -e ".[onnx]"`` (``onnx``, ``onnxruntime`` and
``onnxscript``, the last for torch's ``torch.export``-based ONNX exporter, the one torch keeps;
its older TorchScript-based one is deprecated). The graph is :class:`~ocdrive_agents.policies.export.FixedShapePolicy`
through ``torch.export``, at opset :data:`OPSET` (RoIAlign is ONNX's own ``RoiAlign`` with
``half_pixel`` coordinates, torchvision's ``aligned=True``), batch size free, everything else
fixed. It takes the five inputs of the other formats, by name, and returns ``logits``:

* ``image``: ``uint8 [B, H, W, 3]`` (``--image hwc``) or ``float32 [B, 3, H, W]`` in [0, 1]
  (``--image chw``), H x W the model's own;
* ``boxes``: ``float32 [B, 32, 4]``; ``box_mask``: ``uint8 [B, 32]`` (a bool mask, which the
  TorchScript file also takes, must be cast to uint8: an ONNX input has one dtype);
  ``speed``: ``float32 [B, 1]``; ``command``: ``uint8 [B, 1]`` (every model takes all five);
* -> ``logits``: ``float32 [B, 9]``. The metadata (:data:`~ocdrive_agents.policies.export.METADATA_FILE`,
  the same JSON as the other formats) is the model's ``metadata_props`` entry ``ocdrive.json``
  (``session.get_modelmeta().custom_metadata_map`` in onnxruntime).

**What the file refuses.** onnxruntime itself refuses an input of another dtype, or of another
size in a fixed dimension (the image's size and layout, K = 32, the 4 box coordinates, the 1 of
``speed`` and ``command``), or a missing input. ONNX has no assert operator, so the value checks
of the other formats are built into the graph by :func:`add_input_checks` as a ``Gather`` from a
one-element tensor at index 0 when the input is good and 1 when it is not: onnxruntime refuses
the out-of-range index (``INVALID_ARGUMENT``, ``indices element out of data bounds``) and its
error names the node, whose name is the message (``boxes must be finite where box_mask marks a
real box ...``, ``command must hold route commands 0..3 ...``). The graph reads the boxes and the
command only through the checks (the boxes plus the gathered zero; the command chosen by a
``Where`` on it), so they run before anything else (a NaN real box never reaches ``RoiAlign``),
and the logits depend on every check, so that none can be pruned. That covers NaN or infinite
real boxes and, in a model that reads it, a command above 3, as the other formats.

What the file does **not** refuse by itself: on an execution provider or a runtime other than
onnxruntime's CPU one (the one the export is checked on and this package uses), a ``Gather``
whose index is out of range may not raise, and then NaN boxes or a command of 7 give logits
instead of an error: check those inputs before such a runtime sees them. Inputs whose batch sizes
differ are refused only where the graph first combines them (a ``Concat``'s error, not a message
of ours). Every export is shown the inputs it must refuse (:func:`~ocdrive_agents.policies.export.check_refusals`)
in onnxruntime before it is written.

:class:`OnnxPolicy` runs a file in onnxruntime as the package's other exported files run
(``module(image, boxes, box_mask, speed, command) -> logits``, torch tensors or numpy arrays),
for the export's own checks and :func:`~ocdrive_agents.policies.export.load_exported`;
``docs/onnx.md`` drives the env with onnxruntime alone.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import warnings
from typing import Any

import numpy as np

from ocdrive_agents.policies.config import ExportError

OPSET = 18
"""The ONNX opset of the files (onnxruntime 1.14 and later run it; torch's exporter starts at 18)."""
PACKAGES = ("onnx", "onnxruntime", "onnxscript")
"""What writing an ONNX file needs (the ``onnx`` extra); running one needs onnxruntime (and numpy) only."""
INPUT_NAMES = ("image", "boxes", "box_mask", "speed", "command")
OUTPUT_NAME = "logits"
METADATA_KEY = "ocdrive.json"


def missing_packages(names=PACKAGES) -> list[str]:
    """The packages of ``names`` this install lacks."""
    return [n for n in names if importlib.util.find_spec(n) is None]


# ------------------------------------------------------------------------------ writing
def onnx_bytes(module, example: tuple, meta: str) -> bytes:
    """The ``.onnx`` file of ``module`` (a :class:`~ocdrive_agents.policies.export.FixedShapePolicy`
    in eval mode) traced on ``example`` with the input checks (:func:`add_input_checks`) and
    ``meta`` (JSON) as its ``ocdrive.json`` metadata; checked by ``onnx.checker``."""
    import onnx
    import torch


    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    log = io.StringIO()
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(module, example, dynamo=True, opset_version=OPSET, input_names=INPUT_NAMES,
                                        output_names=[OUTPUT_NAME], dynamic_shapes=tuple({0: batch} for _ in example),
                                        optimize=True, verbose=False, report=False)
            model = program.model_proto
    except Exception as exc:                # the exporter's own failure: its message and what it printed
        tail = " ".join(log.getvalue().split())[-300:]
        raise ExportError(f"torch's ONNX exporter failed ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
                          + (f"; it said: {tail}" if tail else "")) from None
    add_input_checks(model, reads_command=bool(module.policy.config.uses_command))
    del model.metadata_props[:]
    model.metadata_props.add(key=METADATA_KEY, value=meta)
    model.producer_name, model.doc_string = "ocdrive_agents.export_policy", f"OCDrive {module.policy.config.name} policy"
    onnx.checker.check_model(model)
    return model.SerializeToString()


BOXES_MESSAGE = "boxes must be finite where box_mask marks a real box (xyxy pixels); got NaN or inf"
COMMAND_MESSAGE = ("command must hold route commands 0..3 (the env's 'command' observation: 0 follow, 1 left, "
                   "2 straight, 3 right); got another value")


def add_input_checks(model, reads_command: bool) -> None:
    """Build the value checks into ``model`` (an ``onnx.ModelProto`` whose graph has the inputs
    :data:`INPUT_NAMES` and the output ``logits``), in place: finite real boxes always, the
    command's range where the model reads it (see the module docstring)."""
    from onnx import TensorProto, helper

    FLOAT, INT64 = TensorProto.FLOAT, TensorProto.INT64
    node = helper.make_node
    g = model.graph
    consts = [helper.make_tensor("chk_zero", FLOAT, [1], [0.0]), helper.make_tensor("chk_one", FLOAT, [], [1.0]),
              helper.make_tensor("chk_last_command", FLOAT, [], [3.0]),
              helper.make_tensor("chk_axis2", INT64, [1], [2]), helper.make_tensor("chk_shape1", INT64, [1], [1])]
    # 1.0 where a real box (box_mask nonzero) has a NaN or infinite coordinate: [B, K]
    nodes = [node("IsNaN", ["boxes"], ["chk_nan"]), node("IsInf", ["boxes"], ["chk_inf"]),
             node("Or", ["chk_nan", "chk_inf"], ["chk_bad"]), node("Cast", ["chk_bad"], ["chk_bad_f"], to=FLOAT),
             node("ReduceMax", ["chk_bad_f", "chk_axis2"], ["chk_bad_row"], keepdims=0),
             node("Cast", ["box_mask"], ["chk_mask_f"], to=FLOAT), node("Min", ["chk_mask_f", "chk_one"], ["chk_real"]),
             node("Mul", ["chk_bad_row", "chk_real"], ["chk_boxes_flags"])]
    checks = [("chk_boxes", BOXES_MESSAGE)]
    if reads_command:           # 1.0 where a command is above 3 (uint8: never below 0): [B, 1]
        nodes += [node("Cast", ["command"], ["chk_command_f"], to=FLOAT),
                  node("Greater", ["chk_command_f", "chk_last_command"], ["chk_command_bad"]),
                  node("Cast", ["chk_command_bad"], ["chk_command_flags"], to=FLOAT)]
        checks.append(("chk_command", COMMAND_MESSAGE))
    for stem, message in checks:    # any flag set -> index 1 into a one-element tensor: onnxruntime refuses
        nodes += [node("ReduceSum", [f"{stem}_flags"], [f"{stem}_count"], keepdims=0),   # 0 for an empty batch
                  node("Min", [f"{stem}_count", "chk_one"], [f"{stem}_any"]),
                  node("Cast", [f"{stem}_any"], [f"{stem}_index0"], to=INT64),
                  node("Reshape", [f"{stem}_index0", "chk_shape1"], [f"{stem}_index"]),
                  node("Gather", ["chk_zero", f"{stem}_index"], [f"{stem}_zero"], axis=0, name=message)]
    # every node reads the checked boxes (+ 0.0) and the checked command (the same, once checked), so
    # that the checks run first; the logits depend on every check, so that none can be pruned
    checked = {"boxes": "chk_boxes_checked", OUTPUT_NAME: "chk_logits"}
    nodes.append(node("Add", ["boxes", "chk_boxes_zero"], ["chk_boxes_checked"]))
    if reads_command:
        checked["command"] = "chk_command_checked"
        nodes += [node("Cast", ["chk_command_zero"], ["chk_command_false"], to=TensorProto.BOOL),
                  node("Where", ["chk_command_false", "command", "command"], ["chk_command_checked"])]
    body = list(g.node)
    for n in body:
        n.input[:] = [checked.get(x, x) for x in n.input]
        n.output[:] = ["chk_logits" if x == OUTPUT_NAME else x for x in n.output]
    zeros = [f"{stem}_zero" for stem, _ in checks]
    if len(zeros) > 1:
        nodes.append(node("Add", zeros, ["chk_all_zero"]))
    tail = [node("Add", ["chk_logits", "chk_all_zero" if len(zeros) > 1 else zeros[0]], [OUTPUT_NAME])]
    g.initializer.extend(consts)
    del g.node[:]
    g.node.extend(nodes + body + tail)


# ------------------------------------------------------------------------------ reading
def read_metadata(path) -> dict[str, Any] | None:
    """The ``ocdrive.json`` metadata of an ONNX file, or None for a file that is not an ONNX
    model holding it (or where the ``onnx`` package is missing)."""
    import json

    if importlib.util.find_spec("onnx") is None:
        return None
    import onnx

    try:
        model = onnx.load_model(str(path), load_external_data=False)
    except Exception:       # not protobuf, or not a model
        return None
    entry = {p.key: p.value for p in model.metadata_props}.get(METADATA_KEY)
    try:
        return None if entry is None else json.loads(entry)
    except ValueError:
        return None


class OnnxPolicy:
    """An ``.onnx`` policy file in an onnxruntime session on the CPU, called like the other
    exported files: ``policy(image, boxes, box_mask, speed, command) -> logits`` (torch tensors in,
    a torch tensor out; numpy arrays in, a numpy array out). ``threads``: onnxruntime's
    intra-op threads (0: its default, every core). Bad inputs raise onnxruntime's own error."""

    def __init__(self, path, threads: int = 0) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.log_severity_level = 4              # nothing on stderr: a refused input raises its error
        if threads:
            options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]

    def __call__(self, *inputs):
        torch_in = any(type(t).__module__.startswith("torch") for t in inputs)
        feed = {name: (t.numpy() if hasattr(t, "numpy") and not isinstance(t, np.ndarray) else np.asarray(t))
                for name, t in zip(self.inputs, inputs)}
        (logits,) = self.session.run([OUTPUT_NAME], feed)
        if torch_in:
            import torch

            return torch.from_numpy(logits)
        return logits


__all__ = ["OPSET", "PACKAGES", "INPUT_NAMES", "OUTPUT_NAME", "METADATA_KEY", "BOXES_MESSAGE", "COMMAND_MESSAGE",
           "missing_packages", "onnx_bytes", "add_input_checks", "read_metadata", "OnnxPolicy"]
