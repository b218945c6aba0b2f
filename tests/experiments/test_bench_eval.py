"""``python -m experiments.bench_eval`` runs and finds today's records the same for every batch."""

from __future__ import annotations

import json

import pytest

from experiments import bench_eval

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_benchmark_runs_and_its_batches_give_the_same_records(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench_eval.main(["--starts", "2", "--minutes", "0.02", "--repeats", "1", "--batches", "2",
                            "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["ways"]) == {"before", "batch 1", "batch 2"}
    assert doc["ways"]["batch 2"]["records"] == "same as batch 1"
    assert "frames/s" in capsys.readouterr().out
