"""The expert's relevant object (ocdrive_env.expert: ExpertState.relevant) and where the env
shows it: info["relevant_id"], info["relevant_box"] and OCDriveEnv.relevant_rows."""

import numpy as np
import pytest

from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.expert.relevance import relevance_info, rows_showing
from ocdrive_env.sensors import DetectorConfig, NoisyDetector
from ocdrive_env.spec import MAX_BOXES
from ocdrive_env.world.signal_heads import HEAD_ID_BASE, head_table

SIZE = (48, 80)


def _drive(scene, seed, frames, **kw):
    """Drive an env with the expert's own commands; per frame a dict: ``info``, ``ids`` (the
    expert's relevant object), ``rows`` (env.relevant_rows(ids)), ``gt_ids`` (the GT rows' ids),
    ``noisy`` (the noisy stream), ``ego`` (x, y, heading), ``vehicles`` / ``pedestrians``
    (id -> xy of the world's road users)."""
    env = OCDriveEnv(scene=scene, expert_labels=True, action_mode="continuous", image_size=SIZE, **kw)
    _, info = env.reset(seed=seed)
    w = env.world
    log = []
    for _ in range(frames):
        ids = env.expert_relevant
        peds = w.pedestrians
        log.append({"info": info, "ids": ids, "rows": env.relevant_rows(ids),
                    "gt_ids": env.ground_truth()["ids"][:MAX_BOXES].copy(), "noisy": env.box_streams()["noisy"],
                    "ego": (w.ego.x, w.ego.y, w.ego.heading),
                    "vehicles": dict(zip(w.traffic.ids.tolist(), w.traffic.xy.copy())),
                    "pedestrians": {} if peds is None else dict(zip(peds.ids.tolist(), peds.xy.copy()))})
        _, _, _, _, info = env.step(np.asarray(info["expert_command"], np.float32))
    return env, log


def _check_info(f):
    """relevant_id, relevant_box and the GT rows agree with the frame's GT box ids."""
    info, ids, rows, gt_ids = f["info"], f["ids"], f["rows"], f["gt_ids"]
    assert info["relevant_id"] == (ids[0] if ids else -1)
    want = np.zeros(MAX_BOXES, bool)
    want[:len(gt_ids)] = np.isin(gt_ids, ids)
    np.testing.assert_array_equal(rows["gt"], want)
    box = info["relevant_box"]
    if want.any():
        assert want[box] and info["gt_boxes"]["ids"][box] in ids
        b = info["gt_boxes"]["boxes"]
        area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        assert area[box] == area[want].max()
    else:
        assert box == -1


@pytest.fixture(scope="module")
def highway():
    return _drive("highway", 3, 360)


@pytest.fixture(scope="module")
def town():
    return _drive("urban", 1, 420)


def test_following_a_leader_on_the_highway_names_it(highway):
    env, log = highway
    seen = 0
    for f in log:
        _check_info(f)
        info, ids = f["info"], f["ids"]
        if ids:
            assert len(ids) == 1 and ids[0] in f["vehicles"]              # no lights, no pedestrians here
            x, y, h = f["ego"]
            d = f["vehicles"][ids[0]] - np.array([x, y])
            ahead = d[0] * np.cos(h) + d[1] * np.sin(h)
            beside = -d[0] * np.sin(h) + d[1] * np.cos(h)
            assert ahead > 0 and abs(beside) < 6.0                       # in front, in or by its lane
        if ids and info["relevant_box"] >= 0:
            seen += 1
            assert info["gt_boxes"]["ids"][info["relevant_box"]] == ids[0]
            assert info["gt_boxes"]["class"][info["relevant_box"]] == 0          # a vehicle
    assert seen >= 10, "the expert followed no visible leader in 30 s of highway"


def test_at_a_red_light_the_expert_names_the_signals_heads(town):
    env, log = town
    tab = head_table(env.world.signals)
    red = 0
    for f in log:
        _check_info(f)
        info, ids = f["info"], f["ids"]
        if ids and min(ids) >= HEAD_ID_BASE:
            assert info["light_state"] in ("red", "yellow") and info["light_signal"] >= 0
            heads = tab.agents.ids[tab.signal == info["light_signal"]]
            assert sorted(ids) == sorted(heads.tolist()) and len(heads) == 2
            red += info["light_state"] == "red"
            if info["relevant_box"] >= 0:
                assert info["gt_boxes"]["class"][info["relevant_box"]] == 2       # a traffic light
    assert red >= 12, "the expert waited at no red light in 35 s of town"


def test_every_relevant_id_is_a_road_user_or_a_head(town):
    _, log = town
    kinds = set()
    for f in log:
        ids = f["ids"]
        heads = [i for i in ids if i >= HEAD_ID_BASE]
        assert not heads or len(heads) == len(ids)                        # a light is only heads
        for i in set(ids) - set(heads):
            assert (i in f["vehicles"]) != (i in f["pedestrians"])
            kinds.add("vehicle" if i in f["vehicles"] else "pedestrian")
        kinds.update(["head"] if heads else [])
    assert "head" in kinds and kinds & {"vehicle", "pedestrian"}


def test_free_driving_names_nothing():
    env, log = _drive("highway", 0, 96, n_vehicles=0)
    for f in log:
        assert f["ids"] == () and f["info"]["relevant_id"] == -1 and f["info"]["relevant_box"] == -1
        assert not f["rows"]["gt"].any() and not f["rows"]["noisy"].any()
    assert log[-1]["info"]["speed"] > 3.0


@pytest.mark.parametrize("scene, seed, frames", [("highway", 3, 360), ("urban", 1, 420)])
def test_noisy_rows_are_the_objects_detections(scene, seed, frames):
    """With a detector that does not move boxes, a flagged detection lies on the object's GT box
    (exactly, or as a duplicate), and every exact detection of it is flagged; false positives
    (5 a frame here) never are."""
    det = DetectorConfig(jitter_center_frac=0.0, jitter_log_size=0.0, duplicate_prob=0.5, fp_rate=5.0)
    env, log = _drive(scene, seed, frames, detector=det)
    flagged = 0
    for f in log:
        rows, noisy = f["rows"], f["noisy"]
        gt = f["info"]["gt_boxes"]["boxes"][rows["gt"]]
        real = noisy["box_mask"].astype(bool)
        assert not (rows["noisy"] & ~real).any()
        for j in np.nonzero(real)[0]:
            best = max((_iou(noisy["boxes"][j], g) for g in gt), default=0.0)
            if rows["noisy"][j]:
                flagged += 1
                assert best >= 0.45, (j, best)
            elif best > 0.999:
                assert False, f"an exact detection of the relevant object is not flagged (row {j})"
    assert flagged >= 5


def _iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def test_rows_showing_counts_duplicates_and_never_false_positives(town):
    env, log = town
    info = next(f["info"] for f in log if f["info"]["gt_boxes"]["count"] >= 3)
    m = int(info["gt_boxes"]["mask"].sum())
    gt = info["gt_boxes"]
    config = DetectorConfig(recall_min=0.9, duplicate_prob=1.0, fp_rate=6.0, fp_score_median=0.7)
    detector = NoisyDetector(config, seed=0)
    d = detector.detect(gt["boxes"][:m], gt["ids"][:m], gt["class"][:m], gt["visible_fraction"][:m], SIZE)
    src = d.source_id[:MAX_BOXES]
    assert (src < 0).any() and d.is_duplicate[:MAX_BOXES].any()
    ids = (int(src[d.is_duplicate[:MAX_BOXES]][0]), int(gt["ids"][0]))     # a duplicated object and another
    rows = rows_showing(d.source_id, ids, MAX_BOXES)
    np.testing.assert_array_equal(rows[:len(src)], np.isin(src, ids))
    assert not rows[len(src):].any() and not rows[:len(src)][src < 0].any()
    assert (d.is_duplicate[:MAX_BOXES] & rows[:len(src)]).any()             # duplicates are flagged
    assert rows_showing(d.source_id, (), MAX_BOXES).sum() == 0
    assert relevance_info((), gt["ids"], gt["boxes"], MAX_BOXES) == {"relevant_id": -1, "relevant_box": -1}


def test_relevance_is_in_a_vector_envs_info():
    import gymnasium

    import ocdrive_env  # noqa: F401

    envs = gymnasium.make_vec("OCDrive-Urban-v0", num_envs=2, vectorization_mode="sync", expert_labels=True,
                              image_size=SIZE)
    _, info = envs.reset(seed=4)
    assert info["relevant_id"].shape == (2,) and info["relevant_box"].shape == (2,)
    assert info["relevant_id"].dtype == np.int64 and info["relevant_box"].dtype == np.int64
    envs.close()
