"""The Ray backend (``--backend ray``) against the local one, on a local Ray instance of two CPUs:
the same shards (every array, byte for byte), the same ``metrics.json`` (but for timings), with
workers writing into the output folder and with the driver writing what they return; resume after
a partial run; a Ray address that does not answer, or is no address, is one line."""

import json
import math
import shutil
import socket
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'ocdrive[ray]')")

from experiments.same_results import dataset_arrays  # noqa: E402
from ocdrive_agents import backends  # noqa: E402
from ocdrive_agents.data.collect import main as collect_main  # noqa: E402
from ocdrive_agents.data.dataset import MANIFEST_NAME  # noqa: E402
from ocdrive_agents.evaluation.records import TIMING_KEYS  # noqa: E402
from ocdrive_agents.evaluation.rollout import main as rollout_main  # noqa: E402

TINY = ["--frames", "144", "--episode-s", "2", "--image-size", "32x48", "--seed", "5", "--workers", "2", "-q"]
"""Six episodes of 24 frames in six shards."""
EVAL = ["--expert-pid", "--locations", "urban/test-2,highway/test-0", "--rollouts", "2", "--minutes", "0.05",
        "--workers", "2", "--no-report", "--video", "-q"]
"""Four short rollouts of a driver without a checkpoint (two scenes), with a video of each location."""
RAY = ["--backend", "ray"]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One quiet local Ray instance of two CPUs for the module, shut down at the end."""
    backends.connect(backends.Backend("ray"), 2)
    yield
    ray.shutdown()




def manifest(directory: Path) -> dict:
    doc = json.loads((directory / MANIFEST_NAME).read_text())
    doc.pop("last_run")
    doc.pop("command_line")       # names its own --out
    return doc


def untimed(out: Path) -> str:
    doc = json.loads((out / "metrics.json").read_text())
    for r in doc["rollouts"]:
        for k in TIMING_KEYS:
            r.pop(k)
    return json.dumps(doc, sort_keys=True)


@pytest.fixture(scope="module")
def local_collection(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "local"
    assert collect_main([*TINY, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("extra", [[], ["--ray-results-to-driver"]], ids=["shared-folder", "results-to-driver"])
def test_ray_collection_equals_the_local_one(local_collection, tmp_path, extra):
    out = tmp_path / "ray"
    assert collect_main([*TINY, *RAY, *extra, "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in local_collection.iterdir())
    assert manifest(out) == manifest(local_collection)
    got, want = dataset_arrays(out), dataset_arrays(local_collection)
    assert got.keys() == want.keys() and all(got[k] == want[k] for k in want)


def test_ray_resumes_a_partial_collection_to_the_same_data(local_collection, tmp_path):
    out = tmp_path / "partial"
    shutil.copytree(local_collection, out)
    (out / "shard-00001.h5").unlink()
    (out / "shard-00004.h5").write_bytes((out / "shard-00004.h5").read_bytes()[:1000])     # cut off
    (out / "shard-00002.h5.tmp").write_bytes(b"half a write")
    assert collect_main([*TINY, *RAY, "--resume", "--out", str(out)]) == 0
    assert manifest(out) == manifest(local_collection)
    got, want = dataset_arrays(out), dataset_arrays(local_collection)
    assert all(got[k] == want[k] for k in want)
    assert not list(out.glob("*.tmp"))


@pytest.fixture(scope="module")
def local_eval(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "local"
    assert rollout_main([*EVAL, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("extra", [[], ["--ray-results-to-driver"]], ids=["shared-folder", "results-to-driver"])
def test_ray_rollouts_give_the_local_metrics_and_files(local_eval, tmp_path, extra):
    out = tmp_path / "ray"
    assert rollout_main([*EVAL, *RAY, *extra, "--out", str(out)]) == 0
    assert untimed(out) == untimed(local_eval)
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(local_eval)) for p in local_eval.rglob("*") if p.is_file())
    assert any(f.startswith("videos/") for f in files)
    for name in files:
        if name.startswith("frames/"):
            assert (out / name).read_bytes() == (local_eval / name).read_bytes()


def test_ray_finishes_a_partial_evaluation_to_the_same_metrics(local_eval, tmp_path):
    out = tmp_path / "partial"
    shutil.copytree(local_eval, out)
    for p in sorted((out / "rollouts").glob("*.json"))[:2]:
        p.unlink()
    (out / "metrics.json").unlink()
    assert rollout_main([*EVAL, *RAY, "--out", str(out)]) == 0
    assert untimed(out) == untimed(local_eval)


def test_ray_rollouts_read_a_relative_checkpoint_from_the_command_folder(tmp_path, monkeypatch):
    """Ray's workers do not work in the driver's folder (on a cluster each node's in the folder its
    `ray start` ran in; here the module's instance was started before the chdir): a relative
    --checkpoint (or runs/<name>) is read from the command's folder, as on the local backend."""
    from ocdrive_agents.drivers import default_checkpoint

    shutil.copytree(default_checkpoint("urban", "sparse", "gt"), tmp_path / "ck")
    monkeypatch.chdir(tmp_path)
    args = ["--model", "sparse", "--checkpoint", "ck", "--locations", "urban/test-2", "--rollouts", "2",
            "--minutes", "0.05", "--no-report", "-q"]
    assert rollout_main([*args, "--workers", "1", "--out", "local"]) == 0
    assert rollout_main([*args, "--workers", "2", *RAY, "--out", "ray"]) == 0
    assert untimed(tmp_path / "ray") == untimed(tmp_path / "local")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_ray_address_that_does_not_answer_is_one_line(tmp_path, capsys):
    ray.shutdown()                   # a fresh connection is tried; the module's instance comes back after
    try:
        rc = collect_main([*TINY, *RAY, "--ray-address", f"127.0.0.1:{_free_port()}", "--out", str(tmp_path / "x")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1 and "cannot reach the Ray cluster at 127.0.0.1:" in err[0], err
    finally:
        backends.connect(backends.Backend("ray"), 2)


def test_without_an_address_a_local_instance_is_started_even_where_ray_address_names_a_cluster(monkeypatch):
    """--backend ray without --ray-address starts its own instance of --workers CPUs, also where
    RAY_ADDRESS is set or a `ray start` cluster runs on this machine: ray.init() alone joins those
    (and then refuses num_cpus, so the command failed)."""
    ray.shutdown()
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{_free_port()}")
    try:
        backends.connect(backends.Backend("ray"), 2)
        assert ray.cluster_resources()["CPU"] == 2
    finally:
        monkeypatch.delenv("RAY_ADDRESS")
        if not ray.is_initialized():
            backends.connect(backends.Backend("ray"), 2)


def test_where_each_ray_task_ran_is_recorded():
    before = len(backends.placements())
    assert sorted(backends.map_unordered(math.sqrt, [1, 4, 16], backends.Backend("ray"), 2)) == [1.0, 2.0, 4.0]
    placed = backends.placements()[before:]
    node = ray.get_runtime_context().get_node_id()
    assert len(placed) == 3 and {p.node_id for p in placed} == {node} and {p.task for p in placed} == {"math.sqrt"}
    assert all(p.ip and p.pid > 0 for p in placed)
    list(backends.map_unordered(math.sqrt, [1, 4], backends.LOCAL, 1))
    assert len(backends.placements()) == before + 3          # the local backend records nothing


@pytest.mark.parametrize("args, needle", [
    (["--ray-address", "not an address"], "no Ray address"),
    (["--backend", "local", "--ray-address", "auto"], "need --backend ray"),
    (["--backend", "local", "--ray-results-to-driver"], "need --backend ray"),
])
def test_bad_ray_flags_are_usage_errors_before_anything_is_written(args, needle, tmp_path, capsys):
    out = tmp_path / "never"
    assert collect_main([*TINY, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()
    assert rollout_main([*EVAL, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_a_task_error_comes_back_as_the_same_exception():
    def jobs():
        yield from (1, -1, 4)

    got = []
    with pytest.raises(ValueError, match="math domain error"):
        for x in backends.map_unordered(math.sqrt, jobs(), backends.Backend("ray"), 1):
            got.append(x)
    assert got == [1.0]
    assert sorted(backends.map_unordered(math.sqrt, [1, 4, 16], backends.Backend("ray"), 2)) == [1.0, 2.0, 4.0]
    assert sorted(backends.map_unordered(math.sqrt, [1, 4, 16], backends.LOCAL, 1)) == [1.0, 2.0, 4.0]
