"""Issue 30 (items 2, 4, 5): an exported policy checks its inputs in its own graph, as the
package's policy does. The shipped sparse model (it reads the route command, through branches) is
exported by the command to both formats; the files are fed what the issue fed them: NaN boxes on
real rows (torchvision's RoIAlign used to crash the process: exit 139), images of another size or
dtype (they used to give finite logits) and route commands 4, 7 and 255 (clipped onto command 3)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch

from ocdrive_env.spec import MAX_BOXES

from ocdrive_agents.drivers import SHIPPED
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.policies.config import ModelError
from ocdrive_agents.policies.export import ExportError, check_inputs, load_exported, main

pytestmark = pytest.mark.usefixtures("one_thread")

CHECKPOINT = SHIPPED / "urban-sparse-gt"
FILES = {"torchscript": "s.pt", "exported-program": "s.pt2"}


@pytest.fixture(scope="module")
def policy():
    model, _ = load_checkpoint(CHECKPOINT)
    return model.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    """``{format: path}``: the shipped model exported by ``python -m ocdrive_agents.export_policy``."""
    root = tmp_path_factory.mktemp("policy-export-faults")
    out = {}
    for fmt, name in FILES.items():
        assert main(["--checkpoint", str(CHECKPOINT), "--format", fmt, "--out", str(root / name), "--quiet"]) == 0
        out[fmt] = root / name
    return out


def _good(policy) -> tuple[torch.Tensor, ...]:
    return check_inputs(policy, counts=(0, 3, 7, MAX_BOXES))


def _with(args, **changes) -> tuple[torch.Tensor, ...]:
    names = ("image", "boxes", "box_mask", "speed", "command")
    return tuple(changes.get(n, a) for n, a in zip(names, args))


# ------------------------------------------------------------------------------ 2: NaN boxes
NAN_BOXES = textwrap.dedent("""
    import io, sys, zipfile
    import torch, torchvision
    path, inputs = sys.argv[1], torch.load(sys.argv[2], weights_only=True)
    if any(n.endswith("/archive_format") for n in zipfile.ZipFile(path).namelist()):
        module = torch.export.load(io.BytesIO(open(path, "rb").read())).module()
    else:
        module = torch.jit.load(path)
    image, boxes, mask, speed, command = inputs
    with torch.no_grad():
        try:
            logits = module(image, torch.full((4, 32, 4), float("nan")), mask, speed, command)
        except Exception as exc:
            print("refused:", str(exc).strip().splitlines()[-1])
            raise SystemExit(3)
    print("took it:", logits.isfinite().all().item())
""")


@pytest.mark.parametrize("fmt", list(FILES))
def test_an_exported_policy_refuses_nan_boxes_instead_of_crashing(fmt, exported, policy, tmp_path):
    """In a fresh interpreter with torch and torchvision only (a crash must not take pytest down)."""
    inputs = tmp_path / "inputs.pt"
    torch.save(_good(policy), inputs)
    done = subprocess.run([sys.executable, "-I", "-c", NAN_BOXES, str(exported[fmt]), str(inputs)],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 3, (done.returncode, done.stdout, done.stderr[-2000:])
    assert "refused:" in done.stdout and "boxes must be finite where box_mask marks a real box" in done.stdout


def test_the_package_policy_refuses_nan_boxes_in_one_line(policy):
    image, boxes, mask, speed, command = _good(policy)
    nan = torch.full((4, MAX_BOXES, 4), float("nan"))
    with pytest.raises(ModelError, match="boxes must be finite where box_mask marks a real box") as info:
        with torch.no_grad():
            policy(image, nan, mask, speed, command)
    assert "\n" not in str(info.value) and "addmm" not in str(info.value)
    inf = boxes.clone()
    inf[1, 0, 2] = float("inf")                       # one real row of frame 1
    with pytest.raises(ModelError, match="boxes must be finite"):
        with torch.no_grad():
            policy(image, inf, mask, speed, command)
    padding = boxes.masked_fill(~mask.bool()[:, :, None], float("nan"))   # padding rows may hold anything
    with torch.no_grad():
        assert torch.equal(policy(image, padding, mask, speed, command).logits,
                           policy(image, boxes, mask, speed, command).logits)


# ------------------------------------------------------------------------------ 4: image shapes and dtypes
def _bad_images(image: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"192x320": torch.zeros(4, 192, 320, 3, dtype=torch.uint8),
            "48x80": torch.zeros(4, 48, 80, 3, dtype=torch.uint8),
            "float": image.float(),
            "chw": image.permute(0, 3, 1, 2).float().div(255).contiguous()}


@pytest.mark.parametrize("fmt", list(FILES))
def test_an_exported_policy_refuses_an_image_of_another_size_or_dtype(fmt, exported, policy):
    module, meta = load_exported(exported[fmt])
    assert meta["image_size"] == [96, 160] and meta["image_layout"] == "hwc"
    good = _good(policy)
    with torch.no_grad():
        assert torch.isfinite(module(*good)).all()
        for what, image in _bad_images(good[0]).items():
            with pytest.raises(Exception) as info:
                module(*_with(good, image=image))
            assert not isinstance(info.value, ExportError), what
            if fmt == "torchscript":
                assert "image must be uint8 [B, 96, 160, 3]" in str(info.value), what
        for what, change in {"boxes": good[1][:, :8], "box_mask": good[2][:, :8], "speed": good[3][:, 0],
                             "command": good[4].long()}.items():
            with pytest.raises(Exception, match=f"{what} must be" if fmt == "torchscript" else None):
                module(*_with(good, **{what: change}))
    assert meta["format_version"] == 3


# ------------------------------------------------------------------------------ 5: the route command's range
@pytest.mark.parametrize("value", [4, 7, 255])
def test_a_command_outside_0_to_3_is_refused_in_the_package_and_both_exports(value, exported, policy):
    good = _good(policy)
    bad = _with(good, command=torch.full((4, 1), value, dtype=torch.uint8))
    with torch.no_grad():
        with pytest.raises(ModelError, match=rf"command must hold route commands 0..3.*got \[{value}\]"):
            policy(*bad)
        for fmt, path in exported.items():
            module, _ = load_exported(path)
            with pytest.raises(Exception, match="command must hold route commands 0..3"):
                module(*bad)
        three = _with(good, command=torch.full((4, 1), 3, dtype=torch.uint8))
        module, _ = load_exported(exported["torchscript"])
        assert torch.allclose(module(*three), policy(*three).logits, rtol=0, atol=1e-5)   # 3 itself is a command


def test_float_commands_must_be_whole_route_commands(policy):
    good = _good(policy)
    with torch.no_grad():
        same = policy(*_with(good, command=good[4].float())).logits
        assert torch.equal(same, policy(*good).logits)
        for value in (1.5, float("nan"), -1.0):
            with pytest.raises(ModelError, match="command must hold route commands"):
                policy(*_with(good, command=torch.full((4, 1), value)))


def test_an_export_that_takes_what_the_policy_refuses_is_not_written(policy):
    """The export's own read-back check: a module without the checks (the traced network alone)
    is refused, naming what it took."""
    from ocdrive_agents.policies.export import check_refusals

    good = _good(policy)
    unchecked = lambda *args: torch.zeros(args[0].shape[0], 9)      # noqa: E731 - takes anything
    with pytest.raises(ExportError, match=r"takes inputs the policy refuses \(image twice the size.*command 255\)"):
        check_refusals(policy, unchecked, good)
