"""The one driving loop: every episode the package drives goes through :func:`drive`.

One frame of :func:`drive` is, in this order:

1. ``choose``: each hook may take the wheel for this frame (closed-loop evaluation's expert
   take-over, DAgger's beta coin) by returning an action; otherwise the driver acts;
2. the action becomes the executed command (:func:`command_of`: an ``int`` through the shared
   PID controller, a ``(throttle, steer, brake)`` as given);
3. ``record``: each hook sees the frame before the step (the observation, the action, the
   command and whether the driver acted);
4. the car steps;
5. ``stepped``: each hook sees the result and may change what the next frame starts from
   (count incidents, separate a collision, observe again).

Demonstrations (:func:`ocdrive_agents.data.episodes.drive_episode`), DAgger mixtures
(:func:`ocdrive_agents.dagger.mixture.drive_mixture_episode`), closed-loop rollouts
(:func:`ocdrive_agents.evaluation.protocol.run_rollout`) and the expert quality benchmark
(:func:`ocdrive_agents.evaluation.quality.measure`) are each this loop plus their own hooks.
See ``docs/architecture.md`` for where the loop sits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ocdrive_env.control import SoftAction
from ocdrive_env.expert import world_of


class Hooks:
    """Per-frame callbacks of :func:`drive`; each method does nothing here, a hook overrides the
    ones it needs. ``t`` counts frames from 0; ``obs`` and ``info`` are what the frame starts from
    (``None`` for a camera-less car)."""

    def choose(self, t: int, obs: Any, info: Any):
        """An action to execute instead of the driver's this frame, or ``None`` to let it drive."""
        return None

    def record(self, t: int, obs: Any, info: Any, action, command: np.ndarray, driver_acted: bool) -> None:
        """See frame ``t`` before the step: ``action`` (the driver's or a hook's), ``command``
        (``float64[3]``, what is executed) and whether the driver acted."""

    def stepped(self, t: int, obs: Any, info: Any) -> tuple[Any, Any]:
        """See the result of the step; returns the ``(obs, info)`` the next frame starts from."""
        return obs, info


def command_of(env, action) -> np.ndarray:
    """The executed ``(throttle, steer, brake)`` (``float64[3]``) of a driver's ``action``: an
    ``int`` goes through ``env.pid`` (the shared PID controller) at the ego's current speed and
    yaw rate, a :class:`~ocdrive_env.control.SoftAction` (an ``int`` that carries its curvature)
    as it is, so that the PID steers its curvature; anything else is taken as the command itself."""
    if isinstance(action, (int, np.integer)):
        e = world_of(env).ego
        return np.asarray(env.pid(action if isinstance(action, SoftAction) else int(action), e.speed, e.yaw_rate),
                          dtype=np.float64)
    return np.asarray(action, dtype=np.float64)


def env_step(env) -> Callable[[np.ndarray], tuple[dict, dict]]:
    """The step of a Gymnasium OCDrive env (continuous actions) for :func:`drive`: the command
    goes in as ``float32``, the env's action space, and ``(obs, info)`` comes back."""
    def step(command: np.ndarray) -> tuple[dict, dict]:
        obs, _, _, _, info = env.step(command.astype(np.float32))
        return obs, info
    return step


@dataclass
class Seat:
    """One episode of :func:`drive_together`: what :func:`drive` takes for one (``env``, its
    ``driver``, ``frames``, the ``(obs, info)`` it starts from, its ``hooks`` and ``step``), and
    where its ``(obs, info)`` stand as it is driven."""

    env: Any
    driver: Any
    frames: int
    obs: Any
    info: Any
    hooks: Sequence[Hooks] = ()
    step: Callable[[np.ndarray], tuple[Any, Any]] | None = None


def act_together(drivers: Sequence, observations: Sequence, envs: Sequence) -> list:
    """Each driver's action on its observation and env: one call of the first driver's
    ``act_together(drivers, observations, envs)`` where it has one (a
    :class:`~ocdrive_agents.drivers.PolicyDriver`: one batched forward pass, the same actions as
    its ``act`` frame by frame), else each driver's ``act``."""
    together = getattr(drivers[0], "act_together", None) if len(drivers) > 1 else None
    if together is not None:
        return list(together(list(drivers), list(observations), list(envs)))
    return [d.act(o, e) for d, o, e in zip(drivers, observations, envs)]


def drive(env, driver, frames: int, obs: Any, info: Any, hooks: Sequence[Hooks] = (),
          step: Callable[[np.ndarray], tuple[Any, Any]] | None = None) -> tuple[Any, Any]:
    """Drive ``frames`` frames from ``(obs, info)`` (what ``env.reset`` gave; ``driver.reset``
    is the caller's, as the episode seed is) and return the last ``(obs, info)``.

    Args:
        env: what the driver is handed (``driver.act(obs, env)``); it has a ``pid`` and a world
            (:func:`~ocdrive_env.expert.world_of`): an :class:`~ocdrive_env.envs.OCDriveEnv` or a
            camera-less adapter over a bare ``World``.
        driver: any :class:`~ocdrive_agents.drivers.Driver`.
        frames: how many frames.
        hooks: called every frame in their order (see the module docstring). Every hook's
            ``choose`` is called every frame; the first action offered takes the wheel.
        step: ``step(command) -> (obs, info)``; default :func:`env_step` of ``env``.
    """
    seat = Seat(env, driver, int(frames), obs, info, hooks, step)
    drive_together([seat])
    return seat.obs, seat.info


def drive_together(seats: Sequence[Seat]) -> None:
    """:func:`drive` for several episodes at once, frame by frame: each frame, every seat's hooks
    choose, then the drivers of the seats no hook took over act together (:func:`act_together`:
    one batched forward pass of a policy), then each seat records, steps and sees its result, as
    :func:`drive` does. A seat stops after its own ``frames``; its ``obs`` and ``info`` are then
    its last. The seats share nothing but the drivers' forward pass (each its own env, hooks and
    random streams), so each episode is the one :func:`drive` drives alone, frame for frame,
    where the driver's ``act_together`` gives its ``act``'s actions (a policy's does, bit for
    bit: :class:`~ocdrive_agents.drivers.PolicyDriver`)."""
    steps = [s.step or env_step(s.env) for s in seats]
    for t in range(max((s.frames for s in seats), default=0)):
        now = [i for i, s in enumerate(seats) if t < s.frames]
        actions: dict[int, Any] = {}
        for i in now:
            s, action = seats[i], None
            for hook in s.hooks:
                offered = hook.choose(t, s.obs, s.info)
                if action is None:
                    action = offered
            actions[i] = action
        acting = [i for i in now if actions[i] is None]
        if acting:
            acted = act_together([seats[i].driver for i in acting], [seats[i].obs for i in acting],
                                 [seats[i].env for i in acting])
            actions.update(zip(acting, acted))
        for i in now:
            s, action = seats[i], actions[i]
            driver_acted = i in acting
            command = command_of(s.env, action)
            for hook in s.hooks:
                hook.record(t, s.obs, s.info, action, command, driver_acted)
            obs, info = steps[i](command)
            for hook in s.hooks:
                obs, info = hook.stepped(t, obs, info)
            s.obs, s.info = obs, info


class SeparateCollisions(Hooks):
    """On the frame a collision starts, separate the bodies and drive on
    (:meth:`~ocdrive_env.envs.OCDriveEnv.separate_collision`); with ``observe`` the next frame
    starts from the new observation of the separated state, else from the step's."""

    def __init__(self, env, observe: bool) -> None:
        self.env, self.observe = env, observe

    def stepped(self, t: int, obs: Any, info: Any) -> tuple[Any, Any]:
        if info["new_collision"]:
            fresh = self.env.separate_collision(observe=self.observe)
            if fresh is not None:
                return fresh
        return obs, info


__all__ = ["Hooks", "Seat", "command_of", "env_step", "act_together", "drive", "drive_together", "SeparateCollisions"]
