"""The whole study at the tiny scale: every stage runs on real data it makes, every table and
figure is written and well-formed, a rerun resumes, bad input is one line."""

import csv
import json

import numpy as np
import pytest

from experiments import paper
from experiments.claims import Evaluations, claims
from experiments.stages import Study, Task
from experiments.study import DAGGER_MODELS, REFERENCE, SCALES, StudyError, eval_dir, run_dir
from ocdrive_env.spec import RECORDED_BOX_STREAMS, SCENES
from ocdrive_agents.names import LABELS, MODEL_NAMES, OBJECT_AGNOSTIC, run_name

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    work, out = root / "work", root / "out"
    rc = paper.main(["--scale", "tiny", "--work", str(work), "--out", str(out), "--workers", "2"])
    assert rc == 0
    return work, out


def _png_ok(path):
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == PNG, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100, (path, img.shape)
    assert float(np.std(img[..., :3])) > 0.01, f"{path} is blank"


def test_every_table_and_figure_is_written(study):
    work, out = study
    names = {p.name for p in out.iterdir()}
    for need in ("results.md", "results.json", "main_table.csv", "table.md", "table.csv", "table1_offline.csv",
                 "fig5_driving_performance.png", "fig6_interventions.png", "table1_offline_loss.png",
                 "dagger_interventions.png", "fig4_frames_sparse_gt.png", "fig4_frames_sparse_noisy.png"):
        assert need in names, need
    maps = sorted(n for n in names if n.startswith("fig7_map_"))
    assert len(maps) == 8                      # 6 held-out towns + 2 highway circuits
    for p in out.glob("*.png"):
        _png_ok(p)


def test_tables_hold_every_model_scene_and_box_stream(study):
    work, out = study
    with open(out / "main_table.csv") as fh:
        rows = list(csv.DictReader(fh))
    keys = {(r["scene"], r["boxes"], r["model"]) for r in rows}
    for scene in SCENES:
        for boxes in RECORDED_BOX_STREAMS:
            for model in MODEL_NAMES:
                assert (scene, boxes, model) in keys
        for ref in REFERENCE:
            assert (scene, "gt", ref) in keys
    for r in rows:
        cells = [r[f"interventions_per_100m_{s}"] for s in ("ci_low", "mean", "ci_high")]
        if cells[1] == "":                    # no distance driven (a tiny rollout): the rate is n/a, not a number
            assert cells == ["", "", ""] and float(r["km"]) < 0.001, r
            continue
        lo, m, hi = map(float, cells)
        assert lo <= m <= hi and np.isfinite(m)
        assert int(r["rollouts"]) >= 1
    doc = json.loads((out / "results.json").read_text())
    assert doc["scale"] == "tiny" and len(doc["claims"]) == 6
    assert {c["verdict"].split(" (")[0] for c in doc["claims"]} <= {"holds", "does not hold", "inconclusive", "mixed"}
    assert set(doc["offline"]["results"]) == set(MODEL_NAMES)
    assert set(doc["dagger"]) == set(DAGGER_MODELS)
    for rows_ in doc["dagger"].values():
        assert [r["round"] for r in rows_] == [0, 1]
    md = (out / "results.md").read_text()
    for title in ("Closed loop, town", "Closed loop, highway", "The paper's claims", "Offline (Table I shape)",
                  "DAgger", "Where the time went", "Training seeds (town, GT boxes)", "What this study can detect",
                  "What the selectors select", "Removing what it selected", "Driving without the top k boxes"):
        assert title in md, title
    # the town claims are paired over the shared starts, every seed of each model on GT boxes
    assert "minus" in doc["claims"][0]["evidence"] and doc["claims"][0]["paired"]
    scale = SCALES["tiny"]
    assert [len(s["per_seed"]) for s in doc["seed_spread"].values()] == [scale.seeds] * 6
    assert {r["scale"] for r in doc["power"]} >= {"tiny", "small", "medium"}
    sel = doc["selection"]["results"]
    assert len(sel) == 4 * (scale.seeds + 1)          # object models: every GT seed and the noisy run
    for e in sel.values():
        r = e["relevance"]
        assert r["frames_in_view"] <= r["frames_with_relevant"] <= r["frames"]
        assert 0.0 <= r["chance_top1"] <= r["chance_top5"] <= 1.0
    assert set(doc["closed_loop"]) == {str(k) for k in scale.drop_top} or set(doc["closed_loop"]) == set(scale.drop_top)
    for model in MODEL_NAMES:
        assert f"| {LABELS[model]} |" in md
    # the paper's Table I sits beside ours
    assert "(1.80)" in md and "(2.10)" in md
    assert all(doc["stage_wall_s"][s] > 0 for s in ("collect", "train", "evaluate", "offline", "dagger"))


def test_rerun_skips_finished_tasks(study, capsys):
    work, out = study
    before = json.loads((work / "study.json").read_text())["tasks"]
    rc = paper.main(["--scale", "tiny", "--work", str(work), "--out", str(out), "--only", "collect,train,evaluate"])
    assert rc == 0
    after = json.loads((work / "study.json").read_text())["tasks"]
    assert {k: v for k, v in after.items() if k != "report"} == {k: v for k, v in before.items() if k != "report"}


RAY_TASKS = ("collect/urban-test", "evaluate/sparse-gt", "dagger/sparse")
"""The tasks the Ray test does again: one of each kind whose work runs as Ray tasks (a collection,
a model's evaluation, a DAgger run; the reference drivers' and the counterfactual's evaluations are
the same Ray task function as the model's)."""


def test_on_ray_the_study_gives_the_local_results(study, tmp_path):
    """``--backend ray`` (a local Ray instance of 2 CPUs) in a copy of the tiny study's work folder
    whose :data:`RAY_TASKS` are deleted: the study does them again as Ray tasks and writes its
    report, and both folders equal the local study's, byte for byte where the run is seeded (every
    dataset's arrays, every model's weights), the rest but for timings, paths and command lines
    (:func:`experiments.same_results.differences`). Training, selection and offline run on this
    process on both backends; the full tiny study on Ray gave the same (docs/scale-out.md)."""
    import shutil

    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'ocdrive[ray]')")
    from experiments.same_results import differences
    from experiments.study import dagger_dir, data_dir
    from ocdrive_agents import backends

    work, out = study
    rwork, rout = tmp_path / "work", tmp_path / "out"
    shutil.copytree(work, rwork)
    state = json.loads((rwork / "study.json").read_text())
    redo = [data_dir(rwork, "urban-test"), eval_dir(rwork, "sparse", "gt"), dagger_dir(rwork, "sparse")]
    for key, folder in zip(RAY_TASKS, redo):
        del state["tasks"][key]
        shutil.rmtree(folder)
    (rwork / "study.json").write_text(json.dumps(state))
    before = len(backends.placements())
    try:
        rc = paper.main(["--scale", "tiny", "--work", str(rwork), "--out", str(rout), "--workers", "2",
                         "--backend", "ray", "-q"])
    finally:
        ray.shutdown()
    assert rc == 0
    assert all(json.loads((rwork / "study.json").read_text())["tasks"][k]["done"] for k in RAY_TASKS)
    ran = {p.task.rsplit(".", 1)[0] for p in backends.placements()[before:]}
    assert ran == {"ocdrive_agents.data.collect", "ocdrive_agents.evaluation.rollout",
                   "ocdrive_agents.dagger.collection"}              # collection, rollouts, DAgger shards
    # the copied files name the local work folder, the redone ones the copy
    assert differences(work, rwork, also=((work, work),)) == []
    assert differences(out, rout, also=((work, rwork), (work, work))) == []


def test_study_with_other_settings_is_refused(study, capsys):
    work, out = study
    rc = paper.main(["--scale", "tiny", "--work", str(work), "--out", str(out), "--seed", "3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error:") and "other settings" in err[-1]


@pytest.mark.parametrize("args,needle", [
    (["--scale", "huge"], "invalid choice"),
    (["--scale", "tiny", "--only", "train,dance"], "unknown stage"),
    (["--scale", "tiny", "--workers", "0"], "--workers"),
    (["--scale", "tiny", "--device", "tpu9"], "--device"),
])
def test_bad_input_is_one_line(args, needle, tmp_path, capsys):
    work = tmp_path / "w"
    rc = paper.main(args + ["--work", str(work), "--out", str(tmp_path / "o")])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error:") and needle in err[0]
    assert not work.exists()


def test_runs_are_named_scene_model_boxes(tmp_path):
    study = Study(SCALES["tiny"], tmp_path / "w", tmp_path / "o", workers=1, device="cpu")
    train = [t.key for t in study.tasks() if t.stage == "train"]
    want = [f"train/{run_name(s, m, b)}" for s in SCENES for b in RECORDED_BOX_STREAMS for m in MODEL_NAMES
            if b == "gt" or m not in OBJECT_AGNOSTIC]          # the pixels-only models: once, on GT
    # the further training seeds: the town models on GT boxes
    want += [f"train/{run_name('urban', m, 'gt')}-seed{k}" for k in range(1, SCALES["tiny"].seeds) for m in MODEL_NAMES]
    assert train == want and len(set(train)) == 2 * (6 + 4) + 6 * (SCALES["tiny"].seeds - 1)
    assert run_dir(tmp_path, "urban", "sparse", "noisy") == tmp_path / "runs" / "urban-sparse-noisy"
    assert run_dir(tmp_path, "urban", "sparse", "gt", 2) == tmp_path / "runs" / "urban-sparse-gt-seed2"
    assert eval_dir(tmp_path, "expert", "gt") == tmp_path / "eval" / "expert-gt"
    assert eval_dir(tmp_path, "dense", "gt", 1) == tmp_path / "eval" / "dense-gt-seed1"
    assert not (tmp_path / "w").exists()           # listing the tasks writes nothing


def _fake_eval(ipm: dict):
    """Evaluations whose town/highway rates are given: {(model, boxes, scene): interventions per 100 m}."""
    class E:
        def __init__(self, rates):
            self.metrics = {"per_scene": {}}
            self.rollouts = []
            for scene, r in rates.items():
                st = {"mean": r, "ci_low": r * 0.9, "ci_high": r * 1.1}
                self.metrics["per_scene"][scene] = {"interventions_per_100m": st}
                # ten starts of 100 m with r interventions each (the same starts for every model)
                for k in range(10):
                    n = int(round(r))
                    self.rollouts.append({"scene": scene, "location": f"{scene}/test-{k % 5}", "rollout": k // 5,
                                          "distance_m": 100.0,
                                          "collisions": {"vehicle": 0, "pedestrian": 0, "static": 0},
                                          "interventions": {"collision": n, "stuck": 0, "offroad": 0},
                                          "distance_between_interventions_m": []})
    return Evaluations(first={(model, boxes): E(rates) for (model, boxes), rates in ipm.items()})


def test_claims_read_the_numbers():
    # object-centric models clearly better in the town, sparse best, highway easy for all
    rates = {}
    for boxes in RECORDED_BOX_STREAMS:
        for m in MODEL_NAMES:
            town = {"baseline": 6, "pixel_attention": 5, "dense": 2, "sparse": 1, "sparse_concat": 2, "heuristic": 3}[m]
            rates[(m, boxes)] = {"urban": float(town), "highway": 0.0}
    out = claims(_fake_eval(rates), None)
    verdicts = {c["claim"]: c["verdict"] for c in out}
    assert all(c["test"].startswith(("paired superiority", "paired non-inferiority", "a count", "a rank")) for c in out)
    assert verdicts["Object-centric models beat object-agnostic ones in the town"] == "holds"
    assert verdicts["The sparse object model is the best (town, interventions/100 m)"] == "holds"
    assert verdicts["A learned selector is at least as good as the size heuristic (town, interventions/100 m)"] == "holds"
    assert verdicts["The highway is easier than the town, for every model"] == "holds"
    # and the reverse world
    for key in rates:
        rates[key] = {"urban": 1.0 if key[0] in OBJECT_AGNOSTIC else 5.0, "highway": 7.0}
    verdicts = {c["claim"]: c["verdict"] for c in claims(_fake_eval(rates), None)}
    assert verdicts["Object-centric models beat object-agnostic ones in the town"] == "does not hold"
    assert verdicts["The highway is easier than the town, for every model"] == "does not hold"


def test_a_failing_task_is_one_line_and_keeps_what_finished(tmp_path, monkeypatch):
    study = Study(SCALES["tiny"], tmp_path / "w", tmp_path / "o", workers=1, device="cpu")

    def boom():
        raise TypeError("unsupported operand")

    tasks = [Task("collect/a", "collect", 1.0, lambda: None), Task("train/b", "train", 1.0, boom)]
    monkeypatch.setattr(study, "tasks", lambda: tasks)
    with pytest.raises(StudyError) as err:
        study.run()
    msg = str(err.value)
    assert "train/b failed with TypeError" in msg and "\n" not in msg
    assert "Traceback" in (tmp_path / "w" / "logs" / "train.log").read_text()
    state = json.loads((tmp_path / "w" / "study.json").read_text())
    assert state["tasks"]["collect/a"]["done"] and "train/b" not in state["tasks"]


def test_results_go_to_the_work_folder_unless_out_names_the_tracked_ones(tmp_path):
    """A clone's first study does not overwrite experiments/results/<scale>: --out defaults to
    <work>/results; --readme copies results.md into docs/results.md between its markers, with
    links relative to docs/."""
    from pathlib import Path

    from experiments.paper_report import README_END, README_START, update_readme

    args = paper.build_parser().parse_args(["--scale", "small", "--work", str(tmp_path / "w")])
    assert paper._out(args) == tmp_path / "w" / "results"
    assert paper._out(paper.build_parser().parse_args(["--scale", "small"])) == Path("runs/paper-small/results")
    page = tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    page.write_text(f"# Results\n\nintro\n\n{README_START}\nold\n{README_END}\n\nafter\n")
    res = tmp_path / "experiments" / "results" / "tiny"
    res.mkdir(parents=True)
    (res / "results.md").write_text("# Results: tiny\n\n## Closed loop\n\n![fig5](fig5_driving_performance.png)\n")
    assert update_readme(page, res, shift=0)
    text = page.read_text()
    assert "## Closed loop" in text and "](../experiments/results/tiny/fig5_driving_performance.png)" in text
    assert text.startswith("# Results\n\nintro") and text.rstrip().endswith("after") and "old" not in text


def test_rollouts_cut_at_their_first_seconds_keep_what_happened_before(study, capsys):
    """``experiments.first_minutes`` on the tiny study's real rollouts: cut at the whole length a
    record is itself; cut at an incident's time its odometer is the incident's recorded distance;
    cut earlier it keeps only the incidents before, and never drives further (up to the 1 cm to
    which a record rounds its incidents' distances)."""
    from experiments import first_minutes as fm

    work, _ = study
    records = [json.loads(f.read_text()) for d in (work / "eval").iterdir() for f in (d / "rollouts").glob("*.json")]
    with_incidents = [r for r in records if r["incidents"]]
    assert with_incidents, "the tiny study's rollouts have no incident to cut at"
    for r in records:
        whole = fm.cut(r, float("inf"))
        assert whole["distance_m"] == r["distance_m"] and whole["interventions"] == r["interventions"]
        end = 60.0 * r["minutes"]
        marks = [fm.odometer(r, s) for s in np.linspace(0.0, end, 7)]
        assert marks[0] == 0.0 and np.all(np.diff(marks) >= -0.01), marks
        assert abs(marks[-1] - r["distance_m"]) < 1e-6
    for r in with_incidents:
        for i in r["incidents"]:
            assert abs(fm.odometer(r, i["time_s"]) - i["distance_m"]) < 1e-6, (r["location"], i)
        first = r["incidents"][0]
        before = fm.cut(r, first["time_s"])        # the incident at that very time is not yet counted
        assert sum(before["interventions"].values()) == 0
        after = fm.cut(r, first["time_s"] + 1e-6)
        assert after["interventions"][first["cause"]] == 1 and sum(after["interventions"].values()) == 1

    assert fm.main([str(eval_dir(work, "sparse", "gt")), "--seconds", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| evaluation |") and {ln.split(" | ")[1] for ln in lines[2:]} == set(SCENES)
    assert fm.main(["--work", str(work / "nowhere")]) == 2
    assert "no eval/ folder" in capsys.readouterr().err
