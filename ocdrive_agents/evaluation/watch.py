"""``python -m ocdrive_agents.rollout --model sparse --watch``: watch a driver drive one rollout,
live, in a window.

The rollout is the evaluation's own (:func:`~ocdrive_agents.evaluation.protocol.run_rollout`: the
intervention protocol, the expert taking over after an incident) on the first location of
``--locations``, for ``--minutes``, with the seed the evaluation gives its rollout 0 there
(:func:`rollout_seed`), driven in this process (no worker pool) and shown at the env's frame
rate, 12 frames a second (real time). Nothing is written.

Each frame of the window (:func:`watch_frame`) is the camera as the policy saw it, drawn by the
same code as the evaluation's videos
(:func:`~ocdrive_agents.evaluation.report.frames.draw_attention_frame`): every real box outlined
in the colour of its selector weight, the boxes the policy selected (the top-k a sparse head
kept; for a dense head its k largest weights, :func:`~ocdrive_agents.drivers.top_boxes`) thick
and labelled with their weight, the others dashed, a pixel-attention model's map laid over the
image; below it the chosen action (name and 3 x 3 grid) and the speed, and an "EXPERT" banner
while the protocol's expert drives. Beside it, the top-down map around the car
(:meth:`~ocdrive_env.envs.OCDriveEnv.top_down`). Closing the window, or Ctrl-C, ends the rollout
(exit 0).

A machine without a display is refused before the model is loaded, in one line (exit 1).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from ocdrive_env.locations import location_arg
from ocdrive_env.spec import FRAME_HZ
from ocdrive_env.viewer import Viewer

from ocdrive_agents.drivers import camera_size, load_agent
from ocdrive_agents.evaluation.protocol import Protocol, run_rollout
from ocdrive_agents.evaluation.report.frames import draw_attention_frame, model_view

SCALE = 3
"""How many times the camera image is magnified in the window."""


class WindowClosed(Exception):
    """The watch window was closed: the rollout stops there."""


def rollout_seed(seed: int, location_index: int = 0, k: int = 0) -> int:
    """The seed an evaluation with ``--seed seed`` gives rollout ``k`` of its ``location_index``-th
    location (:func:`~ocdrive_agents.evaluation.rollout.run_evaluation`'s plan)."""
    return int(np.random.SeedSequence([seed, location_index, k]).generate_state(1)[0])


def watch_frame(env, obs: dict, agent, action, intervened: bool, caption: str = "") -> np.ndarray:
    """One frame of the window, ``uint8 [H, W, 3]`` RGB: the policy's view of ``obs`` (boxes by
    selector weight, the selected ones labelled, ``action`` and the speed below; "EXPERT" when
    ``intervened``) beside the top-down map of ``env`` (an :class:`~ocdrive_env.envs.OCDriveEnv`),
    with ``caption`` written on the map."""
    weights, kept, attention = model_view(agent, obs, intervened)
    act = int(action) if isinstance(action, (int, np.integer)) else None
    view = draw_attention_frame(obs["image"], obs["boxes"], obs["box_mask"], weights=weights, kept=kept,
                                attention=attention, action=act, scale=SCALE, intervened=intervened,
                                speed=float(obs["speed"][0]))
    top = env.top_down(view.shape[0])
    if caption:
        cv2.putText(top, caption, (4, top.shape[0] - 6), cv2.FONT_HERSHEY_PLAIN, 0.9, (255, 255, 255), 1)
    return np.concatenate([view, top], axis=1)


class Watcher:
    """``on_frame`` of a rollout that shows every frame (:func:`watch_frame`) in ``viewer``;
    raises :class:`WindowClosed` once the window is closed."""

    def __init__(self, viewer: Viewer, agent, location: str) -> None:
        self.viewer, self.agent, self.location = viewer, agent, location

    def __call__(self, env, obs, action, intervened) -> None:
        caption = f"{self.location}  {env.world.time_s:5.1f} s"
        if not self.viewer.show(watch_frame(env, obs, self.agent, action, intervened, caption)):
            raise WindowClosed


def watch(model: str, scene: str, location: str, boxes: str = "gt", minutes: float = Protocol().minutes,
          checkpoint=None, seed: int = 0, any_boxes: bool = False, viewer: Viewer | None = None,
          echo=print) -> dict | None:
    """Drive one rollout of ``model`` (a model or reference driver name, from ``checkpoint`` or the
    default one) on ``scene``'s ``location`` (a location name such as ``urban/test-0``) in a
    window (``viewer``, default a new one at the env's frame rate), as the module docstring says;
    returns the rollout's record, or ``None`` when the window was closed (or Ctrl-C pressed) before its end. ``echo``
    is given a line before and one after. Raises :class:`~ocdrive_env.errors.OCDriveError` (one
    line) without a display or a usable checkpoint."""
    viewer = viewer or Viewer(f"OCDrive: {model} on {location}", fps=FRAME_HZ, what="--watch",
                              instead="record the rollouts with --video instead")
    try:
        agent = load_agent(model, checkpoint, scene, boxes, allow_other_boxes=any_boxes)
        rollout = rollout_seed(seed)
        echo(f"watching {model} on {boxes} boxes at {location} for {minutes:g} min (seed {rollout}, rollout 0 of "
             f"--seed {seed}); close the window (or Ctrl-C) to stop")
        t0 = time.perf_counter()
        try:
            rec = run_rollout(agent, scene, location_arg(location), boxes, rollout, Protocol(rollouts=1, minutes=minutes),
                              on_frame=Watcher(viewer, agent, location), image_size=camera_size(agent))
        except (WindowClosed, KeyboardInterrupt) as stop:
            why = "window closed" if isinstance(stop, WindowClosed) else "stopped"
            echo(f"{why} after {viewer.frames} frames ({time.perf_counter() - t0:.0f} s)")
            return None
    finally:
        viewer.close()
    inter = sum(rec["interventions"].values())
    echo(f"{rec['distance_m']:.0f} m in {minutes:g} min, {inter} intervention(s) "
         f"({', '.join(f'{k} {v}' for k, v in rec['interventions'].items() if v) or 'none'}), "
         f"{sum(rec['collisions'].values())} collision(s)")
    return rec


__all__ = ["SCALE", "WindowClosed", "rollout_seed", "watch_frame", "Watcher", "watch"]
