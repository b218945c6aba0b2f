"""The dataset storage layer: shards written from real episodes read back exactly, manifests,
validation of damaged datasets, the lazy reader (fields, batches, workers), splits and flags."""

import json
import pickle
import shutil

import h5py
import numpy as np
import pytest

from ocdrive_agents.data.dataset import DatasetError, open_dataset, read_manifest
from ocdrive_agents.data.manifest import write_manifest
from ocdrive_agents.data.shards import EXTRA_FIELDS, SCHEMA_VERSION, ShardWriter, shard_name
from ocdrive_agents.data.shards import add_columns, check_shard, copy_shard, rewrite_shard
from ocdrive_agents.data.episodes import FRAME_FIELDS, EpisodeSpec, drive_episode, make_env
from ocdrive_agents.data.noise import NoiseConfig
from ocdrive_env.errors import OCDriveError

SIZE = (48, 80)
LENGTHS = (60, 72, 84)          # three short episodes, 216 frames
GROUPS = ((0, 1), (2,))         # shard 0: episodes 0 and 1, shard 1: episode 2


@pytest.fixture(scope="module")
def episodes():
    """Real episodes from the expert, with an impulse every 2 s so some frames are flagged."""
    noise = NoiseConfig(every_s=2.0, duration_min_s=0.5, duration_max_s=1.0)
    specs = [EpisodeSpec("OCDrive-Urban-v0", index=i, seed=1000 + i, frames=n, image_size=SIZE, noise=noise)
             for i, n in enumerate(LENGTHS)]
    env = make_env(specs[0])
    return [drive_episode(s, env=env) for s in specs]


def write_dataset(directory, episodes, complete=True):
    directory.mkdir(parents=True, exist_ok=True)
    shards = []
    for k, group in enumerate(GROUPS):
        with ShardWriter(directory / shard_name(k), attrs={"env_id": "OCDrive-Urban-v0"}) as w:
            for i in group:
                w.write(episodes[i])
        shards.append({"file": shard_name(k), "frames": w.n_frames, "episodes": w.n_episodes,
                       "first_episode": group[0]})
    frames = sum(s["frames"] for s in shards)
    write_manifest(directory, {"kind": "collection", "env_id": "OCDrive-Urban-v0", "scene": "urban",
                               "image_size": list(SIZE), "frames_requested": frames, "n_frames": frames,
                               "n_episodes": len(episodes), "n_shards": len(shards), "shards": shards,
                               "complete": complete})
    return directory


@pytest.fixture(scope="module")
def dataset_dir(episodes, tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "data", episodes)


@pytest.fixture
def copy_dir(dataset_dir, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(dataset_dir, target)
    return target


def expected_columns(episodes):
    cols = {k: np.concatenate([e.frames[k] for e in episodes]) for k in episodes[0].frames}
    cols["episode"] = np.concatenate([np.full(len(e), e.attrs["index"]) for e in episodes])
    cols["frame_in_episode"] = np.concatenate([np.arange(len(e)) for e in episodes])
    cols["location_seed"] = np.concatenate([np.full(len(e), e.attrs["location_seed"]) for e in episodes])
    cols["time_of_day_h"] = np.concatenate([np.full(len(e), e.attrs["time_of_day_h"], np.float32) for e in episodes])
    return cols


# ------------------------------------------------------------------------------- round trip
def test_every_field_round_trips_exactly(episodes, dataset_dir):
    ds = open_dataset(dataset_dir)
    want = expected_columns(episodes)
    assert len(ds) == sum(LENGTHS)
    assert set(ds.field_info) == set(FRAME_FIELDS) | set(EXTRA_FIELDS)
    for name, (dtype, _) in FRAME_FIELDS.items():
        assert ds.field_info[name][0] == np.dtype(dtype), name
    assert ds.field_info["image"][1] == SIZE + (3,)
    got = ds.get(np.arange(len(ds)))
    for name, arr in want.items():
        assert got[name].dtype == ds.field_info[name][0]
        np.testing.assert_array_equal(got[name], arr.astype(got[name].dtype), err_msg=name)
    # single frames, negative index, and a shuffled batch with a repeat
    for i in (0, 59, 60, 131, 132, -1):
        item = ds[i]
        assert set(item) == set(want)
        for name, arr in want.items():
            np.testing.assert_array_equal(item[name], arr[i], err_msg=f"{name}[{i}]")
    order = np.random.default_rng(0).permutation(len(ds))
    order = np.concatenate([order, order[:5]])
    batch = ds.get(order, fields=["image", "label", "noisy_boxes"])
    assert set(batch) == {"image", "label", "noisy_boxes"}
    for name in batch:
        np.testing.assert_array_equal(batch[name], want[name][order], err_msg=name)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_episodes_table_and_shard_layout(episodes, dataset_dir):
    ds = open_dataset(dataset_dir)
    table = ds.episodes
    assert list(table["index"]) == [0, 1, 2]
    assert list(table["length"]) == list(LENGTHS)
    assert list(table["start"]) == [0, 60, 132]
    assert list(table["shard"]) == [0, 0, 1]
    for row, ep in zip(table, episodes):
        for key in ("seed", "location", "location_seed", "driver"):
            assert row[key] == ep.attrs[key], key
        assert row["time_of_day_h"] == pytest.approx(ep.attrs["time_of_day_h"])
    assert all(str(loc).startswith("urban/train-") for loc in table["location"])
    with h5py.File(dataset_dir / shard_name(0), "r") as f:
        assert f.attrs["schema_version"] == SCHEMA_VERSION and f.attrs["complete"]
        assert f.attrs["n_frames"] == 132 and f.attrs["n_episodes"] == 2
        img, lab = f["frames/image"], f["frames/label"]
        assert img.chunks == (1,) + SIZE + (3,) and img.compression == "gzip" and img.maxshape[0] is None
        assert lab.chunks[0] >= 132 and lab.compression == "gzip" and lab.maxshape[0] is None
        assert list(f["episodes/start"][()]) == [0, 60]


def test_every_stored_array_is_checksummed(dataset_dir):
    """Each chunk of a frame field carries Fletcher-32, each episodes column a SHA-256 of its values;
    verify_shard reads them all and finds what check_shard finds."""
    from ocdrive_agents.data.shards import CHECKSUM_ATTR, EPISODE_COLUMNS, column_digest, verify_shard

    path = dataset_dir / shard_name(0)
    with h5py.File(path, "r") as f:
        assert all(ds.fletcher32 for ds in f["frames"].values())
        assert set(f["episodes"]) == set(EPISODE_COLUMNS)
        for name, ds in f["episodes"].items():
            assert ds.attrs[CHECKSUM_ATTR] == column_digest(name, ds[()], EPISODE_COLUMNS[name]), name
    full, header = verify_shard(path, 132, 2), check_shard(path, 132, 2)
    assert full["attrs"] == header["attrs"] and full["layout"] == header["layout"]
    np.testing.assert_array_equal(full["episodes"]["seed"], [1000, 1001])


def test_a_failed_shard_never_looks_complete(episodes, tmp_path):
    path = tmp_path / "shard-00000.h5"
    with pytest.raises(RuntimeError):
        with ShardWriter(path) as w:
            w.write(episodes[0])
            raise RuntimeError("worker died")
    assert not path.exists()
    with h5py.File(str(path) + ".tmp", "r") as f:
        assert not f.attrs["complete"]
    # an episode whose fields do not match the shard's is refused with a DatasetError
    w = ShardWriter(tmp_path / "shard-00001.h5")
    w.write(episodes[0])
    bad = type(episodes[0])({k: v for k, v in episodes[1].frames.items() if k != "image"}, episodes[1].attrs)
    with pytest.raises(DatasetError, match="fields"):
        w.write(bad)
    w.abort(remove=True)
    assert not (tmp_path / "shard-00001.h5.tmp").exists() and not (tmp_path / "shard-00001.h5").exists()


def test_manifest_round_trip_is_atomic(tmp_path):
    write_manifest(tmp_path, {"env_id": "OCDrive-Urban-v0", "shards": [], "complete": False, "seed": 7})
    m = read_manifest(tmp_path)
    assert m["schema_version"] == SCHEMA_VERSION and m["seed"] == 7 and m["complete"] is False
    assert m["package_version"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


# ------------------------------------------------------------------------------- the reader
def test_split_by_episode_covers_everything_and_never_shares(dataset_dir):
    ds = open_dataset(dataset_dir)
    episode = ds.column("episode")
    for seed in range(4):
        train, val = ds.split(val_fraction=0.34, seed=seed, drop_flagged=False)
        assert len(np.intersect1d(train, val)) == 0
        np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(len(ds)))
        assert set(episode[train]).isdisjoint(episode[val])
        assert len(set(episode[val])) == 1                   # round(0.34 * 3) episodes
        # whole episodes: every frame of a validation episode is in validation
        for e in set(episode[val]):
            assert np.all(np.isin(np.flatnonzero(episode == e), val))
    a, b = ds.split(0.34, seed=1), ds.split(0.34, seed=1)
    np.testing.assert_array_equal(a[0], b[0])
    with pytest.raises(DatasetError):
        ds.split(val_fraction=1.5)


def test_drop_flagged_drops_noise_and_after_noise_frames(episodes, dataset_dir):
    ds = open_dataset(dataset_dir)
    want = expected_columns(episodes)
    flagged = want["noise"] | want["after_noise"]
    assert want["noise"].sum() > 0 and want["after_noise"].sum() > 0, "the episodes should contain noise"
    train, val = ds.split(0.34, seed=0)                       # drop_flagged=True by default
    kept = np.sort(np.concatenate([train, val]))
    np.testing.assert_array_equal(kept, np.flatnonzero(~flagged))
    got = ds.get(kept, fields=["noise", "after_noise"])
    assert not got["noise"].any() and not got["after_noise"].any()
    np.testing.assert_array_equal(ds.indices(drop_flagged=True), np.flatnonzero(~flagged))
    np.testing.assert_array_equal(ds.flagged(), flagged)


def test_field_subset(dataset_dir):
    ds = open_dataset(dataset_dir, fields=["label", "gt_boxes", "gt_box_mask", "speed"])
    assert set(ds[5]) == {"label", "gt_boxes", "gt_box_mask", "speed"}
    small = ds.with_fields(["label"])
    assert set(small[5]) == {"label"} and small[5]["label"] == ds[5]["label"]
    with pytest.raises(DatasetError, match="not in the dataset"):
        open_dataset(dataset_dir, fields=["lidar"])
    with pytest.raises(DatasetError, match="not in the dataset") as err:
        open_dataset(dataset_dir, fields=["lidar"])
    assert "perception.label" not in str(err.value)
    with pytest.raises(DatasetError, match=r"added by python -m ocdrive_agents\.perception\.label --data ") as err:
        open_dataset(dataset_dir, fields=["label", "detector_boxes"])   # a dataset the detector never labelled
    assert "\n" not in str(err.value)


def test_a_labelling_stopped_half_way_says_to_finish_it(dataset_dir, tmp_path):
    from ocdrive_agents.perception.label import DETECTOR_FIELDS

    half = tmp_path / "half"
    shutil.copytree(dataset_dir, half)
    shards = [half / s["file"] for s in read_manifest(half)["shards"]]
    assert len(shards) >= 2
    with h5py.File(shards[0], "r") as f:
        n, k = f["frames/gt_boxes"].shape[:2]
    add_columns(shards[0], {name: np.zeros((n, k, *shape[1:]), dtype) for name, (dtype, shape) in DETECTOR_FIELDS.items()})
    with pytest.raises(DatasetError, match=rf"some shards only .*perception\.label --data {half}$") as err:
        open_dataset(half)
    assert "\n" not in str(err.value) and "collect it again" not in str(err.value)


def test_dataset_survives_pickle_and_dataloader_workers(episodes, dataset_dir):
    torch = pytest.importorskip("torch")
    ds = open_dataset(dataset_dir, fields=["image", "label", "episode"])
    ds[0]                                     # the parent holds open handles before the fork
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone[7]["image"], ds[7]["image"])
    train, _ = ds.split(0.34, seed=0, drop_flagged=False)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, train), batch_size=32, num_workers=2)
    labels, eps = [], []
    for batch in loader:
        assert batch["image"].shape[1:] == SIZE + (3,)
        labels.append(batch["label"].numpy())
        eps.append(batch["episode"].numpy())
    want = expected_columns(episodes)
    np.testing.assert_array_equal(np.concatenate(labels), want["label"][train])
    np.testing.assert_array_equal(np.concatenate(eps), want["episode"][train])


# ---------------------------------------------------------------------- rewriting shards
def test_a_copied_shard_gets_columns_and_the_source_is_untouched(episodes, dataset_dir, tmp_path):
    src = dataset_dir / shard_name(0)                  # episodes 0 and 1: 132 frames
    before = src.read_bytes()
    tag = np.arange(132, dtype=np.int32)[::-1].copy()
    dst = copy_shard(src, tmp_path / shard_name(0), {"round": np.array(3, np.int16), "tag": tag}, attrs={"round": 3})
    assert src.read_bytes() == before and dst == tmp_path / shard_name(0)
    assert not list(tmp_path.glob("*.tmp"))
    assert check_shard(dst, 132, 2)["n_frames"] == 132
    want = expected_columns(episodes[:2])
    with h5py.File(dst, "r") as f:
        rnd = f["frames/round"]
        assert rnd.dtype == np.int16 and (rnd[()] == 3).all() and rnd.fletcher32 and rnd.maxshape == (None,)
        np.testing.assert_array_equal(f["frames/tag"][()], tag)
        np.testing.assert_array_equal(f["frames/label"][()], want["label"])
        assert f.attrs["round"] == 3 and f.attrs["env_id"] == "OCDrive-Urban-v0"
    add_columns(dst, {"round": np.array(4, np.int16)})                 # replaced in place
    with h5py.File(dst, "r") as f:
        assert (f["frames/round"][()] == 4).all()
    with pytest.raises(DatasetError, match="5 rows.*132 frames"):
        add_columns(dst, {"bad": np.zeros(5)})


def test_a_rewritten_shard_keeps_a_prefix_of_the_episodes_named(episodes, dataset_dir, tmp_path):
    src = copy_shard(dataset_dir / shard_name(0), tmp_path / shard_name(0), {"round": np.array(2, np.int16)})
    out = rewrite_shard(src, tmp_path / shard_name(5), {1: 72, 0: 10, 7: 3})
    info = check_shard(out, 82, 2)
    assert list(info["episodes"]["index"]) == [0, 1] and list(info["episodes"]["length"]) == [10, 72]
    assert list(info["episodes"]["location"]) == [episodes[0].attrs["location"], episodes[1].attrs["location"]]
    want = expected_columns(episodes[:2])
    rows = np.r_[0:10, 60:132]
    with h5py.File(out, "r") as f:
        assert set(f["frames"]) == set(want) | {"round"} and f.attrs["env_id"] == "OCDrive-Urban-v0"
        for name in ("image", "label", "frame_in_episode", "episode", "time_of_day_h"):
            np.testing.assert_array_equal(f["frames"][name][()], want[name][rows].astype(f["frames"][name].dtype), name)
        assert (f["frames/round"][()] == 2).all()
    assert rewrite_shard(src, tmp_path / shard_name(6), {0: 0}) is None and not (tmp_path / shard_name(6)).exists()


# ---------------------------------------------------------------------- damaged datasets
def test_truncated_shard_is_detected(copy_dir):
    path = copy_dir / shard_name(1)
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) // 2, 64):
        path.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match=r"shard-00001\.h5 is truncated or corrupt.*--resume"):
            open_dataset(copy_dir)


def test_corrupt_chunk_is_detected_on_read(copy_dir):
    path = copy_dir / shard_name(0)
    with h5py.File(path, "r") as f:
        info = f["frames/image"].id.get_chunk_info(10)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(b"\x00\xff" * 8)
    ds = open_dataset(copy_dir)               # the header is fine
    with pytest.raises(DatasetError, match="corrupt"):
        ds[10]["image"]
    np.testing.assert_array_equal(ds[11]["label"], ds.get([11])["label"][0])   # other frames still read


def test_missing_shard_is_detected(copy_dir):
    (copy_dir / shard_name(1)).unlink()
    with pytest.raises(DatasetError, match=r"shard-00001\.h5 is missing"):
        open_dataset(copy_dir)


def test_other_schema_version_is_rejected(copy_dir):
    m = json.loads((copy_dir / "manifest.json").read_text())
    m["schema_version"] = SCHEMA_VERSION + 1
    (copy_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="schema version 2") as err:
        open_dataset(copy_dir)
    assert isinstance(err.value, OCDriveError) and "\n" not in str(err.value)


def test_unfinished_or_inconsistent_manifests_are_rejected(copy_dir, tmp_path):
    mpath = copy_dir / "manifest.json"
    good = json.loads(mpath.read_text())
    mpath.write_text(json.dumps({**good, "complete": False}))
    with pytest.raises(DatasetError, match="unfinished collection.*--resume"):
        open_dataset(copy_dir)
    shards = [dict(s) for s in good["shards"]]
    shards[1]["frames"] += 1
    mpath.write_text(json.dumps({**good, "shards": shards}))
    with pytest.raises(DatasetError, match="n_frames=216, its shard list adds up to 217"):
        open_dataset(copy_dir)
    mpath.write_text(json.dumps({**good, "shards": shards, "n_frames": 217, "frames_requested": 217}))
    with pytest.raises(DatasetError, match="has 84 frames, the manifest says 85"):
        open_dataset(copy_dir)
    mpath.write_text("{not json")
    with pytest.raises(DatasetError, match="cannot be read"):
        open_dataset(copy_dir)
    mpath.unlink()
    with pytest.raises(DatasetError, match="no manifest.json"):
        open_dataset(copy_dir)
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
