"""Exporting a policy (issue 17, item 8): the fixed-shape forward equals the normal one on real
observations with 0, 1, some and K boxes, and the exported TorchScript / ``torch.export`` files,
loaded in a fresh interpreter that imports torch and torchvision only, give the same logits."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ocdrive_env  # noqa: F401  (registers the envs)
from ocdrive_env.control import ACTION_NAMES
from ocdrive_env.spec import MAX_BOXES

from ocdrive_agents.drivers import SHIPPED, ExpertPID, PolicyDriver
from ocdrive_agents.names import MODEL_NAMES
from ocdrive_agents.policies import build_model, load_checkpoint, save_checkpoint
from ocdrive_agents.policies.checkpoint import with_drop_top
from ocdrive_agents.policies.export import (METADATA_FILE, ExportError, FixedShapePolicy, check_inputs, compare,
                                            export_policy, load_exported, main, observation_inputs)

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = {"channels": (8, 8), "feature_dim": 8, "roi_size": 2, "k": 3}
"""A small random-init config for every model (a few variants on top, so more code paths are exported)."""
VARIANTS = {"dense": {"use_speed": True}, "sparse": {"selector_hidden": 4}, "pixel_attention": {"selector_hidden": 4}}
SHIPPED_MODEL = "urban-sparse_concat-gt"


def _tiny(name: str, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(name, **TINY, **VARIANTS.get(name, {})).eval()


def _drive(steps: int = 24, seed: int = 3) -> list[dict]:
    """Real observations of OCDrive-Urban-v0 under the expert (``command`` included, an input of
    the exported files), each with an extra key a newer env may add, which the exported path must
    ignore."""
    env = gym.make("OCDrive-Urban-v0")
    driver = ExpertPID()
    obs, _ = env.reset(seed=seed)
    driver.reset(env.unwrapped, seed)
    frames = []
    for _ in range(steps):
        frames.append({**obs, "future_key": np.int64(1)})
        obs, _, term, trunc, _ = env.step(driver.act(obs, env.unwrapped))
        if term or trunc:
            break
    env.close()
    return frames


def _with_boxes(obs: dict, n: int) -> dict:
    """``obs`` with exactly ``n`` real boxes: its first ``n`` (the rows after them keep whatever
    they held, marked padding), or all K rows, the camera's boxes repeated with a shift."""
    boxes, mask = obs["boxes"].copy(), obs["box_mask"].copy()
    real = boxes[mask.astype(bool)]
    assert len(real) >= 2
    if n == MAX_BOXES:
        shift = np.arange(MAX_BOXES, dtype=np.float32)[:, None] * np.float32(1.5)
        boxes = real[np.arange(MAX_BOXES) % len(real)] + shift
    else:
        boxes[: len(real)] = real
    mask[:] = 0
    mask[:n] = 1
    return {**obs, "boxes": boxes, "box_mask": mask}


@pytest.fixture(scope="module")
def frames() -> list[dict]:
    """Real frames with 0, 1, some (as the camera saw them) and K boxes, plus a few more as seen."""
    seen = _drive()
    some = max(seen, key=lambda o: int(o["box_mask"].sum()))
    out = [_with_boxes(seen[0], 0), _with_boxes(seen[5], 1), some, _with_boxes(seen[10], MAX_BOXES)]
    return out + seen[-3:]


def _batch(frames: list[dict]) -> dict:
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def _logits(model, inputs) -> torch.Tensor:
    with torch.no_grad():
        return model(*inputs).logits


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_fixed_shape_forward_equals_the_normal_forward(name, frames):
    model = _tiny(name)
    fixed = FixedShapePolicy(model).eval()
    counts = [int(f["box_mask"].sum()) for f in frames]
    assert {0, 1, MAX_BOXES} <= set(counts) and any(1 < c < MAX_BOXES for c in counts)
    batch = observation_inputs(_batch(frames))
    with torch.no_grad():
        assert torch.allclose(fixed(*batch), _logits(model, batch), rtol=0, atol=1e-5)
        for frame in frames:                             # one frame at a time, as a driver sees them
            one = observation_inputs(frame)
            assert torch.allclose(fixed(*one), _logits(model, one), rtol=0, atol=1e-5)
    assert not model.head.fixed_shape                    # the policy's own head is untouched


@pytest.mark.parametrize("name", ["dense", "sparse", "heuristic"])
def test_fixed_shape_ignores_what_padding_rows_hold(name, frames):
    model = _tiny(name)
    fixed = FixedShapePolicy(model).eval()
    frame = frames[2]
    junk = frame["boxes"].copy()
    junk[~frame["box_mask"].astype(bool)] = np.array([np.nan, -1e9, np.inf, 5.0], dtype=np.float32)
    with torch.no_grad():
        want = fixed(*observation_inputs(frame))
        got = fixed(*observation_inputs({**frame, "boxes": junk}))
    assert torch.equal(got, want)


def test_fixed_shape_gives_the_same_actions_as_the_shipped_policy_driving(frames):
    model, _ = load_checkpoint(SHIPPED / SHIPPED_MODEL)
    driver, fixed = PolicyDriver(model), FixedShapePolicy(model).eval()
    with torch.no_grad():
        for frame in frames:
            assert int(fixed(*observation_inputs(frame))[0].argmax()) == driver.act(frame, None)


# ------------------------------------------------------------------------------ export and load
FRESH = textwrap.dedent("""
    import io, json, sys, zipfile
    import torch, torchvision                      # torchvision registers torchvision::roi_align
    files, inputs, out = sys.argv[1].split(","), torch.load(sys.argv[2], weights_only=True), sys.argv[3]
    result = {}
    for path in files:
        extra = {"ocdrive.json": ""}
        if any(n.endswith("/archive_format") for n in zipfile.ZipFile(path).namelist()):
            module = torch.export.load(io.BytesIO(open(path, "rb").read()), extra_files=extra).module()
        else:
            module = torch.jit.load(path, _extra_files=extra)
        meta = json.loads(extra["ocdrive.json"])
        with torch.no_grad():
            result[path] = {"meta": meta, **{key: module(*args) for key, args in inputs[meta["image_layout"]].items()}}
    result["modules"] = sorted(m for m in sys.modules if m.startswith("ocdrive"))
    torch.save(result, out)
""")


def _inputs(frames: list[dict]) -> dict:
    """The real frames as the exported files take them, in both image layouts, batched and one by one."""
    batch = observation_inputs(_batch(frames))
    chw = (batch[0].permute(0, 3, 1, 2).float() / 255.0,) + batch[1:]
    return {"hwc": {"batch": batch, "one": tuple(t[2:3] for t in batch)},
            "chw": {"batch": chw, "one": tuple(t[2:3] for t in chw)}}


@pytest.fixture(scope="module")
def exported(frames, tmp_path_factory) -> dict:
    """Every model exported (tiny, random init, saved as checkpoints and exported by the command)
    plus a shipped one, and what a fresh interpreter computes with the files."""
    root = tmp_path_factory.mktemp("export")
    jobs = {}
    for name in MODEL_NAMES:
        ckpt = save_checkpoint(root / f"ckpt-{name}", _tiny(name))
        jobs[root / f"{name}.pt"] = (ckpt, ["--format", "torchscript"])
    jobs[root / "shipped.pt"] = (SHIPPED / SHIPPED_MODEL, [])
    jobs[root / "sparse-chw.pt"] = (root / "ckpt-sparse", ["--image", "chw"])
    jobs[root / "heuristic.pt2"] = (root / "ckpt-heuristic", ["--format", "exported-program"])
    for out, (ckpt, flags) in jobs.items():
        assert main(["--checkpoint", str(ckpt), "--out", str(out), *flags]) == 0
    inputs = root / "inputs.pt"
    torch.save(_inputs(frames), inputs)
    result_file = root / "result.pt"
    subprocess.run([sys.executable, "-I", "-c", FRESH, ",".join(map(str, jobs)), str(inputs), str(result_file)],
                   cwd=root, check=True, timeout=300)
    result = torch.load(result_file, weights_only=False)
    return {"jobs": jobs, "result": result, "inputs": _inputs(frames)}


def test_exported_files_load_with_torch_and_torchvision_only(exported):
    assert exported["result"]["modules"] == []


def test_exported_files_give_the_python_policys_logits_and_actions(exported):
    for out, (ckpt, _) in exported["jobs"].items():
        got = exported["result"][str(out)]
        model, _ = load_checkpoint(ckpt)
        for key, args in exported["inputs"][got["meta"]["image_layout"]].items():
            want = _logits(model, args)
            assert torch.allclose(got[key], want, rtol=0, atol=1e-5), (out.name, key)
            assert torch.equal(got[key].argmax(1), want.argmax(1)), (out.name, key)


def test_exported_files_record_what_a_deployment_needs(exported, capsys):
    metas = {out.name: exported["result"][str(out)]["meta"] for out in exported["jobs"]}
    assert [metas[f"{n}.pt"]["model"] for n in MODEL_NAMES] == list(MODEL_NAMES)
    for name, meta in metas.items():
        assert meta["image_size"] == [96, 160] and meta["max_boxes"] == MAX_BOXES, name
        assert meta["action_names"] == list(ACTION_NAMES) and meta["n_actions"] == len(ACTION_NAMES), name
        assert set(meta["inputs"]) == {"image", "boxes", "box_mask", "speed", "command"} and len(meta["weights_sha256"]) == 64
    assert metas["dense.pt"]["use_speed"] and not metas["sparse.pt"]["use_speed"]
    assert metas["sparse-chw.pt"]["image_layout"] == "chw"
    assert metas["heuristic.pt2"]["export_format"] == "exported-program"
    module, meta = load_exported(next(o for o in exported["jobs"] if o.name == "heuristic.pt2"))
    assert meta == metas["heuristic.pt2"]


def test_export_from_python_leaves_the_policy_as_it_was(tmp_path):
    model = _tiny("sparse").train()
    info = export_policy(model, tmp_path / "p.pt")
    assert model.training and not model.head.fixed_shape and info["max_abs_diff"] <= 1e-5
    assert info["model"] == "sparse" and "checkpoint" not in info


def test_an_export_that_does_not_reproduce_the_policy_is_refused():
    model = _tiny("dense")
    inputs = check_inputs(model)
    assert compare(model, FixedShapePolicy(model).eval(), inputs) <= 1e-5
    with torch.no_grad():
        for wrong in (lambda *a: model(*a).logits + 1e-3, lambda *a: model(*a).logits.flip(1)):
            with pytest.raises(ExportError, match="does not reproduce"):
                compare(model, wrong, inputs)


# ------------------------------------------------------------------------------ bad input
def _one_line_error(capsys, argv: list[str], code: int) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    return err


def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    ckpt = save_checkpoint(tmp_path / "ckpt", _tiny("sparse"))
    out = tmp_path / "out.pt"
    base = ["--checkpoint", str(ckpt), "--out", str(out)]
    assert "no config.json" in _one_line_error(capsys, ["--checkpoint", str(tmp_path), "--out", str(out)], 1)
    assert "not a directory" in _one_line_error(capsys, ["--checkpoint", str(tmp_path / "nope"), "--out", str(out)], 1)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    assert "not valid JSON" in _one_line_error(capsys, ["--checkpoint", str(broken), "--out", str(out)], 1)
    assert "invalid choice" in _one_line_error(capsys, base + ["--format", "tflite"], 2)
    import ocdrive_agents.policies.onnx_file as onnx_file                 # an install without the onnx extra
    monkeypatch.setattr(onnx_file, "missing_packages", lambda names=(): ["onnxscript"])
    assert "needs the onnx extra" in _one_line_error(capsys, base + ["--format", "onnx"], 1)
    monkeypatch.undo()
    assert "is a directory" in _one_line_error(capsys, ["--checkpoint", str(ckpt), "--out", str(tmp_path)], 2)
    dropped = with_drop_top(ckpt, 2, tmp_path / "dropped")
    assert "drop_top=2" in _one_line_error(capsys, ["--checkpoint", str(dropped), "--out", str(out)], 1)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    _one_line_error(capsys, ["--checkpoint", str(ckpt), "--out", str(blocker / "out.pt")], 1)
    if Path("/proc/self").is_dir():                      # a folder nobody, root included, can write in
        assert "check the path" in _one_line_error(capsys, ["--checkpoint", str(ckpt), "--out", "/proc/p.pt"], 1)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "broken", "ckpt", "dropped"]


def test_a_damaged_exported_file_is_one_clear_error(tmp_path):
    path = tmp_path / "p.pt"
    export_policy(_tiny("heuristic"), path)
    with pytest.raises(ExportError, match="not an exported policy"):
        load_exported(tmp_path / "missing.pt")
    data = bytearray(path.read_bytes())
    (tmp_path / "cut.pt").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ExportError, match="not an exported policy"):
        load_exported(tmp_path / "cut.pt")
    (tmp_path / "other.zip").write_bytes(b"PK\x05\x06" + bytes(18))      # an empty zip
    with pytest.raises(ExportError, match=METADATA_FILE):
        load_exported(tmp_path / "other.zip")


def test_a_shipped_model_is_named_by_model_scene_and_boxes(tmp_path, capsys):
    """``--model NAME --scene S --boxes B`` exports ``ocdrive_agents/checkpoints/S-NAME-B`` (the
    same file as ``--checkpoint`` of that folder); either one is required, not both."""
    by_name, by_dir = tmp_path / "by-name.pt", tmp_path / "by-dir.pt"
    assert main(["--model", "sparse_concat", "--scene", "urban", "--boxes", "gt", "--out", str(by_name)]) == 0
    assert main(["--checkpoint", str(SHIPPED / SHIPPED_MODEL), "--out", str(by_dir)]) == 0
    assert load_exported(by_name)[1]["weights_sha256"] == load_exported(by_dir)[1]["weights_sha256"]
    capsys.readouterr()
    for flags in ([], ["--model", "sparse", "--checkpoint", str(SHIPPED / SHIPPED_MODEL)], ["--model", "nope"]):
        assert main(flags + ["--out", str(tmp_path / "x.pt")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
    assert not (tmp_path / "x.pt").exists()
