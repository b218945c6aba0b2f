"""The policy family: shapes, masking, top-k, gradients, checkpoints, a tiny overfit."""

from __future__ import annotations

import hashlib
import json
import sys

import pytest
import torch
import torch.nn.functional as F
from torchvision.ops import roi_align

from ocdrive_agents.policies import (HEADS, MODEL_NAMES, OBJECT_MODELS, SELECTOR_MODELS, TOPK_MODELS, CheckpointError,
                                    ModelConfig, ModelError, OCDrivePolicy, benchmark, build_model, fast_roi_align,
                                    load_checkpoint, masked_softmax, save_checkpoint, synthetic_batch)
from ocdrive_agents.policies.heads import ObjectHead, SelectorHead
from ocdrive_agents.policies.ops import top_k_mask
from ocdrive_env.errors import OCDriveError

H, W = 96, 160


pytestmark = pytest.mark.usefixtures("one_thread")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _model(name: str, seed: int = 0, **kw) -> OCDrivePolicy:
    torch.manual_seed(seed)
    return build_model(name, **kw).eval()


def _object_part(model: OCDrivePolicy, features: torch.Tensor) -> torch.Tensor:
    """The object representation (everything before G) of the final layer's input."""
    C = model.backbone.out_channels
    return features[:, : model.feature_size - C - int(model.config.use_speed)]


def _box_feats(model: OCDrivePolicy, image, boxes, mask) -> torch.Tensor:
    """f_i recomputed outside the head: [B, K, D], zeros on padding."""
    x = model.normalize_image(image)
    return model.head.box_features(model.backbone(x), boxes, mask.bool(), x.shape[2:])


def _boxes(rows: list[list[float]], K: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """One frame's boxes (xyxy pixels), padded to K rows: ([1, K, 4], [1, K])."""
    boxes = torch.zeros(1, K, 4)
    mask = torch.zeros(1, K, dtype=torch.uint8)
    for i, b in enumerate(rows):
        boxes[0, i] = torch.tensor(b)
        mask[0, i] = 1
    return boxes, mask


# --------------------------------------------------------------------------------------------
# shapes


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_output_shapes_for_0_1_and_many_boxes(name):
    model = _model(name)
    k = model.config.k
    for counts in ([0, 0, 0], [1, 0, 2], [32, 17, 5]):
        d = synthetic_batch(3, n_boxes=counts, generator=_gen())
        out = model(d["image"], d["boxes"], d["box_mask"])
        assert out.logits.shape == (3, 9)
        assert out.offline_logits is None
        assert out.features.shape == (3, model.feature_size)
        assert torch.isfinite(out.logits).all() and torch.isfinite(out.features).all()
        if name in OBJECT_MODELS:
            n = torch.tensor(counts, dtype=torch.float32)
            assert out.weights.shape == (3, 32)
            assert torch.allclose(out.weights.sum(1), (n > 0).float(), atol=1e-5)
            assert (out.weights[d["box_mask"] == 0] == 0).all()
            if name == "dense":
                assert out.kept is None
            else:
                assert out.kept.shape == (3, 32) and out.kept.dtype == torch.bool
                assert out.kept.sum(1).tolist() == [min(c, k) for c in counts]
                assert not out.kept[d["box_mask"] == 0].any()
            # a frame without boxes has a zero object representation
            obj = _object_part(model, out.features)
            for b, c in enumerate(counts):
                assert (obj[b] == 0).all() == (c == 0)
        else:
            assert out.weights is None and out.kept is None
        if name == "pixel_attention":
            assert out.attention.shape == (3, H // 8, W // 8)
            assert torch.allclose(out.attention.sum((1, 2)), torch.ones(3), atol=1e-5)
        else:
            assert out.attention is None
    C, D = model.backbone.out_channels, model.config.feature_dim
    assert model.feature_size == {"baseline": C, "pixel_attention": 2 * C, "sparse_concat": k * D + C}.get(name, D + C)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_all_empty_batch_trains_without_nan(name):
    model = _model(name).train()
    d = synthetic_batch(2, n_boxes=[0, 0], generator=_gen())
    out = model(d["image"], d["boxes"], d["box_mask"])
    F.cross_entropy(out.logits, torch.tensor([1, 2])).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # no boxes at all (K = 0, or boxes=None) is the same thing
    zero = model(d["image"], torch.zeros(2, 0, 4), torch.zeros(2, 0, dtype=torch.bool))
    none = model(d["image"])
    assert torch.allclose(zero.logits, out.logits, atol=1e-6) and torch.allclose(none.logits, out.logits, atol=1e-6)


def test_offline_head_and_speed_input():
    model = _model("sparse", offline_bins=30, use_speed=True)
    d = synthetic_batch(4, generator=_gen())
    out = model(d["image"], d["boxes"], d["box_mask"], d["speed"])
    assert out.offline_logits.shape == (4, 900)
    assert model.feature_size == model.config.feature_dim + model.backbone.out_channels + 1
    assert torch.allclose(out.features[:, -1], d["speed"][:, 0] / 10.0)
    with pytest.raises(ModelError, match="use_speed"):
        model(d["image"], d["boxes"], d["box_mask"])


def test_image_layouts_agree():
    """uint8 channels-last (the env), float [0, 1] channels-first (SB3), float 0..255 channels-last."""
    model = _model("pixel_attention")
    d = synthetic_batch(2, generator=_gen())
    ref = model(d["image"]).logits
    chw = d["image"].permute(0, 3, 1, 2).float() / 255.0
    assert torch.allclose(model(chw).logits, ref, atol=1e-5)
    assert torch.allclose(model(d["image"].float()).logits, ref, atol=1e-5)
    assert torch.allclose(model(d["image"].permute(0, 3, 1, 2).contiguous()).logits, ref, atol=1e-5)
    before = chw.clone()
    model(chw)
    assert torch.equal(chw, before), "the caller's image tensor must not be modified"
    with pytest.raises(ModelError, match="3 colour channels"):
        model(torch.zeros(1, 96, 160, 4, dtype=torch.uint8))


def test_one_head_class_per_model_and_the_checkpoint_key_names():
    """The head classes follow the model groups of ocdrive_agents.names; a head's layers are the
    policy's own submodules, under the names every saved checkpoint uses."""
    assert tuple(HEADS) == MODEL_NAMES
    for name, cls in HEADS.items():
        assert cls.name == name
        assert issubclass(cls, ObjectHead) == (name in OBJECT_MODELS)
        assert issubclass(cls, SelectorHead) == (name in SELECTOR_MODELS)
    head_keys = {"baseline": set(), "pixel_attention": {"attention.weight", "attention.bias"}}
    for name in MODEL_NAMES:
        model = _model(name, offline_bins=2)
        own = {k for k in model.state_dict() if not k.startswith("backbone.")}
        expect = head_keys.get(name, {"roi_proj.weight", "roi_proj.bias"} | (
            {"selector.weight", "selector.bias"} if name in SELECTOR_MODELS else set()))
        assert own == expect | {"action_head.weight", "action_head.bias", "offline_head.weight", "offline_head.bias"}
        assert [k for k, _ in model.named_parameters()] == list(model.state_dict())
        assert (name in TOPK_MODELS) == (model(*_frame_with_boxes(3)).kept is not None)


# --------------------------------------------------------------------------------------------
# selection


def test_masked_softmax_zero_on_padding_and_empty_rows():
    scores = torch.tensor([[1.0, 2.0, 50.0], [3.0, -4.0, 0.0]], requires_grad=True)
    mask = torch.tensor([[True, True, False], [False, False, False]])
    w = masked_softmax(scores, mask)
    assert torch.allclose(w[0], torch.tensor([1 / (1 + torch.e), torch.e / (1 + torch.e), 0.0]))
    assert (w[1] == 0).all()
    (w * torch.randn(2, 3)).sum().backward()
    assert torch.isfinite(scores.grad).all() and (scores.grad[~mask] == 0).all()


@pytest.mark.parametrize("name", OBJECT_MODELS)
def test_padded_boxes_have_no_effect(name):
    model = _model(name)
    d = synthetic_batch(3, n_boxes=[4, 0, 11], generator=_gen(1))
    ref = model(d["image"], d["boxes"], d["box_mask"])
    boxes = d["boxes"].clone()
    pad = d["box_mask"] == 0
    boxes[pad] = torch.rand(int(pad.sum()), 4) * 100 + torch.tensor([0.0, 0.0, 40.0, 40.0])
    out = model(d["image"], boxes, d["box_mask"])
    assert torch.equal(out.logits, ref.logits)
    assert torch.equal(out.weights, ref.weights)


def _frame_with_boxes(n: int, seed: int = 3):
    d = synthetic_batch(1, n_boxes=[n], generator=_gen(seed))
    return d["image"], d["boxes"], d["box_mask"]


def test_sparse_depends_only_on_the_top_k_boxes():
    image, boxes, mask = _frame_with_boxes(12)
    # the strict version: renormalised over the kept boxes, nothing else enters
    for renorm in (True, False):
        model = _model("sparse", topk_renormalize=renorm)
        ref = model(image, boxes, mask)
        assert int(ref.kept.sum()) == 5
        dropped = torch.nonzero(mask[0].bool() & ~ref.kept[0])[:, 0]
        moved = boxes.clone()
        moved[0, dropped[0]] += torch.tensor([1.0, 1.0, 2.0, 1.5])  # a small move: it stays dropped
        out = model(image, moved, mask)
        assert torch.equal(out.kept, ref.kept)
        assert not torch.allclose(out.weights[0, dropped[0]], ref.weights[0, dropped[0]], atol=1e-7)
        if renorm:
            assert torch.allclose(out.logits, ref.logits, atol=1e-6)
        else:
            # Algorithm 1: the kept features are scaled by a softmax over all boxes, so a dropped
            # box only rescales the object representation (through the softmax's normaliser)
            a, b = _object_part(model, ref.features)[0], _object_part(model, out.features)[0]
            assert torch.allclose(F.cosine_similarity(a, b, dim=0), torch.tensor(1.0), atol=1e-5)
            # ... and the representation is exactly sum over kept of w_i f_i
            f = _box_feats(model, image, boxes, mask)[0]
            expect = (ref.weights[0, :, None] * ref.kept[0, :, None] * f).sum(0)
            assert torch.allclose(a, expect, atol=1e-5)
    # dense, by contrast, sees every box's features
    dense = _model("dense")
    assert not torch.allclose(dense(image, moved, mask).logits, dense(image, boxes, mask).logits, atol=1e-6)


def test_sparse_concat_orders_by_weight_and_pads():
    model = _model("sparse_concat")
    k, D = model.config.k, model.config.feature_dim
    for n in (9, 3):
        image, boxes, mask = _frame_with_boxes(n, seed=5)
        out = model(image, boxes, mask)
        slots = _object_part(model, out.features).view(k, D)
        w = out.weights[0]
        order = torch.argsort(w.masked_fill(mask[0] == 0, -1.0), descending=True)[: min(n, k)]
        assert (w[order][:-1] >= w[order][1:]).all()
        assert set(order.tolist()) == set(torch.nonzero(out.kept[0])[:, 0].tolist())
        f = _box_feats(model, image, boxes, mask)[0]
        expect = w[order, None] * f[order]
        assert torch.allclose(slots[: len(order)], expect, atol=1e-5)
        assert (slots[len(order):] == 0).all()


def test_heuristic_keeps_the_largest_boxes():
    model = _model("heuristic")
    image = synthetic_batch(1, generator=_gen())["image"]
    sizes = [10, 30, 5, 25, 40, 8, 20, 35]  # squares; the 5 largest are rows 4, 7, 1, 3, 6
    boxes, mask = _boxes([[2 + 3 * i, 2, 2 + 3 * i + s, 2 + s] for i, s in enumerate(sizes)])
    out = model(image, boxes, mask)
    assert sorted(torch.nonzero(out.kept[0])[:, 0].tolist()) == [1, 3, 4, 6, 7]
    assert torch.allclose(out.weights[0][out.kept[0]], torch.full((5,), 0.2))
    # fewer than k boxes: all kept, equal weights
    boxes, mask = _boxes([[0, 0, 10, 10], [20, 20, 60, 50], [70, 10, 80, 90]])
    out = model(image, boxes, mask)
    assert out.kept[0, :3].all() and not out.kept[0, 3:].any()
    assert torch.allclose(out.weights[0, :3], torch.full((3,), 1 / 3))
    # equal areas (boxes on the pixel grid tie): the lower rows, in every batch position and export
    boxes, mask = _boxes([[2 + 12 * i, 2, 12 + 12 * i, 12] for i in range(8)])
    out = model(image, boxes, mask)
    assert torch.nonzero(out.kept[0])[:, 0].tolist() == [0, 1, 2, 3, 4]


def test_top_k_breaks_ties_by_the_lower_index():
    g = _gen()
    ranking = torch.randint(0, 4, (64, 32), generator=g).float()        # many ties
    ranking[:, 7] = float("inf")
    mask = torch.rand(64, 32, generator=g) > 0.3
    order, valid, kept = top_k_mask(ranking, mask, 6)
    for b in range(64):
        want = sorted(range(32), key=lambda i: (-(ranking[b, i] if mask[b, i] else float("-inf")), i))[:6]
        assert order[b].tolist() == want and valid[b].tolist() == mask[b, want].tolist()
        assert kept[b].tolist() == [i in want and bool(mask[b, i]) for i in range(32)]
    distinct = torch.randn(64, 32, generator=g)                         # no ties: torch.topk's choice
    assert torch.equal(top_k_mask(distinct, mask, 6)[0],
                       torch.topk(distinct.masked_fill(~mask, float("-inf")), 6, dim=1).indices)


# --------------------------------------------------------------------------------------------
# gradients and RoIAlign


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_gradients_reach_backbone_and_selector(name):
    model = _model(name).train()
    d = synthetic_batch(4, n_boxes=[6, 9, 2, 7], generator=_gen(2))
    out = model(d["image"], d["boxes"], d["box_mask"])
    F.cross_entropy(out.logits, d["action"][:4]).backward()
    first_conv = model.backbone.net[0].weight
    assert first_conv.grad is not None and first_conv.grad.abs().sum() > 0
    if name in OBJECT_MODELS:
        assert model.roi_proj.weight.grad.abs().sum() > 0
    if name in SELECTOR_MODELS:
        assert model.selector.weight.grad.abs().sum() > 0
    if name == "pixel_attention":
        assert model.attention.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("sampling_ratio", [1, 2])
def test_fast_roi_align_matches_torchvision(sampling_ratio):
    g = _gen(7)
    fmap = torch.randn(3, 8, 12, 20, generator=g).contiguous(memory_format=torch.channels_last)
    fmap.requires_grad_(True)
    rois = torch.tensor([[0, 0, 0, 160, 96], [0, 10.5, 3.2, 30.1, 40.7], [1, 150, 90, 160, 96],
                         [2, 40, 40, 40, 40], [2, -20, -10, 5, 8], [1, 3, 60, 100, 200], [0, 155, 2, 170, 12]])
    ref = roi_align(fmap, rois, output_size=4, spatial_scale=1 / 8, sampling_ratio=sampling_ratio, aligned=True)
    out = fast_roi_align(fmap, rois, 4, 1 / 8, sampling_ratio)
    assert out.shape == ref.shape == (7, 8, 4, 4)
    assert torch.allclose(out, ref, atol=1e-5)
    grad = torch.randn(ref.shape, generator=g)
    (g_ref,) = torch.autograd.grad((ref * grad).sum(), fmap)
    (g_out,) = torch.autograd.grad((out * grad).sum(), fmap)
    assert torch.allclose(g_out, g_ref, atol=1e-5)
    empty = fast_roi_align(fmap, torch.zeros(0, 5), 4, 1 / 8, sampling_ratio)
    assert empty.shape == (0, 8, 4, 4)


# --------------------------------------------------------------------------------------------
# configs and checkpoints


def test_config_round_trip_and_validation():
    cfg = ModelConfig(name="sparse_concat", k=3, channels=[8, 16, 24], offline_bins=30)
    again = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and again.channels == (8, 16, 24)
    with pytest.raises(ModelError, match="unknown ModelConfig field.*'kk'"):
        ModelConfig.from_dict({"name": "sparse", "kk": 3})
    with pytest.raises(ModelError, match="k=0"):
        ModelConfig(name="sparse", k=0)
    with pytest.raises(ModelError, match="unknown model 'sparse_object'.*baseline, pixel_attention"):
        build_model("sparse_object")
    with pytest.raises(OCDriveError):
        build_model("sparse", kk=3)
    with pytest.raises(ModelError, match="timm backbones only"):
        ModelConfig(name="sparse", backbone_weights="w.safetensors")


def test_timm_backbone_without_timm_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "timm", None)  # as if not installed
    with pytest.raises(ModelError, match="needs the timm package"):
        build_model("sparse", backbone="timm:resnet18")


class _FakeFeatureInfo:
    def reduction(self):
        return [2, 4, 8, 16, 32]

    def channels(self):
        return [8, 12, 16, 24, 32]


class _FakeTimmNet(torch.nn.Module):
    """Stands in for ``timm.create_model(..., features_only=True)``: one map per level."""

    def __init__(self, out_indices):
        super().__init__()
        self.feature_info = _FakeFeatureInfo()
        self.out_indices = out_indices
        self.convs = torch.nn.ModuleList(torch.nn.Conv2d(3, c, 1) for c in self.feature_info.channels())
        self.pretrained_cfg = {"mean": (0.4, 0.5, 0.6), "std": (0.2, 0.25, 0.3)}

    def forward(self, x):
        return [self.convs[i](F.avg_pool2d(x, r)) for i, r in enumerate(self.feature_info.reduction())
                if i in self.out_indices]


def test_timm_backbone_picks_a_stride_16_level_and_loads_only_local_files(monkeypatch, tmp_path):
    calls = []

    def create_model(name, features_only, pretrained, out_indices=(0, 1, 2, 3, 4), **kw):
        calls.append({"name": name, "pretrained": pretrained, "out_indices": out_indices, **kw})
        return _FakeTimmNet(out_indices)

    fake = type(sys)("timm")
    fake.create_model, fake.is_model = create_model, lambda name: name == "dla34"
    monkeypatch.setitem(sys.modules, "timm", fake)
    model = build_model("sparse", backbone="timm:dla34")
    assert model.stride == 16 and model.backbone.out_channels == 24
    assert all(c["pretrained"] is False for c in calls) and calls[-1]["out_indices"] == (3,)
    d = synthetic_batch(2, n_boxes=[3, 0], generator=_gen())
    assert model(d["image"], d["boxes"], d["box_mask"]).logits.shape == (2, 9)
    with pytest.raises(ModelError, match="not a file"):
        build_model("sparse", backbone="timm:dla34", backbone_weights=str(tmp_path / "missing.safetensors"))
    weights = tmp_path / "dla34.safetensors"
    weights.write_bytes(b"stand-in")
    calls.clear()
    build_model("sparse", backbone="timm:dla34", backbone_weights=str(weights))
    assert calls[0]["pretrained"] is False  # the probe
    assert calls[1]["pretrained"] and calls[1]["pretrained_cfg_overlay"] == {"file": str(weights)}
    with pytest.raises(ModelError, match="no model 'resnet9000'"):
        build_model("sparse", backbone="timm:resnet9000")


def test_save_load_round_trip(tmp_path):
    d = synthetic_batch(3, n_boxes=[0, 4, 20], generator=_gen())
    for name in MODEL_NAMES:
        model = _model(name, seed=11, offline_bins=4)
        save_checkpoint(tmp_path / name, model, extra={"epoch": 2, "val_loss": 1.25})
        loaded, meta = load_checkpoint(tmp_path / name)
        assert meta == {"epoch": 2, "val_loss": 1.25}
        assert loaded.config == model.config and not loaded.training
        a, b = model(d["image"], d["boxes"], d["box_mask"]), loaded(d["image"], d["boxes"], d["box_mask"])
        assert torch.equal(a.logits, b.logits) and torch.equal(a.offline_logits, b.offline_logits)
    assert sorted(p.name for p in (tmp_path / "sparse").iterdir()) == ["config.json", "model.safetensors"]
    recorded = json.loads((tmp_path / "sparse" / "config.json").read_text())["weights_sha256"]
    assert recorded == hashlib.sha256((tmp_path / "sparse" / "model.safetensors").read_bytes()).hexdigest()


def _one_line_error(fn, match: str) -> str:
    with pytest.raises(CheckpointError, match=match) as info:
        fn()
    assert "\n" not in str(info.value)
    return str(info.value)


def test_bad_checkpoints_raise_one_clear_line(tmp_path):
    _one_line_error(lambda: load_checkpoint(tmp_path / "nope"), "not a directory")
    (tmp_path / "empty").mkdir()
    _one_line_error(lambda: load_checkpoint(tmp_path / "empty"), "has no config.json")

    save_checkpoint(tmp_path / "dense", _model("dense"))
    # weights of another model under this config
    save_checkpoint(tmp_path / "other", _model("pixel_attention"))
    (tmp_path / "other" / "model.safetensors").write_bytes((tmp_path / "dense" / "model.safetensors").read_bytes())
    msg = _one_line_error(lambda: load_checkpoint(tmp_path / "other"), "do not fit model 'pixel_attention'")
    assert "saved from model 'dense'" in msg and "missing" in msg and "unexpected" in msg
    # another size of the same model
    save_checkpoint(tmp_path / "wide", _model("dense", feature_dim=32))
    (tmp_path / "wide" / "model.safetensors").write_bytes((tmp_path / "dense" / "model.safetensors").read_bytes())
    _one_line_error(lambda: load_checkpoint(tmp_path / "wide"), "another shape")
    # corrupt and truncated weights
    save_checkpoint(tmp_path / "bad", _model("sparse"))
    blob = (tmp_path / "bad" / "model.safetensors").read_bytes()
    (tmp_path / "bad" / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    _one_line_error(lambda: load_checkpoint(tmp_path / "bad"), "corrupt or not a safetensors file")
    (tmp_path / "bad" / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    _one_line_error(lambda: load_checkpoint(tmp_path / "bad"), "corrupt or not a safetensors file")
    (tmp_path / "bad" / "model.safetensors").unlink()
    _one_line_error(lambda: load_checkpoint(tmp_path / "bad"), "has no model.safetensors")
    # configs: unknown model, bad JSON
    cfg_path = tmp_path / "dense" / "config.json"
    doc = json.loads(cfg_path.read_text())
    doc["config"]["name"] = "transformer"
    cfg_path.write_text(json.dumps(doc))
    _one_line_error(lambda: load_checkpoint(tmp_path / "dense"), "unknown model 'transformer'")
    cfg_path.write_text("{not json")
    _one_line_error(lambda: load_checkpoint(tmp_path / "dense"), "not valid JSON")


# --------------------------------------------------------------------------------------------
# learning


PALETTE = torch.tensor([[230, 25, 25], [25, 230, 25], [25, 25, 230], [230, 230, 25], [230, 25, 230],
                        [25, 230, 230], [250, 140, 0], [140, 0, 250], [250, 250, 250]], dtype=torch.uint8)


def _learnable_batch(n: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    """Grey noisy frames; each has one coloured car whose colour is the label, and 0..3 grey
    distractor boxes. Every model can read the colour (the baseline through G)."""
    g = _gen(seed)
    image = torch.randint(70, 110, (n, H, W, 3), dtype=torch.uint8, generator=g)
    labels = torch.randint(0, 9, (n,), generator=g)
    boxes = torch.zeros(n, 8, 4)
    mask = torch.zeros(n, 8, dtype=torch.uint8)
    for i in range(n):
        n_boxes = 1 + int(torch.randint(0, 4, (1,), generator=g))
        for j in range(n_boxes):
            bw, bh = (int(v) for v in torch.randint(16, 40, (2,), generator=g))
            x, y = int(torch.randint(0, W - bw, (1,), generator=g)), int(torch.randint(0, H - bh, (1,), generator=g))
            image[i, y:y + bh, x:x + bw] = PALETTE[labels[i]] if j == 0 else torch.randint(
                60, 120, (1, 1, 3), dtype=torch.uint8, generator=g)
            boxes[i, j] = torch.tensor([x, y, x + bw, y + bh], dtype=torch.float32)
            mask[i, j] = 1
    return {"image": image, "boxes": boxes, "box_mask": mask, "action": labels}


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_tiny_overfit_lowers_the_loss(name):
    data = _learnable_batch()
    model = _model(name).train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3, weight_decay=1e-4)
    losses = []
    for _ in range(30):
        out = model(data["image"], data["boxes"], data["box_mask"])
        loss = F.cross_entropy(out.logits, data["action"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] > 1.8  # about ln 9 = 2.2 at the start
    assert min(losses[-5:]) < 0.35 * losses[0], losses


def test_benchmark_reports_rates():
    res = benchmark(["sparse", "baseline"], batch=8, steps=1, warmup=0)
    assert set(res) == {"sparse", "baseline"}
    for r in res.values():
        assert r["train_fps"] > 0 and r["forward_fps"] > r["train_fps"] * 0.5 and r["params"] > 0


def test_the_same_weights_give_the_same_checkpoint_bytes_in_any_process(tmp_path):
    """Rollout records name a checkpoint by the SHA-256 of its weights file, so saving the same
    weights must give the same bytes in every process (safetensors' metadata order is not fixed
    across processes; hash randomisation differs per process, hence subprocesses)."""
    import hashlib
    import subprocess
    import sys

    script = ("import sys, torch\nfrom ocdrive_agents.policies import build_model, save_checkpoint\n"
              "torch.manual_seed(0)\nsave_checkpoint(sys.argv[1], build_model('sparse'), extra={'a': 1})\n")
    import os

    seeds = ("0", "1", "2", "3")             # four hash randomisations for certain, run side by side
    procs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path / f"c{k}")],
                              env={**os.environ, "PYTHONHASHSEED": k, "OMP_NUM_THREADS": "1"}) for k in seeds]
    assert [p.wait(timeout=120) for p in procs] == [0] * len(seeds)
    digests = {hashlib.sha256((tmp_path / f"c{k}" / "model.safetensors").read_bytes()).hexdigest() for k in seeds}
    assert len(digests) == 1
