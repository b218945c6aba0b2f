"""``--format onnx`` (issue 29, item 3): every shipped model (the six, RoIAlign included) exported
by the command runs in onnxruntime, in an interpreter without torch, and gives PyTorch's logits
on real frames of the env (atol 1e-4, and the same actions); the file refuses the bad inputs the
other formats refuse (onnxruntime's input checks, and the NaN-box and command checks built into
the graph) and takes what they take (anything in padding rows); docs/onnx.md's example drives the
env from the file with onnxruntime alone. Skips, saying so, without the onnx extra."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

for _name in ("onnx", "onnxruntime", "onnxscript"):
    pytest.importorskip(_name, reason="the onnx extra is not installed (pip install -e '.[onnx]')")

from ocdrive_env.spec import MAX_BOXES  # noqa: E402

from ocdrive_agents.drivers import SHIPPED  # noqa: E402
from ocdrive_agents.names import MODEL_NAMES  # noqa: E402
from ocdrive_agents.policies import build_model, load_checkpoint  # noqa: E402
from ocdrive_agents.policies.export import (INPUT_KEYS, bad_inputs, check_inputs, export_policy,  # noqa: E402
                                            exported_kind, load_exported, main, observation_inputs)
from ocdrive_agents.policies.latency import real_frames  # noqa: E402
from ocdrive_agents.policies.onnx_file import BOXES_MESSAGE, COMMAND_MESSAGE  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

ATOL = 1e-4
"""onnxruntime's logits may differ from PyTorch's by this much (they differ by ~1e-6 on the shipped models)."""
DOCS = Path(__file__).resolve().parents[3] / "docs" / "onnx.md"


def _frames() -> dict[str, np.ndarray]:
    """Real frames of the town (the expert driving), with 0, 1, some and K boxes, and junk
    (NaN, inf, huge) in the padding rows of one: a batch of the five inputs."""
    seen = real_frames(24, seed=3)
    some = max(seen, key=lambda o: int(o["box_mask"].sum()))
    real = some["boxes"][some["box_mask"].astype(bool)]
    out = []
    for n, i in ((0, 0), (1, 5), (MAX_BOXES, 10)):
        f = {k: np.array(v) for k, v in seen[i].items()}
        f["boxes"][:] = real[np.arange(MAX_BOXES) % len(real)] + np.arange(MAX_BOXES, dtype=np.float32)[:, None]
        f["box_mask"][:] = np.arange(MAX_BOXES) < n
        out.append(f)
    junk = {k: np.array(v) for k, v in some.items()}
    junk["boxes"][~junk["box_mask"].astype(bool)] = np.array([np.nan, -1e9, np.inf, 5.0], np.float32)
    out += [some, junk] + seen[-3:]
    return {k: np.stack([f[k] for f in out]) for k in INPUT_KEYS}


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    """Each shipped town model exported by the command, and what onnxruntime computes with each
    file in a fresh interpreter that imports onnxruntime and numpy only."""
    root = tmp_path_factory.mktemp("onnx")
    files = {}
    for name in MODEL_NAMES:
        files[name] = root / f"{name}.onnx"
        argv = ["--checkpoint", str(SHIPPED / f"urban-{name}-gt"), "--format", "onnx", "--out", str(files[name]), "-q"]
        assert main(argv) == 0
    frames = _frames()
    np.savez(root / "frames.npz", **frames)
    script = textwrap.dedent("""
        import json, sys
        import numpy as np, onnxruntime as ort
        frames, out = dict(np.load(sys.argv[1])), {}
        for path in sys.argv[3:]:
            s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
            feed = {i.name: frames[i.name] for i in s.get_inputs()}
            out[path + ":batch"] = s.run(["logits"], feed)[0]
            out[path + ":one"] = np.concatenate([s.run(["logits"], {k: v[b:b + 1] for k, v in feed.items()})[0]
                                                 for b in range(len(frames["image"]))])
            out[path + ":meta"] = np.array(s.get_modelmeta().custom_metadata_map["ocdrive.json"])
        out["modules"] = np.array(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "ocdrive_agents")))
        np.savez(sys.argv[2], **out)
    """)
    subprocess.run([sys.executable, "-I", "-c", script, str(root / "frames.npz"), str(root / "out.npz"),
                    *map(str, files.values())], check=True, timeout=300)
    return {"files": files, "frames": frames, "out": dict(np.load(root / "out.npz"))}


def test_onnxruntime_alone_gives_pytorchs_logits_on_real_frames(exported):
    out, frames = exported["out"], exported["frames"]
    assert list(out["modules"]) == []                               # neither torch nor the package
    counts = frames["box_mask"].sum(1)
    assert {0, 1, MAX_BOXES} <= set(counts) and any(1 < c < MAX_BOXES for c in counts)
    for name, path in exported["files"].items():
        model, _ = load_checkpoint(SHIPPED / f"urban-{name}-gt")
        with torch.no_grad():
            want = model.eval()(*observation_inputs(frames)).logits.numpy()
        for how in ("batch", "one"):
            got = out[f"{path}:{how}"]
            assert np.allclose(got, want, rtol=0, atol=ATOL), (name, how, np.abs(got - want).max())
            assert np.array_equal(got.argmax(1), want.argmax(1)), (name, how)
        meta = json.loads(str(out[f"{path}:meta"]))
        assert meta["model"] == name and meta["export_format"] == "onnx" and meta["image_size"] == [96, 160]


def test_the_file_refuses_what_the_other_formats_refuse(exported):
    model, _ = load_checkpoint(SHIPPED / "urban-sparse-gt")
    module, meta = load_exported(exported["files"]["sparse"])
    assert exported_kind(exported["files"]["sparse"]) == "onnx" and meta["model"] == "sparse"
    cases = bad_inputs(model, check_inputs(model))
    assert {"NaN real boxes", "command 4", "image of the other dtype"} <= set(cases)
    for what, args in cases.items():
        with pytest.raises(Exception) as err:
            module(*args)
        message = str(err.value)
        expected = (BOXES_MESSAGE if "box" in what else COMMAND_MESSAGE if "command" in what
                    else "Unexpected input data type" if "dtype" in what else "invalid dimensions for input: image")
        assert expected in message, (what, message)
    good = check_inputs(model)
    mask = good[2].bool()
    junk = good[1].masked_fill(~mask[:, :, None], float("nan"))   # padding rows may hold anything
    with torch.no_grad():
        assert torch.equal(module(good[0], junk, *good[2:]), module(*good))
        bool_mask = (good[0], good[1], mask, *good[3:])
        with pytest.raises(Exception, match="Unexpected input data type"):   # one dtype per ONNX input
            module(*bool_mask)


def test_a_model_that_does_not_read_the_command_takes_any(tmp_path):
    torch.manual_seed(0)
    model = build_model("heuristic", channels=(8, 8), feature_dim=8, roi_size=2, k=3).eval()
    assert not model.config.uses_command
    info = export_policy(model, tmp_path / "h.onnx", "onnx")
    module, _ = load_exported(tmp_path / "h.onnx")
    good = check_inputs(model)
    with torch.no_grad():
        assert torch.allclose(module(*good[:4], torch.full_like(good[4], 7)), model(*good).logits, atol=ATOL)
    assert info["max_abs_diff"] < 1e-5 and "command 7" not in bad_inputs(model, good)


def test_a_damaged_onnx_file_is_one_clear_error(exported, tmp_path):
    data = exported["files"]["dense"].read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(Exception, match="not an exported policy"):
        load_exported(cut)


def test_the_docs_example_drives_the_env_with_onnxruntime_alone(exported, tmp_path):
    text = DOCS.read_text()
    (code,) = [block for block in re.findall(r"```python\n(.*?)```", text, re.S) if "onnxruntime" in block]
    shutil.copy(exported["files"]["sparse"], tmp_path / "sparse.onnx")
    guard = "import sys\nsys.modules['torch'] = None  # any import of torch fails\n"
    run = subprocess.run([sys.executable, "-c", guard + code], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert re.fullmatch(r"sparse: drove \d+ m in 240 frames; last action \S+\n", run.stdout), run.stdout
    assert "--format onnx" in text and "LATENCY_TABLE" not in text
