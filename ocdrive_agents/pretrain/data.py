"""Labelled frames for pretraining: the expert drives, the camera renders each kept frame with its labels.

``python -m ocdrive_agents.pretrain collect --env OCDrive-Urban-v0 --frames 6000 --seed 1 --out DIR``
drives episodes of the expert (with the collection's default noise, so that the car is sometimes
off its line) on the *training* locations, and keeps one frame every ``--every`` steps: its image
and its per-pixel classes (:mod:`ocdrive_env.sensors.labels`), re-rendered by a camera of the same
config from the world's state (the image is the env's, pixel for pixel). Episode ``i`` is seeded
with ``episode_seed(seed, i)`` (as ``collect``'s) and written to ``DIR/episode-<i>.npz``
(``image uint8[n, H, W, 3]``, ``labels uint8[n, H, W]``, ``depth float16[n, H, W]``: the
camera-frame depth in metres, clipped at :data:`~ocdrive_env.sensors.depth.DEPTH_FAR_M`) in one
atomic rename, so an interrupted collection run again with the same flags keeps the finished
episodes and drives the rest. ``DIR/manifest.json`` records the settings, the command and the
fields. Collections made before depth was recorded have no ``depth``: they still load for
class-only training, and asking them for depth is a one-line error.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ocdrive_env.expert import ExpertConfig
from ocdrive_env.sensors.camera import Camera
from ocdrive_env.sensors.depth import DEPTH_FAR_M
from ocdrive_env.sensors.labels import CLASS_NAMES
from ocdrive_env.spec import ENV_SCENES, FRAME_HZ

from ocdrive_agents.cli import COMMAND_LINE_KEY, recorded_command_line
from ocdrive_agents.data.collect import episode_seed
from ocdrive_agents.data.episodes import Demonstrator
from ocdrive_agents.data.noise import NoiseConfig
from ocdrive_agents.files import atomic_write, write_json
from ocdrive_agents.training.config import TrainError

MANIFEST = "manifest.json"
FIELDS = ("image", "labels", "depth")


@dataclass(frozen=True)
class LabelSettings:
    """What a labelled collection is (``manifest.json``; a rerun into the same folder must match)."""

    env_id: str = "OCDrive-Urban-v0"
    frames: int = 6000
    """frames kept in all"""
    seed: int = 1
    every: int = 6
    """steps between kept frames (12 Hz: 6 is one frame every half second)"""
    episode_frames: int = 50
    """frames kept per episode (an episode ends early if the env ends it)"""

    def __post_init__(self) -> None:
        if self.env_id not in ENV_SCENES:
            raise TrainError(f"env {self.env_id!r} is not one of {', '.join(ENV_SCENES)}")
        for name in ("frames", "every", "episode_frames"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise TrainError(f"{name}={getattr(self, name)!r} must be a whole number >= 1")

    @property
    def episodes(self) -> int:
        return -(-self.frames // self.episode_frames)

    def command(self, out: Path) -> str:
        """Deprecated: the old name of :meth:`command_line`."""
        import warnings

        warnings.warn("LabelSettings.command() is deprecated: it is LabelSettings.command_line() now",
                      DeprecationWarning, stacklevel=2)
        return self.command_line(out)

    def command_line(self, out: Path) -> str:
        """The command line that collects these labelled frames into ``out`` (the manifest's ``command_line``)."""
        return (f"python -m ocdrive_agents.pretrain collect --env {self.env_id} --frames {self.frames} "
                f"--seed {self.seed} --every {self.every} --episode-frames {self.episode_frames} --out {out}")


def episode_path(out: Path, index: int) -> Path:
    return out / f"episode-{index:05d}.npz"


def drive_labelled(settings: LabelSettings, index: int, frames: int) -> dict[str, np.ndarray]:
    """One episode: ``frames`` kept frames' ``image``, ``labels`` and ``depth`` (fewer if the env ends it)."""
    from ocdrive_env.envs import OCDriveEnv

    seed = episode_seed(settings.seed, index)
    steps = frames * settings.every
    env = OCDriveEnv(scene=ENV_SCENES[settings.env_id], location="train", boxes="gt", action_mode="continuous",
                     episode_s=steps / FRAME_HZ + 1.0)
    obs, _ = env.reset(seed=seed)
    driver = Demonstrator(ExpertConfig(), NoiseConfig(), discrete=False)
    driver.reset(env, seed=seed)
    camera = Camera(env.world.scene, env.camera_config)
    images, labels, depth = [], [], []
    for t in range(steps):
        if t % settings.every == settings.every - 1:
            w, e = env.world, env.world.ego
            frame = camera.render(e.x, e.y, e.heading, w.agents(), w.time_of_day_h, labels=True, depth=True)
            images.append(frame.image)
            labels.append(frame.labels)
            depth.append(frame.depth)
        obs, _, terminated, truncated, _ = env.step(driver.act(obs, env))
        if terminated or truncated:
            break
    env.close()
    H, W = env.camera_config.height_px, env.camera_config.width_px
    return {"image": np.asarray(images, np.uint8).reshape(-1, H, W, 3),
            "labels": np.asarray(labels, np.uint8).reshape(-1, H, W),
            "depth": np.asarray(depth, np.float16).reshape(-1, H, W)}   # float16: 0.06 m steps at 80 m


def _save(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with path.open("wb") as fh:             # a file object: numpy would add .npz to a path
        np.savez_compressed(fh, **arrays)


def collect_labelled(settings: LabelSettings, out: str | Path, echo: Callable[[str], object] = print) -> int:
    """Drive the episodes of ``settings`` not yet in ``out``; returns the frames in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"settings": asdict(settings), "classes": list(CLASS_NAMES), "fields": list(FIELDS),
              "depth_far_m": DEPTH_FAR_M, COMMAND_LINE_KEY: settings.command_line(out)}
    man = out / MANIFEST
    if man.exists():
        old = json.loads(man.read_text())
        if old.get("settings") != record["settings"]:
            raise TrainError(f"{out} holds a labelled collection of other settings ({recorded_command_line(old)}); "
                             "use the same flags or another --out")
        if "depth" not in old.get("fields", ()) and any(out.glob("episode-*.npz")):
            raise TrainError(f"{out} holds a labelled collection made before depth was recorded; its episodes "
                             "have no depth: collect into another --out")
    write_json(man, record)
    total = 0
    for i in range(settings.episodes):
        n = min(settings.episode_frames, settings.frames - i * settings.episode_frames)
        path = episode_path(out, i)
        if not path.exists():
            ep = drive_labelled(settings, i, n)
            atomic_write(path, lambda tmp, ep=ep: _save(tmp, ep))
            echo(f"episode {i + 1}/{settings.episodes}: {len(ep['image'])} frames -> {path}")
        with np.load(path) as z:
            total += len(z["labels"])
    return total


def load_labelled(dirs: list[Path], depth: bool = False) -> tuple[np.ndarray, ...]:
    """Every frame of the collections ``dirs``: ``image uint8[N, H, W, 3]``, ``labels uint8[N, H, W]``
    and the index of the episode each frame came from ``int64[N]`` (numbered across the folders);
    with ``depth`` a fourth array, ``depth float16[N, H, W]`` (metres), and a one-line
    :class:`TrainError` for a collection made before depth was recorded."""
    images, labels, episode, depths = [], [], [], []
    k = 0
    for d in dirs:
        d = Path(d)
        files = sorted(d.glob("episode-*.npz"))
        if not (d / MANIFEST).is_file() or not files:
            raise TrainError(f"{d} is not a labelled collection (no {MANIFEST} or no episode-*.npz); "
                             "make one with python -m ocdrive_agents.pretrain collect")
        for f in files:
            try:
                with np.load(f) as z:
                    im, lab = z["image"], z["labels"]
                    dep = z["depth"] if depth and "depth" in z.files else None
            except (OSError, ValueError, KeyError) as exc:
                raise TrainError(f"{f} is damaged ({str(exc).splitlines()[0]}); delete it and collect again") from None
            if depth:
                if dep is None:
                    raise TrainError(f"{d} has no depth (collected before depth was recorded, {f.name}); train on it "
                                     "with --depth-weight 0, or collect it again with python -m ocdrive_agents.pretrain "
                                     "collect into another --out")
                depths.append(dep)
            images.append(im)
            labels.append(lab)
            episode.append(np.full(len(lab), k, np.int64))
            k += 1
    out = (np.concatenate(images), np.concatenate(labels), np.concatenate(episode))
    return (*out, np.concatenate(depths)) if depth else out


__all__ = ["LabelSettings", "MANIFEST", "FIELDS", "collect_labelled", "drive_labelled", "load_labelled", "episode_path"]
