"""Drivers: everything that can drive an OCDrive env, behind one small protocol.

A driver is ``reset(env, seed)`` once per episode, then ``act(obs, env)`` every frame, returning
either an ``int`` (one of the 9 discrete actions, executed through the env's shared PID
controller) or a float array ``(throttle, steer, brake)``. The privileged
:class:`~ocdrive_env.expert.Expert` (continuous) is one; so are the expert's discretised action
through the PID (:class:`ExpertPID`, the bound of every learned policy), a constant action
(:class:`ConstantDriver`, the floor) and a trained policy (:class:`PolicyDriver`).

:func:`load_agent` is the one place that turns a name (``expert``, ``expert-pid``,
``straight-fast`` or a model name) and a checkpoint into a driver; rollout, DAgger, the quality
benchmark and the study all use it. :func:`checkpoint_path`, :func:`weights_sha256` and
:func:`camera_size` say which checkpoint a name drives with, what its weights are (by content) and
what camera it sees: what a rollout record names its agent by.
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from ocdrive_env.control import FAST, LATERAL_MODES, STRAIGHT, SoftAction, action_index, corner_curvature, soft_action
from ocdrive_env.errors import OCDriveError
from ocdrive_env.expert import Expert, ExpertConfig, world_of
from ocdrive_env.expert.config import command_curvature, discretise
from ocdrive_env.spec import IMAGE_SIZE

from ocdrive_agents.names import SHIPPED, run_name, shipped_checkpoint  # noqa: F401 (SHIPPED: drivers' public name)


@runtime_checkable
class Driver(Protocol):
    """What every driver (expert, learned policy, baseline) implements.

    ``act`` returns either an ``int`` (one of the 9 discrete actions, executed through the shared
    PID controller) or a float array ``(throttle, steer, brake)``.
    """

    def reset(self, env, seed: int | None = None) -> None: ...

    def act(self, obs: dict, env): ...


class ExpertPID:
    """The expert's discretised action, for the shared PID controller: the upper bound of every
    learned policy (same interface as a learned discrete policy).

    ``lateral="expected"``: the bound of policies executed with soft lateral control (a model
    whose config says ``lateral="expected"``): the label's longitudinal part, steering to the
    expert's own curvature clipped to the PID's corners (a :class:`~ocdrive_env.control.SoftAction`,
    what such a policy executes when it predicts its soft label exactly).
    """

    action_mode = "discrete"

    def __init__(self, config: ExpertConfig = ExpertConfig(), lateral: str = "argmax") -> None:
        if lateral not in LATERAL_MODES:
            raise OCDriveError(f"lateral={lateral!r} is not valid; choose one of {', '.join(LATERAL_MODES)}")
        self.expert = Expert(config)
        self.lateral = lateral

    def reset(self, env, seed: int | None = None) -> None:
        self.expert.reset(env, seed)

    def act(self, obs, env) -> int:
        if self.lateral == "argmax":
            return self.expert.label(env)
        w = world_of(env)
        cmd = self.expert.command(w)
        label = discretise(cmd, w.ego.speed, w.config.speed_limit, self.expert.cfg)
        radius = env.pid.cfg.turn_radius_m
        kappa = float(np.clip(command_curvature(cmd[1]), -1.0 / radius, 1.0 / radius))
        return SoftAction(label, kappa)


class ConstantDriver:
    """Always the same discrete action (default 3, straight-fast): the floor of every table."""

    action_mode = "discrete"

    def __init__(self, action: int = action_index(STRAIGHT, FAST)) -> None:
        self.action = int(action)

    def reset(self, env, seed: int | None = None) -> None:
        pass

    def act(self, obs, env) -> int:
        return self.action


class PolicyDriver:
    """A trained policy as a :class:`Driver`: greedy action on the env's observation (with the
    route command and the speed where the model reads them). A model executed otherwise than by
    the argmax at the PID's corners (its config's ``lateral`` is ``expected`` or ``hybrid``, or
    its ``corner_accel`` > 0) returns a :class:`~ocdrive_env.control.SoftAction` of its softmax
    (:func:`~ocdrive_env.control.soft_action` at the corner of the current speed). A model whose
    config's ``drop_top`` is k > 0 is run twice a frame: once to rank the boxes, then without its
    k boxes of highest weight (:func:`top_boxes`), and acts on the second run. ``last`` holds
    the output acted on in the last frame (weights, attention)."""

    action_mode = "discrete"

    def __init__(self, model) -> None:
        import torch

        self.model = model.eval()
        self.torch = torch
        self.last = None

    def reset(self, env, seed: int | None = None) -> None:
        self.last = None

    def act(self, obs, env) -> int:
        t = self.torch
        command = obs.get("command")
        image, boxes = t.from_numpy(obs["image"][None]), t.from_numpy(obs["boxes"][None])
        mask = obs["box_mask"][None].astype(np.bool_)
        inputs = {"speed": t.from_numpy(obs["speed"][None]),
                  "command": None if command is None else t.from_numpy(np.asarray(command)[None])}
        cfg = self.model.config
        with t.no_grad():
            out = self.model(image, boxes, t.from_numpy(mask), **inputs)
            if cfg.drop_top > 0 and out.weights is not None:
                mask = mask & ~top_boxes(out.weights.numpy(), mask, obs["boxes"][None], cfg.drop_top)
                out = self.model(image, boxes, t.from_numpy(mask), **inputs)
        self.last = out
        if cfg.lateral == "argmax" and cfg.corner_accel == 0:
            return int(out.logits[0].argmax())
        kappa = corner_curvature(float(obs["speed"][0]), env.pid.cfg.turn_radius_m, cfg.corner_accel)
        return soft_action(t.softmax(out.logits[0].double(), 0).numpy(), 1.0 / float(kappa), cfg.lateral)


def top_boxes(weights: np.ndarray, mask: np.ndarray, boxes: np.ndarray, k: int) -> np.ndarray:
    """``bool [B, K]``: the ``k`` real boxes (``mask [B, K]``) of highest ``weights [B, K]`` in
    each frame (all of them where a frame has fewer), ties broken by the larger box (area of
    ``boxes [B, K, 4]`` xyxy), then the lower index: so the heuristic model, whose kept boxes weigh
    the same, ranks them by size. What ``drop_top`` removes and the selection study ranks by."""
    mask = np.asarray(mask, bool)
    weights, boxes = np.asarray(weights, np.float64), np.asarray(boxes, np.float64)
    area = np.clip(boxes[..., 2] - boxes[..., 0], 0, None) * np.clip(boxes[..., 3] - boxes[..., 1], 0, None)
    order = np.lexsort((-area, -np.where(mask, weights, -np.inf)), axis=-1)     # stable: then by index
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(order.shape[-1])[None].repeat(len(order), 0), axis=-1)
    return (rank < int(k)) & mask


def execution(driver: Driver) -> dict | None:
    """How a trained policy's output is executed, where that is not the paper's argmax at the
    PID's own corners on every box (``{"lateral": ..., "corner_accel": ...}`` where those are not
    the paper's, ``"drop_top": k`` where the k top-weighted boxes are dropped); None otherwise."""
    if not isinstance(driver, PolicyDriver):
        return None
    c = driver.model.config
    paper = c.lateral == "argmax" and c.corner_accel == 0
    doc = {} if paper else {"lateral": c.lateral, "corner_accel": c.corner_accel}
    if c.drop_top:
        doc["drop_top"] = c.drop_top
    return doc or None


DEFAULT_IMAGE_SIZE: tuple[int, int] = IMAGE_SIZE
"""The camera ``(height, width)`` of a reference driver (a learned model sees the size it was trained on)."""


def camera_size(driver: Driver) -> tuple[int, int]:
    """The camera ``(height, width)`` ``driver`` is to see: a trained policy's own, else
    :data:`DEFAULT_IMAGE_SIZE`."""
    if isinstance(driver, PolicyDriver):
        h, w = driver.model.config.image_size
        return int(h), int(w)
    return DEFAULT_IMAGE_SIZE


REFERENCE: dict[str, Callable[[], Driver]] = {"expert": Expert, "expert-pid": ExpertPID,
                                              "expert-pid-soft": partial(ExpertPID, lateral="expected"),
                                              "straight-fast": ConstantDriver}
"""The drivers of :data:`~ocdrive_agents.names.REFERENCE_DRIVERS` (no checkpoint), by name."""


def default_checkpoint(scene: str, model: str, boxes: str = "gt") -> Path:
    """``runs/<scene>-<model>-<boxes>`` (your own training run, :func:`~ocdrive_agents.names.run_name`)
    if it exists, else the shipped model of the same name."""
    own = Path("runs") / run_name(scene, model, boxes)
    if own.exists():
        return own
    shipped = shipped_checkpoint(scene, model, boxes)
    return shipped if shipped.exists() else own


def trained_boxes(extra: dict) -> str | None:
    """The box stream a checkpoint was trained on, from the training settings saved with it
    (``extra["train"]["boxes"]``), or ``None`` where it does not say."""
    train = extra.get("train") if isinstance(extra, dict) else None
    boxes = train.get("boxes") if isinstance(train, dict) else None
    return boxes if isinstance(boxes, str) else None


def checkpoint_path(model: str, checkpoint: str | os.PathLike | None, scene: str, boxes: str = "gt") -> Path | None:
    """The checkpoint directory :func:`load_agent` reads for ``model`` (``checkpoint``, else
    :func:`default_checkpoint`), or ``None`` for a reference driver (it has none)."""
    if model in REFERENCE:
        return None
    return Path(checkpoint) if checkpoint else default_checkpoint(scene, model, boxes)


def weights_sha256(checkpoint: str | os.PathLike) -> str:
    """The SHA-256 (hex) of a checkpoint's weights file: the checkpoint by its content, whatever
    directory it sits in."""
    from ocdrive_agents.policies.checkpoint import WEIGHTS_FILE, file_sha256

    return file_sha256(Path(checkpoint) / WEIGHTS_FILE)


def load_agent(model: str, checkpoint: str | os.PathLike | None, scene: str, boxes: str = "gt", *,
               allow_other_boxes: bool = False) -> Driver:
    """The driver called ``model``: a reference driver (:data:`REFERENCE`, no checkpoint), or a
    trained policy from ``checkpoint`` (default :func:`default_checkpoint` of ``scene``,
    ``model``, ``boxes``) as a :class:`PolicyDriver`.

    A checkpoint must hold a ``model`` and, unless ``allow_other_boxes``, have been trained on
    the ``boxes`` stream it is to see (a checkpoint that does not record its stream is accepted).
    Raises :class:`~ocdrive_env.errors.OCDriveError` (one line) otherwise.
    """
    if model in REFERENCE:
        return REFERENCE[model]()
    from ocdrive_agents.policies import load_checkpoint

    path = checkpoint_path(model, checkpoint, scene, boxes)
    if not path.exists():
        raise OCDriveError(f"no checkpoint at {path}; train one with: python -m ocdrive_agents.train --model {model} "
                           f"--data data/{scene} --boxes {boxes} --out {path}   (or pass --checkpoint DIR)")
    net, extra = load_checkpoint(path)
    if net.config.name != model:
        raise OCDriveError(f"checkpoint {path} holds a {net.config.name!r} model, not {model!r}; pass "
                           f"--model {net.config.name} or another --checkpoint")
    trained = trained_boxes(extra)
    if trained is not None and trained != boxes and not allow_other_boxes:
        raise OCDriveError(f"checkpoint {path} was trained on {trained} boxes, not {boxes}; evaluate it with "
                           f"--boxes {trained}, or pass --any-boxes (allow_other_boxes=True) to drive it on {boxes} boxes")
    return PolicyDriver(net)
