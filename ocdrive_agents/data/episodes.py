"""Drive one demonstration episode and return it as arrays: the unit of dataset collection.

An episode starts at a random training location (``location="train"``), is driven by the
privileged expert (:mod:`ocdrive_env.expert`) with periodic noise injection
(:mod:`ocdrive_agents.noise`), and records per frame everything DESIGN.md section 2 lists. The
expert's *clean* command is what is labelled; the executed command carries the noise.

Everything is a function of the :class:`EpisodeSpec`: the same spec gives the same arrays, bit
for bit, in any process.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ocdrive_env.control import N_ACTIONS
from ocdrive_env.envs import MAX_BOXES, OCDriveEnv
from ocdrive_env.locations import parse_location

from ocdrive_env.expert import Expert, ExpertConfig, discretise
from ocdrive_agents.data.noise import NoiseConfig, NoiseInjector

ENV_SCENES = {"OCDrive-Urban-v0": "urban", "OCDrive-Highway-v0": "highway"}
FUTURE_FRAMES = 4            # 1/3 s at 12 Hz: the horizon of the future-speed targets
DRIVERS = ("expert", "expert-pid")

# name -> (dtype, per-frame shape; "H", "W" are the image size, K the box slots)
FRAME_FIELDS: dict[str, tuple[str, tuple]] = {
    "image": ("uint8", ("H", "W", 3)),
    "gt_boxes": ("float32", ("K", 4)),
    "gt_box_mask": ("uint8", ("K",)),
    "gt_box_class": ("uint8", ("K",)),
    "gt_box_score": ("float32", ("K",)),
    "noisy_boxes": ("float32", ("K", 4)),
    "noisy_box_mask": ("uint8", ("K",)),
    "noisy_box_class": ("uint8", ("K",)),
    "noisy_box_score": ("float32", ("K",)),
    "speed": ("float32", ()),
    "label": ("uint8", ()),
    "expert_command": ("float32", (3,)),
    "executed_command": ("float32", (3,)),
    "noise": ("bool", ()),
    "after_noise": ("bool", ()),
    "pose": ("float64", (3,)),
    "time_s": ("float32", ()),
    "collision": ("bool", ()),
    "future_speed": ("float32", (2,)),
}


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines one episode.

    Attributes:
        env_id: ``"OCDrive-Urban-v0"`` or ``"OCDrive-Highway-v0"``.
        index: global episode index in the dataset.
        seed: the episode seed (location, traffic, detector noise, injected noise all follow from it).
        frames: frames recorded (at 12 Hz).
        image_size: ``(height, width)`` of the camera.
        driver: ``"expert"`` (continuous commands) or ``"expert-pid"`` (the discretised expert
            label executed by the shared PID controller).
        noise: the noise-injection schedule.
        location: ``"train"`` (a random training location per episode) or a fixed location.
    """

    env_id: str
    index: int
    seed: int
    frames: int
    image_size: tuple[int, int] = (96, 160)
    driver: str = "expert"
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    location: str = "train"
    expert: ExpertConfig = field(default_factory=ExpertConfig)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Episode:
    """One recorded episode: ``frames`` maps each name of :data:`FRAME_FIELDS` to an array of
    ``frames`` rows; ``attrs`` holds the per-episode values (index, seed, location, ...)."""

    frames: dict[str, np.ndarray]
    attrs: dict

    def __len__(self) -> int:
        return len(self.frames["label"])


def make_env(spec: EpisodeSpec) -> OCDriveEnv:
    scene = ENV_SCENES[spec.env_id]
    episode_s = (spec.frames + FUTURE_FRAMES + 2) / 12.0
    return OCDriveEnv(scene=scene, location=spec.location, boxes="gt", action_mode="continuous",
                      image_size=tuple(spec.image_size), episode_s=max(episode_s, 1.0))


def future_speeds(pose: np.ndarray, dt: float, horizon: int = FUTURE_FRAMES) -> np.ndarray:
    """Mean linear speed (m/s) and angular speed (rad/s, counter-clockwise) over the next
    ``horizon`` frames, from a logged trajectory ``pose[T + horizon, 3]`` (x, y, heading);
    returns ``float32[T, 2]``."""
    pose = np.asarray(pose, dtype=np.float64)
    T = len(pose) - horizon
    if T <= 0:
        return np.zeros((0, 2), np.float32)
    step = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1]))
    cum = np.concatenate([[0.0], np.cumsum(step)])
    dist = cum[horizon:horizon + T] - cum[:T]
    dh = np.diff(pose[:, 2])
    dh = (dh + np.pi) % (2 * np.pi) - np.pi
    cum_h = np.concatenate([[0.0], np.cumsum(dh)])
    turn = cum_h[horizon:horizon + T] - cum_h[:T]
    span = horizon * dt
    return np.stack([dist / span, turn / span], axis=1).astype(np.float32)


def new_frames(env: OCDriveEnv, T: int, fields: dict | None = None) -> dict[str, np.ndarray]:
    """Zeroed arrays of ``T`` rows for every field of ``fields`` (default :data:`FRAME_FIELDS`)."""
    h, w = env.camera_config.height_px, env.camera_config.width_px
    return {name: np.zeros((T,) + tuple({"H": h, "W": w, "K": MAX_BOXES}.get(d, d) for d in shape), dtype)
            for name, (dtype, shape) in (fields or FRAME_FIELDS).items()}


def record_frame(out: dict, t: int, env: OCDriveEnv, obs: dict, info: dict, pose) -> None:
    """Store what frame ``t`` shows: the image, both box streams, the speed, pose, time and
    whether the ego is in a collision (the driver's fields are the caller's)."""
    world = env.world
    out["image"][t] = obs["image"]
    for prefix, st in env.box_streams().items():
        out[f"{prefix}_boxes"][t] = st["boxes"]
        out[f"{prefix}_box_mask"][t] = st["box_mask"]
        out[f"{prefix}_box_class"][t] = st["box_class"]
        out[f"{prefix}_box_score"][t] = st["box_score"]
    out["speed"][t] = world.ego.speed
    out["pose"][t] = pose
    out["time_s"][t] = world.time_s
    out["collision"][t] = info["collision"] != "none"


def drive_episode(spec: EpisodeSpec, progress=None, env: OCDriveEnv | None = None) -> Episode:
    """Drive and record one episode.

    Args:
        spec: what to drive.
        progress: optional callable, called with the number of frames recorded since the last call.
        env: an environment made by :func:`make_env` for the same env id and image size, reused
            across episodes to keep its caches warm (optional).
    """
    if spec.driver not in DRIVERS:
        raise ValueError(f"driver={spec.driver!r} is not valid; choose one of {list(DRIVERS)}")
    env = env or make_env(spec)
    if env.world_config.scene != ENV_SCENES[spec.env_id] or \
            (env.camera_config.height_px, env.camera_config.width_px) != tuple(spec.image_size):
        raise ValueError(f"env of scene {env.world_config.scene} at {env.camera_config.height_px}x"
                         f"{env.camera_config.width_px} cannot drive {spec.env_id} at {spec.image_size}; use make_env(spec)")
    # a reused env drives this spec's location (the world keeps its caches)
    env.location_spec = env.world.location_spec = parse_location(env.world_config.scene, spec.location)
    env.episode_s = max((spec.frames + FUTURE_FRAMES + 2) / 12.0, 1.0)
    obs, info = env.reset(seed=int(spec.seed))
    world = env.world
    expert = Expert(spec.expert)
    expert.reset(env, seed=int(spec.seed))
    noise = NoiseInjector(spec.noise, dt=world.config.dt, seed=int(spec.seed) ^ 0x0015E)
    T, H = spec.frames, FUTURE_FRAMES
    out = new_frames(env, T)
    poses = np.zeros((T + H, 3))
    pending = 0
    for t in range(T + H):
        e = world.ego
        poses[t] = (e.x, e.y, e.heading)
        command = expert.act(obs, env)
        label = discretise(command, e.speed, world.config.speed_limit, spec.expert)
        if spec.driver == "expert-pid":
            base = np.asarray(env.pid(label, e.speed, e.yaw_rate), dtype=np.float64)
        else:
            base = np.asarray(command, dtype=np.float64)
        executed, noisy, after = noise.apply(base)
        if t < T:
            record_frame(out, t, env, obs, info, poses[t])
            out["label"][t] = label
            out["expert_command"][t] = command
            out["executed_command"][t] = executed
            out["noise"][t] = noisy
            out["after_noise"][t] = after
            pending += 1
            if progress is not None and pending >= 48:
                progress(pending)
                pending = 0
        obs, _, _, _, info = env.step(executed.astype(np.float32))
        if info["new_collision"]:
            # the expert is near-perfect but not perfect: separate the bodies and drive on
            world.clear_collision()
    if progress is not None and pending:
        progress(pending)
    out["future_speed"] = future_speeds(poses, world.config.dt, H)
    assert out["label"].max(initial=0) < N_ACTIONS
    attrs = {"index": int(spec.index), "seed": int(spec.seed), "env_id": spec.env_id,
             "scene": ENV_SCENES[spec.env_id], "location": world.location.name,
             "location_seed": int(world.location.seed), "time_of_day_h": float(world.time_of_day_h),
             "frames": int(T), "driver": spec.driver}
    return Episode(frames=out, attrs=attrs)
