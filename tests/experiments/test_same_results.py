"""experiments.same_results: timings, paths and command lines are not differences; anything else is."""

import json

from experiments.same_results import differences


def _run(root, wall_s=1.0, loss=0.5, weights=b"w1", rows="epoch,loss,wall_s\n1,0.5,3.0\n", timed=12):
    (root / "round-0").mkdir(parents=True)
    (root / "dagger.json").write_text(json.dumps({
        "command": f"python -m ocdrive_agents.dagger --out {root}", "data": str(root / "data"), "workers": 2,
        "rounds": [{"round": 0, "loss": loss, "seconds": {"collect": wall_s}, "wall_s": wall_s,
                    "train_seconds": wall_s, "episode_s": 10.0}]}))
    (root / "round-0" / "model.safetensors").write_bytes(weights)
    (root / "round-0" / "metrics.csv").write_text(rows)
    (root / "results.md").write_text(f"# R\n\n## Closed loop\n\nloss {loss}\n\n## Where the time went\n\n"
                                     f"| total | {timed} |\n\n## Figures\n\nfig.png\n")
    (root / "train.log").write_text(f"took {wall_s} s")
    return root


def test_timings_paths_commands_and_logs_are_not_differences(tmp_path):
    a = _run(tmp_path / "a")
    b = _run(tmp_path / "b", wall_s=7.5, rows="epoch,loss,wall_s\n1,0.5,9.0\n", timed=99)
    assert differences(a, b) == []


def test_results_weights_rows_and_files_are(tmp_path):
    a = _run(tmp_path / "a")
    assert differences(a, _run(tmp_path / "b", loss=0.25)) == [
        "dagger.json/rounds[0]/loss: 0.5 != 0.25", "results.md: other text"]
    assert differences(a, _run(tmp_path / "c", weights=b"w2")) == ["round-0/model.safetensors: other bytes"]
    assert differences(a, _run(tmp_path / "d", rows="epoch,loss,wall_s\n1,0.4,3.0\n")) == [
        "round-0/metrics.csv: other rows"]
    e = _run(tmp_path / "e")
    (e / "extra.json").write_text("{}")
    assert differences(a, e) == [f"extra.json: only in {e}"]
