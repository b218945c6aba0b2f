"""One DAgger episode: the expert and the learner share the wheel, the expert labels every frame.

Per frame the expert acts with probability ``beta`` (its continuous command), else the learner
(a discrete action through the env's PID, reset at every hand-over from the expert). Every frame
records what a demonstration does plus :data:`DAGGER_FIELDS`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocdrive_env.control import N_ACTIONS
from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import parse_location

from ocdrive_agents.data.episodes import ENV_SCENES, FRAME_FIELDS, FUTURE_FRAMES, Episode, future_speeds, new_frames, record_frame

#: per-frame columns of the aggregate besides FRAME_FIELDS (and the writer's EXTRA_FIELDS)
DAGGER_FIELDS: dict[str, str] = {"round": "int16", "expert_acted": "bool", "learner_action": "int8"}


class DaggerError(OCDriveError):
    """A DAgger run that cannot start or go on; the message says what to do."""


@dataclass(frozen=True)
class MixtureSpec:
    """Everything that determines one DAgger episode (with the learner's weights).

    Attributes:
        env_id: ``"OCDrive-Urban-v0"`` or ``"OCDrive-Highway-v0"``.
        index: global episode index in the aggregate dataset.
        seed: the episode seed (location, traffic, route, detector noise and the who-acts coin).
        frames: frames recorded (at 12 Hz).
        round: the DAgger round.
        beta: probability that the expert acts, drawn afresh every frame.
        image_size: ``(height, width)`` of the camera.
        boxes: the box stream the learner sees (both are recorded).
        location: ``"train"`` (a random training location) or a fixed one.
    """

    env_id: str
    index: int
    seed: int
    frames: int
    round: int
    beta: float
    image_size: tuple[int, int] = (96, 160)
    boxes: str = "gt"
    location: str = "train"


def _episode_s(frames: int) -> float:
    return max((frames + FUTURE_FRAMES + 2) / 12.0, 1.0)


def make_mixture_env(spec: MixtureSpec) -> OCDriveEnv:
    """An environment for :func:`drive_mixture_episode` (continuous actions, expert labels on)."""
    return OCDriveEnv(scene=ENV_SCENES[spec.env_id], location=spec.location, boxes=spec.boxes,
                      action_mode="continuous", image_size=tuple(spec.image_size), episode_s=_episode_s(spec.frames),
                      expert_labels=True)


def after_collision(env: OCDriveEnv, info: dict) -> dict:
    """Separate the bodies (``World.clear_collision``, which may put the ego back on its lane) and
    observe again, so the next frame's observation and expert label are of the state driven on.
    Returns the new observation; ``info``'s expert fields are updated in place."""
    env.world.clear_collision()
    obs = env._observe()
    info.update(env._expert_info())
    return obs


def drive_mixture_episode(spec: MixtureSpec, learner, env: OCDriveEnv | None = None, progress=None) -> Episode:
    """Drive and record one DAgger episode: per frame the expert acts with probability ``beta``
    (its continuous command), else ``learner`` (any :class:`~ocdrive_agents.drivers.Driver`,
    usually :class:`ocdrive_agents.rollout.PolicyDriver`; a discrete action goes through the env's
    PID, which is reset at every hand-over from the expert to the learner).

    Every frame records :data:`~ocdrive_agents.episodes.FRAME_FIELDS` as a demonstration does
    (``label`` and ``expert_command``: the expert's for the state the frame shows, whoever
    acted; ``executed_command``: what was executed; ``noise``/``after_noise`` false) plus
    :data:`DAGGER_FIELDS`. On a collision the bodies are separated and driving goes on.

    Args:
        spec: what to drive.
        learner: the policy being trained.
        env: an env made by :func:`make_mixture_env` for the same env id, image size and boxes,
            reused across episodes (optional).
        progress: optional callable, called with the number of frames recorded since the last call.
    """
    if not 0.0 <= float(spec.beta) <= 1.0:
        raise DaggerError(f"beta={spec.beta!r} is out of range; give a probability in [0, 1]")
    env = env or make_mixture_env(spec)
    if env.world_config.scene != ENV_SCENES[spec.env_id] or \
            (env.camera_config.height_px, env.camera_config.width_px) != tuple(spec.image_size) or \
            env.boxes_mode != spec.boxes or not env.expert_labels or env.action_mode != "continuous":
        raise DaggerError(f"env of scene {env.world_config.scene} at {env.camera_config.height_px}x"
                          f"{env.camera_config.width_px}, boxes {env.boxes_mode} cannot drive {spec.env_id} at "
                          f"{tuple(spec.image_size)}, boxes {spec.boxes}; use make_mixture_env(spec)")
    env.location_spec = env.world.location_spec = parse_location(env.world_config.scene, spec.location)
    env.episode_s = _episode_s(spec.frames)
    obs, info = env.reset(seed=int(spec.seed))
    world = env.world
    learner.reset(env, seed=int(spec.seed))
    coin = np.random.default_rng([int(spec.seed), 0xDA66E4])
    T, H = int(spec.frames), FUTURE_FRAMES
    fields = dict(FRAME_FIELDS)
    fields.update({k: (v, ()) for k, v in DAGGER_FIELDS.items()})
    out = new_frames(env, T, fields)
    poses = np.zeros((T + H, 3))
    learner_driving = False
    pending = 0
    for t in range(T + H):
        e = world.ego
        poses[t] = (e.x, e.y, e.heading)
        command = np.asarray(info["expert_command"], dtype=np.float64)
        label = int(info["expert_action"])
        if coin.random() < spec.beta:
            executed, action = command, -1
            learner_driving = False
        else:
            if not learner_driving:
                env.pid.reset()                 # a hand-over: the PID starts afresh
            act = learner.act(obs, env)
            if isinstance(act, (int, np.integer)):
                action = int(act)
                executed = np.asarray(env.pid(action, e.speed, e.yaw_rate), dtype=np.float64)
            else:
                action, executed = -1, np.asarray(act, dtype=np.float64)
            learner_driving = True
        if t < T:
            record_frame(out, t, env, obs, info, poses[t])
            out["label"][t] = label
            out["expert_command"][t] = command
            out["executed_command"][t] = executed
            out["round"][t] = spec.round
            out["expert_acted"][t] = not learner_driving
            out["learner_action"][t] = action
            pending += 1
            if progress is not None and pending >= 48:
                progress(pending)
                pending = 0
        obs, _, _, _, info = env.step(executed.astype(np.float32))
        if info["new_collision"]:
            obs = after_collision(env, info)
    if progress is not None and pending:
        progress(pending)
    out["future_speed"] = future_speeds(poses, world.config.dt, H)
    assert out["label"].max(initial=0) < N_ACTIONS
    attrs = {"index": int(spec.index), "seed": int(spec.seed), "env_id": spec.env_id,
             "scene": ENV_SCENES[spec.env_id], "location": world.location.name,
             "location_seed": int(world.location.seed), "time_of_day_h": float(world.time_of_day_h),
             "frames": int(T), "driver": f"dagger-round-{spec.round}", "round": int(spec.round),
             "beta": float(spec.beta)}
    return Episode(frames=out, attrs=attrs)
