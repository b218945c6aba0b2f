"""What the selector selects (the expert's relevant object among its top boxes) and what removing
its choice changes, on a small collected dataset: the chance formula is the exact expected hit
rate, the size heuristic is the heuristic model's own rate, removing what a model does not use
changes nothing, a checkpoint executed with drop_top drives without its top boxes and is another
agent in the rollout records, and the command's errors are one line."""

import hashlib
import itertools

import h5py
import numpy as np
import pytest
import torch

from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.drivers import PolicyDriver, execution, top_boxes
from ocdrive_agents.evaluation import selection as sel
from ocdrive_agents.evaluation.protocol import Protocol
from ocdrive_agents.evaluation.rollout import run_evaluation
from ocdrive_agents.policies import ModelConfig, ModelError, build_model, load_checkpoint, save_checkpoint
from ocdrive_agents.policies.checkpoint import executed_copy, with_drop_top
from ocdrive_agents.training.objective import batch_tensors
from ocdrive_agents.training.train import TrainConfig, train
from ocdrive_env.errors import OCDriveError

pytestmark = pytest.mark.usefixtures("one_thread")

RELEVANCE = ("relevant_id", "gt_relevant", "noisy_relevant")


@pytest.fixture(scope="module")
def data(collect_urban):
    return collect_urban("sel", frames=480, seed=3, episode_s=20.0)


@pytest.fixture(scope="module")
def ds(data):
    with open_dataset(data) as d:
        yield d


@pytest.fixture(scope="module")
def sparse_run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("sel-run") / "sparse"
    train(TrainConfig(model="sparse", epochs=1, batch_size=64, seed=0), data, out, progress=False, echo=lambda *a: None)
    return out


@pytest.fixture(scope="module")
def heuristic():
    torch.manual_seed(0)
    return build_model("heuristic", image_size=(48, 80)).eval()


def _stream(ds, boxes="gt"):
    idx = np.arange(len(ds))
    mask = ds.get(idx, [f"{boxes}_box_mask"])[f"{boxes}_box_mask"].astype(bool)
    rel = ds.relevance(idx)
    return rel, rel[f"{boxes}_relevant"].astype(bool) & mask, mask


def test_chance_is_the_exact_hit_rate_of_k_boxes_drawn_at_random():
    n, r, k, brute = [], [], [], []
    for nn in range(1, 10):
        for rr in range(0, nn + 1):
            for kk in (1, 2, 5):
                draws = list(itertools.combinations(range(nn), min(kk, nn)))
                brute.append(np.mean([any(i < rr for i in d) for d in draws]))
                n.append(nn), r.append(rr), k.append(kk)
    n, r, k = np.array(n), np.array(r), np.array(k)
    got = np.concatenate([sel.chance_hits(n[k == kk], r[k == kk], kk) for kk in (1, 2, 5)])
    want = np.concatenate([np.array(brute)[k == kk] for kk in (1, 2, 5)])
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert sel.chance_hits(np.array([0]), np.array([0]), 5)[0] == 0.0
    with pytest.raises(OCDriveError, match="0 <= r <= n"):
        sel.chance_hits(np.array([3]), np.array([4]), 1)


def test_the_top_boxes_rank_by_weight_then_size_then_row():
    w = np.array([[0.2, 0.4, 0.4, 0.9], [0.5, 0.5, 0.5, 0.5]])
    mask = np.array([[1, 1, 1, 0], [1, 1, 1, 1]], bool)
    boxes = np.zeros((2, 4, 4))
    boxes[0, 2] = [0, 0, 4, 4]           # row 2 ties row 1 on weight and is larger
    boxes[1, 3] = [0, 0, 2, 2]           # row 3 is the largest of four equal weights
    assert top_boxes(w, mask, boxes, 1).tolist() == [[False, False, True, False], [False, False, False, True]]
    # padding (row 3 of frame 0) is never a top box, however heavy; ties of equal size go to the lower row
    assert top_boxes(w, mask, boxes, 2).tolist() == [[False, True, True, False], [True, False, False, True]]
    assert top_boxes(w, mask, boxes, 9).tolist() == mask.tolist()


def test_a_selector_that_puts_the_relevant_row_first_hits_every_frame(ds):
    _, rel, mask = _stream(ds)
    view = rel.any(axis=1)
    assert view.sum() > 20
    noise = np.random.default_rng(0).random(rel.shape)
    first = sel.hit_rates((rel + 0.5 * noise)[view], mask[view], rel[view], 1)
    assert first.all()
    # ranked last instead: top-1 hits only where every real box shows the relevant object
    last = sel.hit_rates((-1.0 * rel + 0.5 * noise)[view], mask[view], rel[view], 1)
    np.testing.assert_array_equal(last, (rel[view] == mask[view]).all(axis=1))


def test_the_size_heuristic_is_the_heuristic_models_own_hit_rate(ds, heuristic):
    doc = sel.relevance(heuristic, ds, "gt")
    rid, rel, mask = _stream(ds)
    assert doc["frames"] == len(ds)
    assert doc["frames_with_relevant"] == int((rid["relevant_id"] >= 0).sum())
    assert doc["frames_in_view"] == int(rel.any(axis=1).sum()) > 20
    assert doc["frames_in_view"] <= doc["frames_with_relevant"] <= doc["frames"]
    for k in (1, 5):
        assert doc[f"top{k}"] == doc[f"size_top{k}"], k         # the same boxes, the same resampled frames
        assert doc[f"chance_top{k}"] == doc[f"chance_top{k}_ci"]["mean"]
        for s in (doc[f"top{k}"], doc[f"size_top{k}"], doc[f"chance_top{k}_ci"]):
            assert 0.0 <= s["ci_low"] <= s["mean"] <= s["ci_high"] <= 1.0
    # top-5 holds top-1, and five random boxes hit at least as often as one
    assert doc["size_top5"]["mean"] >= doc["size_top1"]["mean"] and doc["chance_top5"] >= doc["chance_top1"]
    n, r = mask[rel.any(axis=1)].sum(axis=1), rel[rel.any(axis=1)].sum(axis=1)
    assert doc["chance_top1"] == pytest.approx(np.mean(r / n))


def test_relevance_of_a_trained_model_on_a_sample_of_noisy_boxes(ds, sparse_run):
    model, _ = load_checkpoint(sparse_run)
    doc = sel.relevance(model, ds, "noisy", frames=300, seed=4, batch=64)
    assert doc["frames"] == 300 and doc["boxes"] == "noisy"
    assert doc == sel.relevance(model, ds, "noisy", frames=300, seed=4, batch=300)     # batching changes nothing
    looked = sel.sample_frames(len(ds), 300, 4)
    rel = ds.relevance(looked)
    mask = ds.get(looked, ["noisy_box_mask"])["noisy_box_mask"].astype(bool)
    assert doc["frames_in_view"] == int((rel["noisy_relevant"].astype(bool) & mask).any(axis=1).sum())
    with pytest.raises(ValueError, match="takes an object model"):
        sel.relevance(build_model("baseline", image_size=(48, 80)), ds)


def test_removing_a_box_the_heuristic_does_not_keep_never_changes_its_action(ds, heuristic):
    idx = np.flatnonzero(ds.column("gt_box_mask").sum(axis=1) > heuristic.config.k)
    assert len(idx) > 20
    for _, b in sel.model_batches(heuristic, ds, idx, "gt", batch=128):
        out = heuristic(b.image, b.boxes, b.mask, speed=b.speed)
        unused = b.mask.numpy() & ~out.kept.numpy()
        assert unused.any(axis=1).all()
        assert not sel.action_changes(heuristic, b, unused).any()
        again = heuristic(b.image, b.boxes, torch.from_numpy(b.mask.numpy() & ~unused), speed=b.speed)
        torch.testing.assert_close(again.logits, out.logits)
        # removing all it keeps leaves it the next k largest: another input
        kept = out.kept.numpy()
        other = heuristic(b.image, b.boxes, torch.from_numpy(b.mask.numpy() & ~kept), speed=b.speed)
        assert not torch.allclose(other.features, out.features)


def test_counterfactual_counts_frames_and_pairs_top_with_random(ds, sparse_run, heuristic):
    model, _ = load_checkpoint(sparse_run)
    doc = sel.counterfactual(model, ds, "gt", seed=2, batch=64)
    n = ds.column("gt_box_mask").sum(axis=1)
    assert doc["frames_looked"] == len(ds) and doc["k"] == model.config.k == 5
    assert doc["frames"] == int((n >= 2).sum()) and doc["frames_over_k"] == int((n > 5).sum())
    for tag in ("1", "k"):
        top, rand = doc[f"top{tag}"], doc[f"random{tag}"]
        assert doc[f"difference{tag}"]["mean"] == pytest.approx(top["mean"] - rand["mean"])
        for s in (top, rand):
            assert 0.0 <= s["ci_low"] <= s["mean"] <= s["ci_high"] <= 1.0
    assert doc == sel.counterfactual(model, ds, "gt", seed=2, batch=500)   # the random boxes do not depend on batching
    # without its k largest boxes the heuristic reads the next k: its action does change on some frames
    h = sel.counterfactual(heuristic, ds, "gt")
    assert h["topk"]["mean"] > 0.0
    text = sel.format_counterfactual(doc)
    assert f"| 1 box | {doc['frames']} |" in text


def _obs(ds, i):
    f = ds[i]
    return {"image": f["image"], "boxes": f["gt_boxes"].astype(np.float32), "box_mask": f["gt_box_mask"],
            "speed": np.array([f["speed"]], np.float32), "command": np.array(f["command"])}


def test_a_drop_top_copy_drives_without_its_top_boxes(ds, sparse_run, tmp_path):
    copy = with_drop_top(sparse_run, 2, tmp_path / "drop2")
    sha = [hashlib.sha256((p / "model.safetensors").read_bytes()).hexdigest() for p in (sparse_run, copy)]
    assert sha[0] == sha[1] and (copy / "train.json").is_file()
    plain, _ = load_checkpoint(sparse_run)
    dropped, extra = load_checkpoint(copy)
    assert dropped.config == plain.config.replace(drop_top=2) and extra["dropped_top"] == 2
    driver = PolicyDriver(dropped)
    assert execution(driver) == {"drop_top": 2} and execution(PolicyDriver(plain)) is None
    rows = np.flatnonzero(ds.column("gt_box_mask").sum(axis=1) >= 4)[:10]
    for i in rows:
        obs = _obs(ds, int(i))
        b = batch_tensors(ds.get([int(i)], ["image", "gt_boxes", "gt_box_mask", "speed", "label"]), "gt")
        with torch.no_grad():
            first = plain(b.image, b.boxes, b.mask, speed=b.speed)
            top = top_boxes(first.weights.numpy(), b.mask.numpy(), b.boxes.numpy(), 2)
            rest = plain(b.image, b.boxes, torch.from_numpy(b.mask.numpy() & ~top), speed=b.speed)
        action = driver.act(obs, None)
        assert (driver.last.weights.numpy()[top] == 0).all()                   # the two top boxes are gone
        assert (driver.last.weights.numpy()[b.mask.numpy() & ~top] > 0).all()  # the rest are there
        assert action == int(rest.logits[0].argmax())


def test_drop_top_rollouts_are_another_agent(sparse_run, tmp_path):
    p = Protocol(rollouts=1, minutes=0.05)
    loc = [("urban", "urban/test-0")]
    out = tmp_path / "eval"
    first = run_evaluation("sparse", loc, "gt", p, out, checkpoint=sparse_run, workers=1, progress=False)
    stamp = [f.stat().st_mtime_ns for f in (out / "rollouts").glob("*.json")]
    # drop_top=0 is the model as trained: the same agent, its rollout reused
    same = run_evaluation("sparse", loc, "gt", p, out, checkpoint=with_drop_top(sparse_run, 0, tmp_path / "d0"),
                          workers=1, progress=False)
    assert same["agents"] == first["agents"]
    assert [f.stat().st_mtime_ns for f in (out / "rollouts").glob("*.json")] == stamp
    with pytest.raises(OCDriveError, match="of the argmax execution, not the argmax execution without its top 3 boxes"):
        run_evaluation("sparse", loc, "gt", p, out, checkpoint=with_drop_top(sparse_run, 3, tmp_path / "d3"),
                       workers=1, progress=False)
    other = run_evaluation("sparse", loc, "gt", p, tmp_path / "eval3", checkpoint=tmp_path / "d3", workers=1,
                           progress=False)
    assert other["agents"]["urban"]["execution"] == {"drop_top": 3}
    assert other["agents"]["urban"]["checkpoint_sha256"] == first["agents"]["urban"]["checkpoint_sha256"]


def test_drop_top_is_checked_and_is_execution_only(sparse_run, tmp_path):
    with pytest.raises(ModelError, match="takes an object model"):
        ModelConfig(name="baseline", drop_top=1)
    with pytest.raises(ModelError, match=r"drop_top=-1 must be a whole number in \[0, 32\]"):
        ModelConfig(name="sparse", drop_top=-1)
    with pytest.raises(ModelError, match="not k; train another model"):
        executed_copy(sparse_run, tmp_path / "x", k=3)
    # an out that holds another copy is replaced, the same copy is kept
    a = with_drop_top(sparse_run, 1, tmp_path / "c")
    stamp = (a / "config.json").stat().st_mtime_ns
    assert with_drop_top(sparse_run, 1, tmp_path / "c").joinpath("config.json").stat().st_mtime_ns == stamp
    assert load_checkpoint(with_drop_top(sparse_run, 4, tmp_path / "c"))[0].config.drop_top == 4


def test_the_command_prints_both_tables_and_its_errors_are_one_line(data, sparse_run, tmp_path, capsys):
    out = tmp_path / "sel.json"
    assert sel.main(["--checkpoint", str(sparse_run), "--data", str(data), "--frames", "200", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "What sparse selects (gt boxes): 200 frames" in text and "| top-5 |" in text and "| 1 box |" in text
    assert out.is_file()

    old = tmp_path / "old"
    old.mkdir()
    for f in data.iterdir():
        (old / f.name).write_bytes(f.read_bytes())
    for shard in old.glob("*.h5"):
        with h5py.File(shard, "a") as h:
            for name in RELEVANCE:
                del h["frames"][name]
    baseline = save_checkpoint(tmp_path / "baseline", build_model("baseline", image_size=(48, 80)))
    cases = [(["--checkpoint", str(sparse_run), "--data", str(old)], "was collected before", 1),
             (["--checkpoint", str(baseline), "--data", str(data)], "'baseline' has no boxes to select", 1),
             (["--checkpoint", str(tmp_path / "none"), "--data", str(data)], "is not a directory", 1),
             (["--checkpoint", str(sparse_run), "--data", str(data), "--frames", "0"], "--frames", 2)]
    for argv, words, code in cases:
        assert sel.main(argv) == code, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (argv, err)
