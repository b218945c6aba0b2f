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

import copy
import os
import warnings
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


FORWARD_ROWS = 8
"""The rows of every forward pass a :class:`PolicyDriver` runs: one frame or up to this many
frames of episodes driven together (:func:`~ocdrive_agents.driving.drive_together`), padded to
exactly this many rows, so that a frame's logits do not depend on how many episodes are driven
together. A batched pass on a CPU is not batch-invariant (oneDNN and BLAS choose their kernels by
shape: a frame's logits at batch 1 and in a batch of 8 differ by about 1e-6, every frame), but at
one fixed shape a frame's row gives the same bits whatever its place in the batch and whatever the
other rows hold (measured for the six models at 4, 8 and 16 rows on the development CPU; at 2 rows
it does not hold). See ``docs/evaluation.md``, "Batched rollouts"."""


class PolicyDriver:
    """A trained policy as a :class:`Driver`: greedy action on the env's observation (with the
    route command and the speed where the model reads them). A model executed otherwise than by
    the argmax at the PID's corners (its config's ``lateral`` is ``expected`` or ``hybrid``, or
    its ``corner_accel`` > 0) returns a :class:`~ocdrive_env.control.SoftAction` of its softmax
    (:func:`~ocdrive_env.control.soft_action` at the corner of the current speed). A model whose
    config's ``drop_top`` is k > 0 is run twice a frame: once to rank the boxes, then without its
    k boxes of highest weight (:func:`top_boxes`), and acts on the second run. ``last`` holds
    the output acted on in the last frame (weights, attention; batch dimension 1).

    Every forward pass has :data:`FORWARD_ROWS` rows (the frame, then padding) and the head's
    fixed-shape path (:attr:`~ocdrive_agents.policies.heads.Head.fixed_shape`: every box row
    is aligned, so no shape depends on the box count): :meth:`act_together` drives the frames of
    several episodes in one pass with the same bits as :meth:`act` one at a time. ``rows``:
    another fixed shape (a rollout's numbers are those of its shape)."""

    action_mode = "discrete"

    def __init__(self, model, rows: int = FORWARD_ROWS) -> None:
        import torch

        if int(rows) < 1:
            raise OCDriveError(f"rows={rows!r}: a forward pass needs at least one row")
        self.model = model.eval()
        self.torch = torch
        self.rows = int(rows)
        self.head = copy.copy(model.head)        # a plain object: its layers stay the model's
        self.head.fixed_shape = True
        self.last = None
        self._together = {"checked": False, "exact": True}     # shared by twin(): the batch check

    def reset(self, env, seed: int | None = None) -> None:
        self.last = None

    def twin(self) -> "PolicyDriver":
        """Another driver of the same model (weights, rows, head shared; its own ``last``), for
        one more episode driven together with this one's (:meth:`act_together`)."""
        other = copy.copy(self)
        other.last = None
        return other

    def act(self, obs, env):
        return self._act([self], [obs], [env])[0]

    def act_together(self, drivers: list, observations: list, envs: list) -> list:
        """The actions of ``drivers`` (this one's twins, :meth:`twin`), each on its observation
        and env, from forward passes of :attr:`rows` frames each: the same actions, bit for bit,
        as each driver's :meth:`act` (and each driver's ``last``).

        The first call with more than one frame also drives each frame alone and compares the
        logits (``torch.equal``); where a CPU's kernels give a frame's row other bits in a batch
        than alone, a warning says so and every later frame is driven alone (as exact, slower).
        A driver that is not a twin of this one acts by its own :meth:`act`."""
        mine = [isinstance(d, PolicyDriver) and d.model is self.model and d.head is self.head for d in drivers]
        if not all(mine):
            return [d.act(o, e) for d, o, e in zip(drivers, observations, envs)]
        state = self._together
        if len(drivers) > 1 and not state["checked"]:
            state["checked"] = True
            together = self._act(drivers, observations, envs, keep=False)
            alone = [self._act([d], [o], [e], keep=False)[0] for d, o, e in zip(drivers, observations, envs)]
            if not all(self.torch.equal(a, b) for a, b in zip(together, alone)):
                state["exact"] = False
                warnings.warn("this CPU's kernels give a frame other logits in a batch than alone: the "
                              "episodes are driven one forward pass each (same results, slower)", stacklevel=2)
        if not state["exact"]:
            return [d._act([d], [o], [e])[0] for d, o, e in zip(drivers, observations, envs)]
        return self._act(drivers, observations, envs)

    def _inputs(self, observations: list, n: int) -> tuple:
        """The model's inputs of ``observations`` padded to ``n`` rows (zeros, no box)."""
        t = self.torch
        first = observations[0]

        def stack(key, dtype=None):
            rows = [np.asarray(o[key]) for o in observations]
            out = np.zeros((n,) + rows[0].shape, dtype=dtype or rows[0].dtype)
            out[:len(rows)] = rows
            return out

        boxes = stack("boxes")
        mask = stack("box_mask", np.bool_)
        command = None if first.get("command") is None else t.from_numpy(stack("command"))
        return t.from_numpy(stack("image")), boxes, mask, t.from_numpy(stack("speed")), command

    def _forward(self, image, boxes: np.ndarray, mask: np.ndarray, speed, command):
        from ocdrive_agents.policies.policy import PolicyOutput

        t, m = self.torch, self.model
        x, h = m.encode(image, t.from_numpy(boxes), t.from_numpy(mask), speed, head=self.head, command=command)
        return PolicyOutput(logits=m.action_logits(m.dropout(x), command), offline_logits=None, weights=h.weights,
                            kept=h.kept, attention=h.attention, features=x)

    def _act(self, drivers: list, observations: list, envs: list, keep: bool = True) -> list:
        """Actions (``keep``; else the logits acted on) of the frames, :attr:`rows` at a time."""
        t, cfg, out = self.torch, self.model.config, []
        for lo in range(0, len(observations), self.rows):
            obs = observations[lo:lo + self.rows]
            image, boxes, mask, speed, command = self._inputs(obs, self.rows)
            with t.no_grad():
                res = self._forward(image, boxes, mask, speed, command)
                if cfg.drop_top > 0 and res.weights is not None:
                    mask = mask & ~top_boxes(res.weights.numpy(), mask, boxes, cfg.drop_top)
                    res = self._forward(image, boxes, mask, speed, command)
            for i, (d, o, e) in enumerate(zip(drivers[lo:lo + self.rows], obs, envs[lo:lo + self.rows])):
                if not keep:
                    out.append(res.logits[i])
                    continue
                d.last = res._make(None if v is None else v[i:i + 1] for v in res)
                out.append(self._action(res.logits[i], o, e))
        return out

    def _action(self, logits, obs, env):
        cfg = self.model.config
        if cfg.lateral == "argmax" and cfg.corner_accel == 0:
            return int(logits.argmax())
        kappa = corner_curvature(float(obs["speed"][0]), env.pid.cfg.turn_radius_m, cfg.corner_accel)
        return soft_action(self.torch.softmax(logits.double(), 0).numpy(), 1.0 / float(kappa), cfg.lateral)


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
    if trained is not None and trained != boxes and net.config.reads_boxes and not allow_other_boxes:
        raise OCDriveError(f"checkpoint {path} was trained on {trained} boxes, not {boxes}; evaluate it with "
                           f"--boxes {trained}, or pass --any-boxes (allow_other_boxes=True) to drive it on {boxes} boxes")
    return PolicyDriver(net)
