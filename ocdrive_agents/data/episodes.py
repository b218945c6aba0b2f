"""Drive one demonstration episode and return it as arrays: the unit of dataset collection.

An episode starts at a random training location (``location="train"``), is driven by the
privileged expert (:mod:`ocdrive_env.expert`) with periodic noise injection
(:mod:`ocdrive_agents.data.noise`), and records per frame the camera, both box streams, the
speed, the route command the frame's observation carried (``command``, an index of
:data:`~ocdrive_env.spec.COMMANDS`), the expert's label and commands, the noise flags, the pose,
the time, collisions, the env's reward of the step that led to the frame (``reward``, 0 at the
first frame), the future speeds and the expert's relevant object (:data:`FRAME_FIELDS`:
``relevant_id``, its first agent id or -1, and ``gt_relevant`` / ``noisy_relevant``, 1 on the box
rows of each stream that show it; :func:`relevance_columns`). Datasets collected before route
commands (or relevant objects) existed have no ``command`` (or ``relevant_*``) columns; they still
open, and say so (:attr:`~ocdrive_agents.data.dataset.Dataset.has_commands`,
:attr:`~ocdrive_agents.data.dataset.Dataset.has_relevance`). The expert's *clean* command is what is labelled; the
executed command carries the noise.

The episode is the one driving loop (:func:`ocdrive_agents.driving.drive`) with the
:class:`Demonstrator` at the wheel and an :class:`EpisodeRecorder`; DAgger's mixture episode
(:mod:`ocdrive_agents.dagger.mixture`) records through the same recorder.

Everything is a function of the :class:`EpisodeSpec`: the same spec gives the same arrays, bit
for bit, in any process.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ocdrive_env.control import N_ACTIONS
from ocdrive_env.envs import OCDriveEnv, step_reward
from ocdrive_env.expert import Expert, ExpertConfig, discretise, world_of
from ocdrive_env.spec import ENV_SCENES, IMAGE_SIZE, MAX_BOXES, seconds_for

from ocdrive_agents.data.noise import NoiseConfig, NoiseInjector
from ocdrive_agents.driving import Hooks, SeparateCollisions, command_of, drive

FUTURE_FRAMES = 4            # 1/3 s at 12 Hz: the horizon of the future-speed targets
PROGRESS_EVERY = 48          # frames between two progress reports (4 s at 12 Hz)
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
    "command": ("uint8", ()),
    "label": ("uint8", ()),
    "expert_command": ("float32", (3,)),
    "executed_command": ("float32", (3,)),
    "noise": ("bool", ()),
    "after_noise": ("bool", ()),
    "pose": ("float64", (3,)),
    "time_s": ("float32", ()),
    "collision": ("bool", ()),
    "reward": ("float32", ()),
    "future_speed": ("float32", (2,)),
    "relevant_id": ("int64", ()),
    "gt_relevant": ("uint8", ("K",)),
    "noisy_relevant": ("uint8", ("K",)),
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
    image_size: tuple[int, int] = IMAGE_SIZE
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


def episode_seconds(frames: int) -> float:
    """The env's ``episode_s`` for an episode of ``frames`` recorded frames: the future-speed
    horizon and two frames of margin beyond them, at least one second."""
    return max(seconds_for(frames + FUTURE_FRAMES + 2), 1.0)


def make_env(spec: EpisodeSpec) -> OCDriveEnv:
    """An environment for :func:`drive_episode` (continuous actions, ground-truth boxes observed;
    both streams are recorded)."""
    return OCDriveEnv(scene=ENV_SCENES[spec.env_id], location=spec.location, boxes="gt", action_mode="continuous",
                      image_size=tuple(spec.image_size), episode_s=episode_seconds(spec.frames))


def fits(env: OCDriveEnv, env_id: str, image_size: tuple[int, int]) -> bool:
    """Whether ``env`` drives the scene of ``env_id`` with a camera of ``image_size`` (so an env
    can be reused across the episodes of one dataset)."""
    return env.world_config.scene == ENV_SCENES[env_id] and \
        (env.camera_config.height_px, env.camera_config.width_px) == tuple(image_size)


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
    """Store what frame ``t`` shows: the image, both box streams, the speed, the route command,
    pose, time and whether the ego is in a collision (the driver's fields are the caller's)."""
    world = env.world
    out["image"][t] = obs["image"]
    for prefix, st in env.box_streams().items():
        out[f"{prefix}_boxes"][t] = st["boxes"]
        out[f"{prefix}_box_mask"][t] = st["box_mask"]
        out[f"{prefix}_box_class"][t] = st["box_class"]
        out[f"{prefix}_box_score"][t] = st["box_score"]
    out["speed"][t] = world.ego.speed
    out["command"][t] = obs["command"][0]
    out["pose"][t] = pose
    out["time_s"][t] = world.time_s
    out["collision"][t] = info["collision"] != "none"
    out["reward"][t] = step_reward(info["distance_m"], info["new_collision"], info["offroad"], env.world_config.dt)


def relevance_columns(env: OCDriveEnv, ids) -> dict[str, np.ndarray | int]:
    """The relevance fields of the current frame for the expert's relevant object ``ids`` (agent
    ids, :attr:`~ocdrive_env.expert.config.ExpertState.relevant`): ``relevant_id`` (the first, or
    -1), ``gt_relevant`` and ``noisy_relevant`` (``uint8[K]``, 1 on the rows showing it;
    :meth:`~ocdrive_env.envs.OCDriveEnv.relevant_rows`)."""
    ids = tuple(ids)
    rows = env.relevant_rows(ids)
    return {"relevant_id": int(ids[0]) if ids else -1, "gt_relevant": rows["gt"].astype(np.uint8),
            "noisy_relevant": rows["noisy"].astype(np.uint8)}


class EpisodeRecorder(Hooks):
    """Records an episode as :func:`~ocdrive_agents.driving.drive` drives it: the poses of
    ``frames + FUTURE_FRAMES`` frames (the future speeds look ahead) and, for the first ``frames``,
    what :func:`record_frame` stores plus the driver's columns (:meth:`columns`, a subclass's).

    ``progress`` (optional) is called with the number of frames recorded since its last call.
    """

    def __init__(self, env: OCDriveEnv, frames: int, fields: dict | None = None, progress=None) -> None:
        self.env, self.T = env, int(frames)
        self.out = new_frames(env, self.T, fields)
        self.poses = np.zeros((self.T + FUTURE_FRAMES, 3))
        self.progress, self.pending = progress, 0

    def columns(self, t: int, obs: dict, info: dict, action, command: np.ndarray, driver_acted: bool) -> dict:
        """The driver's fields of frame ``t`` (name -> value)."""
        return {}

    def record(self, t, obs, info, action, command, driver_acted) -> None:
        e = world_of(self.env).ego
        self.poses[t] = (e.x, e.y, e.heading)
        if t >= self.T:
            return
        record_frame(self.out, t, self.env, obs, info, self.poses[t])
        for name, value in self.columns(t, obs, info, action, command, driver_acted).items():
            self.out[name][t] = value
        self.pending += 1
        if self.progress is not None and self.pending >= PROGRESS_EVERY:
            self.progress(self.pending)
            self.pending = 0

    def finish(self) -> dict[str, np.ndarray]:
        """The recorded frames, with the future speeds (after the last frame is driven)."""
        if self.progress is not None and self.pending:
            self.progress(self.pending)
            self.pending = 0
        self.out["future_speed"] = future_speeds(self.poses, world_of(self.env).config.dt, FUTURE_FRAMES)
        assert self.out["label"].max(initial=0) < N_ACTIONS
        return self.out


def episode_attrs(env: OCDriveEnv, env_id: str, index: int, seed: int, frames: int, driver: str) -> dict:
    """The per-episode values of a recorded episode (after it was driven)."""
    world = world_of(env)
    return {"index": int(index), "seed": int(seed), "env_id": env_id, "scene": ENV_SCENES[env_id],
            "location": world.location.name, "location_seed": int(world.location.seed),
            "time_of_day_h": float(world.time_of_day_h), "frames": int(frames), "driver": driver}


class Demonstrator:
    """The expert as a demonstration driver (a :class:`~ocdrive_agents.drivers.Driver`): its
    continuous command (``discrete=False``) or its discretised label through the shared PID
    (``discrete=True``), with the noise of ``noise`` injected. After each ``act`` the clean
    ``command``, its ``label`` and the noise flags ``noisy``/``after`` are those of the frame."""

    action_mode = "continuous"

    def __init__(self, expert: ExpertConfig, noise: NoiseConfig, discrete: bool) -> None:
        self.config, self.noise_config, self.discrete = expert, noise, discrete
        self.expert = Expert(expert)
        self.noise: NoiseInjector | None = None
        self.command, self.label, self.noisy, self.after = None, 0, False, False

    def reset(self, env, seed: int | None = None) -> None:
        self.expert.reset(env, seed=seed)
        self.noise = NoiseInjector(self.noise_config, dt=world_of(env).config.dt, seed=int(seed or 0) ^ 0x0015E)

    def act(self, obs, env) -> np.ndarray:
        w = world_of(env)
        self.command = self.expert.act(obs, env)
        self.label = discretise(self.command, w.ego.speed, w.config.speed_limit, self.config)
        base = command_of(env, self.label) if self.discrete else np.asarray(self.command, dtype=np.float64)
        executed, self.noisy, self.after = self.noise.apply(base)
        return executed


class _DemoRecorder(EpisodeRecorder):
    def __init__(self, env: OCDriveEnv, frames: int, progress, demonstrator: Demonstrator) -> None:
        super().__init__(env, frames, progress=progress)
        self.demonstrator = demonstrator

    def columns(self, t, obs, info, action, command, driver_acted) -> dict:
        d = self.demonstrator
        return {"label": d.label, "expert_command": d.command, "executed_command": command, "noise": d.noisy,
                "after_noise": d.after, **relevance_columns(self.env, d.expert.last.relevant)}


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
    if not fits(env, spec.env_id, spec.image_size):
        raise ValueError(f"env of scene {env.world_config.scene} at {env.camera_config.height_px}x"
                         f"{env.camera_config.width_px} cannot drive {spec.env_id} at {spec.image_size}; use make_env(spec)")
    # a reused env drives this spec's location (the world keeps its caches)
    obs, info = env.reset(seed=int(spec.seed),
                          options={"location": spec.location, "episode_s": episode_seconds(spec.frames)})
    demonstrator = Demonstrator(spec.expert, spec.noise, discrete=spec.driver == "expert-pid")
    demonstrator.reset(env, seed=int(spec.seed))
    recorder = _DemoRecorder(env, spec.frames, progress, demonstrator)
    # the expert is near-perfect but not perfect: after a collision separate the bodies and drive on
    drive(env, demonstrator, spec.frames + FUTURE_FRAMES, obs, info, [recorder, SeparateCollisions(env, observe=False)])
    attrs = episode_attrs(env, spec.env_id, spec.index, spec.seed, spec.frames, spec.driver)
    return Episode(frames=recorder.finish(), attrs=attrs)
