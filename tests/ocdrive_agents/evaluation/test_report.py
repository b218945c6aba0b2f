"""`python -m ocdrive_agents.report` on hand-made evaluation directories: every figure written and
not blank, the table equal to the inputs, the frame drawing's colours, kept/dropped marks, empty
frames and attention maps, and one-line errors for bad input."""

import csv
import json
from pathlib import Path

import cv2
import gymnasium
import numpy as np
import pytest

import ocdrive_env  # noqa: F401  (registers the environments)
from ocdrive_agents.evaluation.report import (LOG_METRICS, PERFORMANCE_METRICS, ReportError, draw_attention_frame,
                                             load_evaluation, load_frame, main, performance_figure, place_labels,
                                             weight_colors)
from ocdrive_agents.evaluation.report.frames import _text, weight_labels
from ocdrive_env.config import WorldConfig
from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import parse_location
from ocdrive_env.world.sim import World

TRAJ_HZ = 4.0          # the rollout keeps every 3rd frame of 12 per second


# ------------------------------------------------------------------------------ builders
def lane_route(world: World, length_m: float, branch: int = 0, lateral_s: float = 0.0) -> np.ndarray:
    """Points about every metre along real lanes of ``world``, from the ego's start, ``length_m`` long."""
    x, y, h = world.start_pose
    lane, s, _, _ = world.lanes.nearest(np.array([x, y]), h)
    pts = [world.lanes.polyline(lane)]
    cum = np.linalg.norm(np.diff(pts[0], axis=0), axis=1).sum()
    start = int(np.searchsorted(np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts[0], axis=0), axis=1))]), s))
    pts[0] = pts[0][start:]
    cum -= s
    while cum < length_m:
        succ = world.lane_info[lane].successors
        if not succ:
            break
        lane = succ[branch % len(succ)] if world.lane_info[lane].kind == "road" else succ[0]
        p = world.lanes.polyline(lane)
        pts.append(p[1:])
        cum += np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    xy = np.concatenate(pts)
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    keep = d <= length_m
    return xy[keep]


def rollout_record(location: str, k: int, xy: np.ndarray, speed: float, incidents: list[tuple[int, str, str | None]],
                   takeover_points: int = 60) -> dict:
    """A rollout R driving ``xy`` at ``speed``, with ``(point index, cause, kind)`` incidents and take-overs after each."""
    step = speed / TRAJ_HZ
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    s = np.arange(0.0, d[-1], step)
    pts = np.column_stack([np.interp(s, d, xy[:, 0]), np.interp(s, d, xy[:, 1])])
    n = len(pts)
    iv = np.zeros(n, int)
    inc, coll, causes = [], {"vehicle": 0, "pedestrian": 0, "static": 0}, {"collision": 0, "stuck": 0, "offroad": 0}
    for i, cause, kind in incidents:
        iv[i:i + takeover_points] = 1
        causes[cause] += 1
        if kind:
            coll[kind] += 1
    seg = np.r_[0.0, np.linalg.norm(np.diff(pts, axis=0), axis=1)] * (1 - iv)
    agent_d = np.cumsum(seg)
    stretches, last = [], 0.0
    for i, cause, kind in incidents:
        inc.append({"cause": cause, "kind": kind, "time_s": round(i / TRAJ_HZ, 2), "x": float(pts[i, 0]),
                    "y": float(pts[i, 1]), "distance_m": float(agent_d[i])})
        stretches.append(float(agent_d[i] - last))
        last = float(agent_d[i])
    return {"location": location, "scene": location.split("/")[0], "rollout": k, "seed": 1000 + k, "minutes": 2.0,
            "frames": 3 * n, "frames_intervened": int(3 * iv.sum()), "distance_m": float(agent_d[-1]),
            "collisions": coll, "interventions": causes, "incidents": inc, "distance_between_interventions_m": stretches,
            "trajectory": {"t": list(np.arange(n) / TRAJ_HZ), "x": pts[:, 0].tolist(), "y": pts[:, 1].tolist(),
                           "intervened": iv.tolist()}}


def stat(mean: float, lo: float, hi: float) -> dict:
    return {"mean": mean, "ci_low": lo, "ci_high": hi}


def metrics_m(n: int, base: float, coll: tuple = (2, 1, 0), causes: tuple = (3, 2, 1)) -> dict:
    """A metrics group M with realistic, distinct numbers derived from ``base``."""
    ncol, niv = sum(coll), sum(causes)
    dist = 100.0 * base
    return {"n_rollouts": n,
            "distance_m": stat(dist, 0.8 * dist, 1.15 * dist),
            "collisions": stat(ncol / n, 0.0, 2.0 * ncol / n),
            "interventions": stat(niv / n, 0.5 * niv / n, 1.6 * niv / n),
            "collisions_per_100m": stat(100 * ncol / (n * dist), 40 * ncol / (n * dist), 170 * ncol / (n * dist)),
            "interventions_per_100m": stat(100 * niv / (n * dist), 55 * niv / (n * dist), 150 * niv / (n * dist)),
            "distance_between_interventions_m": stat(n * dist / niv, 0.6 * n * dist / niv, 1.5 * n * dist / niv),
            "collisions_by_kind": dict(zip(("vehicle", "pedestrian", "static"), coll)),
            "interventions_by_cause": dict(zip(("collision", "stuck", "offroad"), causes)),
            "distance_between_interventions_list": [round(base * f, 3) for f in (11.0, 23.5, 47.25, 80.0, 95.5, 140.0)]}


def write_eval(root: Path, label: str, model: str, boxes: str, rollouts: list[dict], scenes: dict[str, float],
               frames: list[dict] | None = None) -> Path:
    root.mkdir(parents=True)
    per_loc = {}
    for r in rollouts:
        per_loc.setdefault(r["location"], metrics_m(1, r["distance_m"] / 100.0))
    doc = {"schema_version": 1, "model": model, "label": label, "boxes": boxes, "checkpoint": None,
           "protocol": {"rollouts": 3, "minutes": 2.0, "stuck_s": 15.0, "takeover_min_s": 15.0},
           "overall": metrics_m(3, sum(scenes.values()) / len(scenes)),
           "per_scene": {s: metrics_m(3, b, coll=(int(b) % 4, 1, 0), causes=(int(b) % 5 + 1, 2, 0))
                         for s, b in scenes.items()},
           "per_location": per_loc, "rollouts": rollouts}
    (root / "metrics.json").write_text(json.dumps(doc))
    (root / "rollouts").mkdir()
    for r in rollouts:
        (root / "rollouts" / f"{r['location'].replace('/', '_')}_r{r['rollout']}.json").write_text(json.dumps(r))
    if frames:
        (root / "frames").mkdir()
        for i, f in enumerate(frames):
            np.savez_compressed(root / "frames" / f"urban_test-0_{60 + 120 * i:05d}.npz", **f)
    return root


@pytest.fixture(scope="module")
def env_frame():
    env = gymnasium.make("OCDrive-Urban-v0", location="test-0")
    obs, _ = env.reset(seed=3)
    for _ in range(30):
        obs, *_ = env.step(3)
    env.close()
    return obs


@pytest.fixture(scope="module")
def evals(tmp_path_factory, env_frame):
    root = tmp_path_factory.mktemp("evals")
    w = World(WorldConfig(scene="urban"), parse_location("urban", "test-0"))
    w.reset(0)
    hw = World(WorldConfig(scene="highway"), parse_location("highway", "test-0"))
    hw.reset(0)
    ra = [rollout_record("urban/test-0", 0, lane_route(w, 330.0, 0), 4.5,
                         [(120, "collision", "vehicle"), (250, "stuck", None)]),
          rollout_record("urban/test-0", 1, lane_route(w, 300.0, 1), 5.0, [(200, "offroad", None)])]
    rb = [rollout_record("urban/test-0", 0, lane_route(w, 180.0, 2), 3.5,
                         [(40, "collision", "pedestrian"), (130, "collision", "static")], takeover_points=30)]
    rh = [rollout_record("highway/test-0", 0, lane_route(hw, 600.0), 5.5, [(300, "collision", "vehicle")])]
    k = int(env_frame["box_mask"].sum())
    weights = np.zeros(32, np.float32)
    weights[:k] = np.linspace(0.7, 0.3, k) / np.linspace(0.7, 0.3, k).sum()
    kept = np.zeros(32, bool)
    kept[:1] = True
    frame = {"image": env_frame["image"], "boxes": env_frame["boxes"], "box_mask": env_frame["box_mask"],
             "weights": weights, "kept": kept, "action": 4, "speed": 4.2, "intervened": False}
    frame_iv = dict(frame, intervened=True, action=-1)
    attn = np.zeros((6, 10), np.float32)
    attn[3, 4] = 1.0
    frame_attn = {k_: frame[k_] for k_ in ("image", "boxes", "box_mask", "speed")} | {"attention": attn, "action": 3}
    a = write_eval(root / "sparse-gt", "sparse (gt)", "sparse", "gt", ra, {"urban": 2.4},
                   frames=[frame, frame_iv, frame_attn])
    b = write_eval(root / "baseline-gt", "baseline (gt)", "baseline", "gt", rb, {"urban": 1.3})
    c = write_eval(root / "sparse-noisy", "sparse (noisy)", "sparse", "noisy", rh, {"urban": 2.0, "highway": 5.1})
    return [a, b, c]


@pytest.fixture(scope="module")
def report(evals, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "out"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main([str(e) for e in evals] + ["--out", str(out), "--dpi", "80"])
    assert code == 0
    return out, buf.getvalue()


# ------------------------------------------------------------------------------ the report
def _image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None, f"{path} is not a readable image"
    return img


def test_report_writes_every_figure_and_they_are_not_blank(report):
    out, _ = report
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["fig4_frames_sparse_gt.png", "fig5_driving_performance.png", "fig6_interventions.png",
                     "fig7_map_highway_test-0.png", "fig7_map_urban_test-0.png"]
    for name in names:
        img = _image(out / name)
        assert img.shape[0] >= 250 and img.shape[1] >= 400, (name, img.shape)
        assert img.std() > 20, f"{name} looks blank (pixel std {img.std():.1f})"
        assert len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50, f"{name} has almost no colours"


def test_distance_panel_is_on_a_log_axis_and_bars_reach_their_means(evals):
    loaded = [load_evaluation(e) for e in evals]
    fig = performance_figure(loaded)
    axes = np.array(fig.axes).reshape(len(PERFORMANCE_METRICS), -1)
    keys = [k for k, _ in PERFORMANCE_METRICS]
    for r, key in enumerate(keys):
        assert {ax.get_yscale() for ax in axes[r]} == {"log" if key in LOG_METRICS else "linear"}
    key = "distance_between_interventions_m"
    row = axes[keys.index(key)]
    stats = [m[key] for e in loaded for m in e.metrics["per_scene"].values()]
    lo, hi = row[0].get_ylim()
    assert 0 < lo <= min(st["ci_low"] for st in stats) and hi > max(st["ci_high"] for st in stats)
    tops = sorted(round(p.get_y() + p.get_height(), 6) for ax in row for p in ax.patches)
    assert tops == sorted(round(st["mean"], 6) for st in stats)        # one bar per evaluation and scene
    assert all(p.get_y() == pytest.approx(lo) for ax in row for p in ax.patches)   # rising from the axis floor


def test_map_shows_the_roads_the_path_and_the_incident_markers(report):
    img = _image(report[0] / "fig7_map_urban_test-0.png")[..., ::-1].astype(int)   # RGB
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    road = (abs(r - 70) < 6) & (abs(g - 70) < 6) & (abs(b - 74) < 6)
    collision_red = (r > 230) & (g < 60) & (b < 60)
    stuck_yellow = (r > 230) & (g > 190) & (b < 40)
    path_cyan = (r < 40) & (g > 190) & (b > 230)
    assert road.mean() > 0.03 and collision_red.sum() > 30 and stuck_yellow.sum() > 30 and path_cyan.sum() > 200


def test_table_equals_the_inputs(report, evals):
    out, printed = report
    with (out / "table.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    docs = [json.loads((e / "metrics.json").read_text()) for e in evals]
    want = []
    for d in docs:
        want += [(d["label"], "overall", d["overall"])] + [(d["label"], s, m) for s, m in d["per_scene"].items()] + \
            [(d["label"], loc, m) for loc, m in d["per_location"].items()]
    assert [(r["evaluation"], r["scope"]) for r in rows] == [(lab, s) for lab, s, _ in want]
    for r, (_, _, m) in zip(rows, want):
        assert int(r["n_rollouts"]) == m["n_rollouts"]
        for key in ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
                    "distance_between_interventions_m"):
            for part in ("mean", "ci_low", "ci_high"):
                assert float(r[f"{key}_{part}"]) == m[key][part], (r["evaluation"], r["scope"], key, part)
        for kind, v in m["collisions_by_kind"].items():
            assert int(r[f"collisions_{kind}"]) == v
        for cause, v in m["interventions_by_cause"].items():
            assert int(r[f"interventions_{cause}"]) == v
    md = (out / "table.md").read_text()
    hw = docs[2]["per_scene"]["highway"]["distance_m"]
    cell = f"{hw['mean']:.0f} [{hw['ci_low']:.0f}, {hw['ci_high']:.0f}]"
    assert cell in md and cell in printed
    assert "| sparse (noisy) | highway | 3 |" in printed and "urban/test-0" in md and "urban/test-0" not in printed


def test_help_explains_and_bad_input_is_one_line(tmp_path, capsys, evals):
    assert main(["--help"]) == 0
    assert "--out" in capsys.readouterr().out
    bad = tmp_path / "bad"
    bad.mkdir()
    cases = {tmp_path / "missing": "does not exist", bad: "has no metrics.json"}
    for path, words in cases.items():
        assert main([str(path), "--out", str(tmp_path / "o")]) == 1
        err = capsys.readouterr().err
        assert err.startswith("error: ") and words in err and err.count("\n") == 1
    (bad / "metrics.json").write_text('{"overall": {')
    assert main([str(bad), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "not valid JSON" in err and err.count("\n") == 1 and "Traceback" not in err
    doc = json.loads((evals[1] / "metrics.json").read_text())
    del doc["overall"]["collisions_per_100m"]
    (bad / "metrics.json").write_text(json.dumps(doc))
    with pytest.raises(ReportError, match="overall.collisions_per_100m"):
        load_evaluation(bad)
    doc["overall"] = json.loads((evals[1] / "metrics.json").read_text())["overall"]
    doc["schema_version"] = 2
    (bad / "metrics.json").write_text(json.dumps(doc))
    with pytest.raises(OCDriveError, match="schema_version 2"):
        load_evaluation(bad)
    assert not (tmp_path / "o").exists()
    broken = tmp_path / "broken"                    # a damaged rollout file is named
    (broken / "rollouts").mkdir(parents=True)
    (broken / "metrics.json").write_text((evals[1] / "metrics.json").read_text())
    (broken / "rollouts" / "urban_test-0_r0.json").write_text('{"location": "urban/test-0", "traj')
    with pytest.raises(ReportError, match="urban_test-0_r0.json is not valid JSON"):
        load_evaluation(broken)


@pytest.mark.parametrize("flags,needle", [(["--dpi", "20"], "--dpi"), (["--max-frames", "0"], "--max-frames"),
                                          (["--dpi", "many"], "--dpi")])
def test_bad_flag_values_are_one_line_and_write_nothing(flags, needle, evals, tmp_path, capsys):
    assert main([str(evals[0]), "--out", str(tmp_path / "o")] + flags) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and needle in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_the_package_and_the_command_module_offer_the_same_functions():
    import ocdrive_agents.evaluation.report as room
    import ocdrive_agents.report as command

    for name in room.__all__:
        assert getattr(command, name) is getattr(room, name), name
    from ocdrive_agents.evaluation.report.frames import draw_attention_frame as direct

    assert direct is draw_attention_frame


def test_rollouts_come_from_metrics_json_without_a_rollouts_folder(evals, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "metrics.json").write_text((evals[0] / "metrics.json").read_text())
    ev = load_evaluation(copy)
    assert [r["rollout"] for r in ev.rollouts] == [0, 1] and ev.frames == [] and ev.group == "sparse"
    assert len(ev.rollouts[0]["trajectory"]["x"]) > 100


# ------------------------------------------------------------------------------ frames
GREY = np.full((96, 160, 3), 128, np.uint8)
HIGH, LOW = [10, 10, 50, 40], [90, 20, 140, 70]


def _draw(**kw):
    boxes = np.zeros((32, 4), np.float32)
    boxes[0], boxes[1] = HIGH, LOW
    mask = np.zeros(32, np.int8)
    mask[:2] = 1
    weights = np.zeros(32, np.float32)
    weights[:2] = [0.8, 0.1]
    kept = np.zeros(32, bool)
    kept[0] = True
    args = dict(image=GREY, boxes=boxes, box_mask=mask, weights=weights, kept=kept, action=3, speed=5.0) | kw
    return draw_attention_frame(**args)


def test_box_colour_follows_the_weight_and_kept_boxes_are_thick():
    img = _draw()
    assert img.shape == (96 * 3 + 40, 160 * 3, 3) and img.dtype == np.uint8
    img = img.astype(int)
    hi_edge = img[HIGH[1] * 3, 3 * HIGH[0] + 10: 3 * HIGH[2] - 10]       # top edge of the heavy box
    lo_edge = img[LOW[1] * 3, 3 * LOW[0]: 3 * LOW[2]]
    assert (hi_edge[:, 0] > 200).all() and (hi_edge[:, 2] < 80).all()    # red
    lo_drawn = lo_edge[np.abs(lo_edge - 128).sum(1) > 30]
    assert len(lo_drawn) > 20 and (lo_drawn[:, 2] > lo_drawn[:, 0] + 100).all()   # blue
    assert 0.3 < len(lo_drawn) / len(lo_edge) < 0.8                      # dashed: gaps along the edge
    col = 3 * (HIGH[0] + HIGH[2]) // 2                                   # line thickness across the top edges
    thick = (np.abs(img[:, col] - 128).sum(1) > 30)[3 * HIGH[1] - 6: 3 * HIGH[1] + 6].sum()
    col = 3 * LOW[0] + 2
    thin = (np.abs(img[:, col] - 128).sum(1) > 30)[3 * LOW[1] - 6: 3 * LOW[1] + 6].sum()
    assert thick >= 3 and thin <= 2 and thick > thin
    np.testing.assert_array_equal(weight_colors(np.array([0.0, 1.0]))[:, [0, 2]], [[40, 255], [255, 30]])


CLUSTER = [[52, 42, 57, 46], [57, 42, 62, 47], [62, 42, 66, 46], [66, 41, 71, 46], [71, 42, 75, 46],
           [20, 0, 30, 8], [152, 60, 159, 70]]          # five neighbours, one at the top edge, one at the right


def _rect_of_text(text: str, org: tuple[int, int], shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Where the renderer puts ``text`` written as a frame label at ``org``: (x0, y0, x1, y1), half-open."""
    blank = np.zeros(shape + (3,), np.uint8)
    _text(blank, text, org, 0.16 * 3 * 0.85, (255, 255, 255))
    ys, xs = np.nonzero(blank.any(-1))
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


def test_weight_labels_of_neighbouring_boxes_do_not_overlap():
    k = len(CLUSTER)
    b = np.asarray(CLUSTER, np.float64)
    w = np.array([0.30, 0.25, 0.2, 0.15, 0.05, 0.03, 0.02])
    shape = (96 * 3, 160 * 3)
    labels = weight_labels(b, np.arange(k), w, set(range(k)), 3, shape)
    assert sorted(i for i, _, _ in labels) == list(range(k))                  # every label found room
    assert [t for _, t, _ in labels] == [f"{x:.2f}" for x in w]                # heaviest placed first
    drawn = [_rect_of_text(t, (r[0] + 1, r[3] - 2), shape) for _, t, r in labels]
    for (_, _, r), d in zip(labels, drawn):
        assert r[0] <= d[0] and r[1] <= d[1] and d[2] <= r[2] and d[3] <= r[3], (r, d)   # the text stays in its rect
        assert 0 <= r[0] and 0 <= r[1] and r[2] <= shape[1] and r[3] <= shape[0]
    for a in range(k):
        for c in range(a + 1, k):
            da, dc = drawn[a], drawn[c]
            assert not (da[0] < dc[2] and dc[0] < da[2] and da[1] < dc[3] and dc[1] < da[3]), (labels[a], labels[c])
    # the old placement (each label above its box's left corner) overlaps for these boxes
    naive = [_rect_of_text(f"{x:.2f}", (int(bx[0] * 3), int(bx[1] * 3) - 3), shape) for x, bx in zip(w[:5], b[:5])]
    assert any(naive[a][2] > naive[a + 1][0] for a in range(4))
    # the frame shows them: the heaviest box's red label is written where it was placed
    boxes, mask = np.zeros((32, 4), np.float32), np.zeros(32)
    boxes[:k], mask[:k] = b, 1
    wk = np.zeros(32, np.float32)
    wk[:k] = w
    img = draw_attention_frame(GREY, boxes, mask, weights=wk, kept=None).astype(int)
    x0, y0, x1, y1 = labels[0][2]
    patch = img[y0:y1, x0:x1]
    assert ((patch[..., 0] > 200) & (patch[..., 2] < 80)).sum() > 10


def test_a_label_without_room_is_left_out():
    rects = place_labels(np.array([[0, 0, 9, 9], [0, 0, 9, 9]]), [(6, 6), (6, 6)], (10, 10), gap=1)
    assert rects == [(2, 2, 8, 8), None]                  # the first inside its box, no room for the second


def test_action_banner_and_no_boxes():
    plain = _draw(box_mask=np.zeros(32), weights=None, kept=None)
    assert plain.shape == (328, 480, 3) and plain.dtype == np.uint8
    np.testing.assert_array_equal(plain[:288], cv2.resize(GREY, (480, 288)))     # nothing drawn on the frame
    empty = draw_attention_frame(GREY, np.zeros((0, 4)), np.zeros(0), weights=np.zeros(0), kept=np.zeros(0, bool))
    assert empty.shape == (328, 480, 3)
    assert not np.array_equal(_draw(action=0)[288:], _draw(action=8)[288:])      # the action is written
    banner = _draw(intervened=True)[:27].astype(int)
    assert (banner[..., 0] > 180).mean() > 0.7 and (banner[..., 2] < 100).mean() > 0.7   # amber EXPERT band
    small = _draw(scale=1)
    assert small.shape == (96 + 16, 160, 3)
    with pytest.raises(ReportError, match="weights has 3 entries"):
        _draw(weights=np.zeros(3))
    with pytest.raises(ReportError, match="image has shape"):
        _draw(image=np.zeros((96, 160)))
    with pytest.raises(ReportError, match="action=9"):
        _draw(action=9)


def test_attention_map_is_a_heat_map():
    attn = np.zeros((6, 10), np.float32)
    attn[0, 0] = 1.0                                   # attended: top-left corner
    img = _draw(attention=attn, box_mask=np.zeros(32), weights=None, kept=None).astype(int)
    hot, cold = img[5:20, 5:20].mean((0, 1)), img[250:280, 440:470].mean((0, 1))
    assert hot[0] > hot[2] + 60 and cold[2] > cold[0] + 40 and hot.sum() > cold.sum()


def test_saved_frame_round_trip(evals):
    f = sorted((evals[0] / "frames").glob("*.npz"))
    d = load_frame(f[0])
    assert d["action"] == 4 and d["speed"] == pytest.approx(4.2) and d["intervened"] is False
    assert load_frame(f[1])["intervened"] is True and "attention" in load_frame(f[2])
    assert draw_attention_frame(**d).shape == (328, 480, 3)
