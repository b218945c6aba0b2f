"""The Gymnasium environments ``OCDrive-Urban-v0`` and ``OCDrive-Highway-v0``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import WorldConfig
from .control import N_ACTIONS, PIDController
from .errors import OCDriveError, check_choice
from .expert import Expert, discretise
from .expert.relevance import relevance_info, rows_showing
from .locations import Location, parse_location
from .sensors import Camera, CameraConfig, DetectorConfig, NoisyDetector, TopDownMap
from .sensors.learned_detector import LearnedDetector, LearnedDetectorConfig
from .sensors.overlay import draw_boxes
from .spec import (BOX_STREAMS, COMMANDS, FRAME_HZ, IMAGE_SIDE_PX, IMAGE_SIZE, MAX_BOXES, NO_COLLISION,
                   RECORDED_BOX_STREAMS)
from .world.infractions import light_info
from .world.scene import KIND_NAMES
from .world.signal_heads import signal_bars
from .world.sim import World

ENV_OPTIONS: dict[str, Any] = {
    "location": "train", "boxes": "gt", "action_mode": "discrete", "image_size": IMAGE_SIZE,
    "n_vehicles": None, "n_pedestrians": None, "speed_limit_kmh": 20.0, "time_of_day_h": None,
    "episode_s": 120.0, "terminate_on_collision": False, "render_mode": None, "detector": None,
    "expert_labels": False,
}
"""The environment's options and their defaults: the constructor's keyword arguments, and the keys
of ``config=``, :meth:`OCDriveEnv.configure` and ``reset(options={"config": ...})``."""
FIXED_OPTIONS = ("render_mode",)
"""Options that cannot change after construction (Gymnasium's wrappers read them once)."""
RESET_OPTIONS = ("location", "episode_s", "config")


def step_reward(progress_m: float, new_collision: bool, offroad: bool, dt: float) -> float:
    """The reward of one step: metres of progress along the road, minus ``COLLISION_PENALTY`` when
    a collision begins and ``OFFROAD_PENALTY_PER_S`` per second off the road (``info`` carries
    the three: ``distance_m``, ``new_collision``, ``offroad``)."""
    return float(progress_m - (COLLISION_PENALTY if new_collision else 0.0)
                 - (OFFROAD_PENALTY_PER_S * dt if offroad else 0.0))


class _Unset:
    """The default of a constructor option that was not given (its value comes from ``config=``
    or :data:`ENV_OPTIONS`)."""

    def __repr__(self) -> str:
        return "<default>"


_UNSET: Any = _Unset()
ACTION_MODES = ("discrete", "continuous")
COLLISION_PENALTY = 10.0
OFFROAD_PENALTY_PER_S = 1.0


class OCDriveEnv(gym.Env):
    """
    ## Description

    Drive a car through a procedural town of intersections with traffic and pedestrians
    (``scene="urban"``) or along a multi-lane highway circuit (``scene="highway"``), seen through
    a front-facing 60 degree camera with ground-truth or noisy-detector boxes around the
    vehicles and pedestrians in view. This is the world of Wang et al., "Deep Object-Centric
    Policies for Autonomous Driving", rebuilt on highway-env instead of GTA V.

    ## Action Space

    ``action_mode="discrete"`` (default): ``Discrete(9)``, lateral {left, straight, right} x
    longitudinal {fast, slow, stop}, ``index = 3 * lateral + longitudinal`` (see
    :mod:`ocdrive_env.control`), executed by the shared PID controller (fast = the speed limit,
    slow = half of it, stop = 0; left/right a 5.5 m turning radius, a tight urban corner).

    ``action_mode="continuous"``: ``Box([0, -1, 0], [1, 1, 1], float32)`` = (throttle, steer,
    brake), steer positive to the right.

    ## Observation Space

    A flat ``Dict`` (Stable-Baselines3's ``MultiInputPolicy`` accepts it); K = 32:

    | key         | space                          | meaning                                        |
    |-------------|--------------------------------|------------------------------------------------|
    | `image`     | Box(0, 255, (H, W, 3), uint8)  | the camera, RGB, default 96 x 160              |
    | `boxes`     | Box(0, [W, H, W, H], (K, 4), float32) | xyxy pixel boxes, zero rows past the last |
    | `box_mask`  | Box(0, 1, (K,), uint8)         | 1 for a real box                               |
    | `box_class` | Box(0, 2, (K,), uint8)         | 0 vehicle, 1 pedestrian, 2 traffic light (0 in padding rows;   |
    |             |                                | ocdrive_env.world.scene.KIND_NAMES)            |
    | `box_score` | Box(0, 1, (K,), float32)       | 1 for ground truth; the detector's confidence  |
    | `speed`     | Box(0, 50, (1,), float32)      | ego speed, m/s                                 |
    | `command`   | Box(0, 3, (1,), uint8)         | route command: 0 follow, 1 left, 2 straight, 3 right |

    ``command`` is the turn the episode's planned route takes at the next intersection, from
    :data:`~ocdrive_env.spec.COMMAND_DISTANCE_M` (30 m) before its stop line and through the box,
    ``follow`` elsewhere and always on the highway (:mod:`ocdrive_env.world.route_plan`; names in
    :data:`~ocdrive_env.spec.COMMANDS`). A uint8 ``Box``, not a ``Discrete``, so that wrappers that
    stack Boxes (SB3's ``VecFrameStack``) keep working; SB3 hands it to a features extractor as a
    float ``[B, 1]``.

    ``boxes="gt"`` gives the tight boxes of the visible pixels of each object (nearest first);
    ``boxes="noisy"`` the output of :class:`~ocdrive_env.sensors.detector.NoisyDetector` (by score);
    ``boxes="detector"`` the learned detector's
    (:class:`~ocdrive_env.sensors.learned_detector.LearnedDetector`, a small CenterNet trained on
    the world's frames that sees only the image; by score, deterministic).

    ## Rewards

    Metres of progress along the road this frame, minus 10 on the first frame of a collision
    and minus 1 per second off the road. Imitation learning ignores it.

    ## Starting State

    At rest near the location's intersection (urban: on an approach lane 20-35 m before it) or
    at speed on the location's stretch of the circuit (highway), in a random lane; traffic and
    pedestrians spawned around; a time of day drawn in 8:00-19:00 unless fixed.

    ## Episode End

    Truncation after ``episode_s`` seconds (default 120). A crash does not end the episode
    (evaluation decides what a crash means) unless ``terminate_on_collision=True``.

    ## Info

    Every entry has a fixed shape, so Gymnasium's vector envs (``gymnasium.make_vec``,
    ``SyncVectorEnv``, ``AsyncVectorEnv``) stack ``info`` as they stack observations. Every step
    (and reset): ``gt_boxes`` (dict of ``boxes`` ``float32[K, 4]``, ``ids`` and ``class``
    ``int64[K]`` (-1 in padding rows), ``visible_fraction``, ``mask`` and ``count``, the number
    of boxes in view, which may exceed K; :meth:`ground_truth` gives them all, unpadded),
    ``collided_ids`` (``int64[8]``, padded with -1), ``ego_pose`` (x, y, heading), ``speed`` (m/s), ``distance_m`` (progress
    this frame), ``collision`` (``"none"``, ``"vehicle"``, ``"pedestrian"``, ``"static"``),
    ``new_collision``, ``offroad``, ``location``, ``time_of_day_h``, ``time_s``, ``controls``
    (the executed throttle, steer, brake; also under its old name ``command``, deprecated: the
    observation's ``command`` is the route command), ``route`` (``int64[8]``,
    :data:`~ocdrive_env.spec.ROUTE_INFO_LANES`: the planned lanes from the current one on, padded
    with -1), ``route_command`` (the ``command`` observation as an int),
    ``intersection_m`` (metres from the ego's front to the next stop line on the route, negative
    in the box, ``inf`` on the highway), ``route_deviations`` (times the ego left the plan this
    episode), ``light_signal`` (the traffic light governing the ego,
    or -1), ``light_state`` (``"green"``, ``"yellow"``, ``"red"`` or ``"none"``) and ``red_light``
    (the signal whose red the ego ran this frame, or -1; :mod:`ocdrive_env.world.infractions`).
    With ``expert_labels=True`` also ``expert_action`` (the
    privileged expert's discrete action for the current state, :mod:`ocdrive_env.expert`; what
    DAgger labels with), ``expert_controls`` (its throttle, steer, brake; also as ``expert_command``,
    deprecated), ``relevant_id`` (the first agent
    id of the expert's *relevant object*, what sets its speed, :mod:`ocdrive_env.expert`; -1: none)
    and ``relevant_box`` (the ``gt_boxes`` row of its largest box, -1 when none is in view); about
    1.5 ms a frame. :meth:`relevant_rows` finds the object in both streams.

    ## Arguments

    ```python
    gymnasium.make("OCDrive-Urban-v0", location="train", boxes="gt", action_mode="discrete",
                   image_size=(96, 160), n_vehicles=None, n_pedestrians=None, speed_limit_kmh=20.0,
                   time_of_day_h=None, episode_s=120.0, terminate_on_collision=False,
                   render_mode=None, detector=None, expert_labels=False, config=None)
    ```

    * ``location``: ``"train"`` (a random training location per episode), ``"train-N"``,
      ``"test-K"`` (held out: urban 0-5, highway 0-1) or an integer seed outside the training
      range (a fresh location).
    * ``n_vehicles`` / ``n_pedestrians``: density (defaults: urban 40 / 40, highway 24 / 0).
    * ``render_mode="rgb_array"``: ``render()`` returns the camera with its boxes beside a
      top-down map (:meth:`debug_view`). ``render_mode="human"``: the same view in a pygame window
      (:mod:`ocdrive_env.viewer`), drawn by every ``reset`` and ``step`` at the env's frame rate
      (``metadata["render_fps"]``, 12 Hz: the episode runs in real time) and by ``render()``,
      which returns ``None``; ``close()`` closes the window, and so does its close button (the env
      drives on without one). A machine without a display is refused when the env is made, in
      one :class:`~ocdrive_env.errors.OCDriveError` line.
    * ``detector``: a :class:`~ocdrive_env.sensors.detector.DetectorConfig` for ``boxes="noisy"``,
      or a :class:`~ocdrive_env.sensors.learned_detector.LearnedDetectorConfig` for
      ``boxes="detector"`` (other weights, another score threshold; default: the shipped ones).

    highway-env's configuration habit works too, with the same keys (:data:`ENV_OPTIONS`):

    ```python
    env = gymnasium.make("OCDrive-Urban-v0", config={"n_vehicles": 10, "boxes": "noisy"})
    env.unwrapped.configure({"n_pedestrians": 0})   # checked now, in force from the next reset
    env.reset(options={"location": "test-1", "episode_s": 30, "config": {"image_size": (48, 80)}})
    ```

    A key given both as a keyword and in ``config=`` (or both as a reset option and in its
    ``"config"``) is an error, and so is an unknown key. ``configure`` and the reset options
    stay in force for later episodes; every key can change except ``render_mode``. A change of
    ``image_size`` or ``action_mode`` changes ``observation_space`` / ``action_space`` (wrappers
    and vector envs made before keep the old spaces: change them before wrapping).
    ``env.unwrapped.config`` is the settings the next episode uses.

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": FRAME_HZ}

    def __init__(self, scene: str = "urban", *, location: str | int | None = _UNSET, boxes: str = _UNSET,
                 action_mode: str = _UNSET, image_size: tuple[int, int] = _UNSET, n_vehicles: int | None = _UNSET,
                 n_pedestrians: int | None = _UNSET, speed_limit_kmh: float = _UNSET,
                 time_of_day_h: float | None = _UNSET, episode_s: float = _UNSET,
                 terminate_on_collision: bool = _UNSET, render_mode: str | None = _UNSET,
                 detector: DetectorConfig | LearnedDetectorConfig | None = _UNSET, expert_labels: bool = _UNSET,
                 config: dict[str, Any] | None = None) -> None:
        """``scene`` is ``"urban"`` or ``"highway"``; every other argument is a key of
        :data:`ENV_OPTIONS` (defaults there; the class docstring's Arguments), given either as a
        keyword or in ``config``, not both."""
        given = dict(location=location, boxes=boxes, action_mode=action_mode, image_size=image_size,
                     n_vehicles=n_vehicles, n_pedestrians=n_pedestrians, speed_limit_kmh=speed_limit_kmh,
                     time_of_day_h=time_of_day_h, episode_s=episode_s,
                     terminate_on_collision=terminate_on_collision, render_mode=render_mode, detector=detector,
                     expert_labels=expert_labels)
        assert set(given) == set(ENV_OPTIONS), "the signature and ENV_OPTIONS must name the same options"
        options = {k: v for k, v in given.items() if v is not _UNSET}
        config = {} if config is None else _checked_keys("config", config, ENV_OPTIONS)
        settings = {**ENV_OPTIONS, **_merged(config, options, "in config=", "as keyword arguments")}
        self.render_mode = settings["render_mode"]
        self.world_config = self.world = self.camera_config = self.detector = None
        self.learned_detector = None
        self.boxes_mode = self.action_mode = None
        self._expert = self._camera = self._map = None
        self._pending: _Settings | None = None
        self._apply(_Settings.check(scene, settings))
        self._last_frame = None
        self._last_boxes = None
        self._noisy = None
        self._learned_boxes = None
        self._needs_reset = True
        self._viewer = None
        if self.render_mode == "human":           # a headless machine is refused now, in one line
            from .viewer import Viewer

            self._viewer = Viewer(f"OCDrive {scene}", fps=self.metadata["render_fps"], what="render_mode='human'",
                                  instead="use render_mode='rgb_array' for the view as arrays")

    @property
    def config(self) -> dict[str, Any]:
        """The settings the next episode uses (every key of :data:`ENV_OPTIONS`), a copy."""
        return dict((self._pending or self._settings).values)

    def configure(self, config: dict[str, Any]) -> None:
        """Change options (keys of :data:`ENV_OPTIONS`, not ``render_mode``) from the next reset
        on, highway-env's way. Every key is checked now; if any is bad nothing changes."""
        config = _checked_keys("config", config, ENV_OPTIONS)
        fixed = [k for k in FIXED_OPTIONS if k in config and config[k] != self._settings.values[k]]
        if fixed:
            raise OCDriveError(f"{fixed} cannot change after construction; make a new env with the value you want")
        self._pending = _Settings.check(self.world_config.scene, {**self.config, **config})

    def _apply(self, new: "_Settings") -> None:
        """Put validated settings in force, rebuilding only what changed (world, camera, spaces)."""
        v = new.values
        if new.world_config != self.world_config:
            self.world_config = new.world_config
            self.world = World(new.world_config, new.location_spec)
            self.pid = PIDController(new.world_config.speed_limit, new.world_config.dt)
            self._camera = self._map = None
        self.location_spec = self.world.location_spec = new.location_spec
        if new.camera_config != self.camera_config:
            self.camera_config, self._camera, self._map = new.camera_config, None, None
            self.observation_space = _observation_space(new.camera_config.height_px, new.camera_config.width_px)
        if self.detector is None or new.detector_config != self.detector.config:
            self.detector = NoisyDetector(new.detector_config)
        if self.learned_detector is not None and new.learned_config != self.learned_detector.config:
            self.learned_detector = None
        if v["boxes"] == "detector" and self.learned_detector is None:    # bad weights are refused now
            self.learned_detector = LearnedDetector(new.learned_config)
        if v["action_mode"] != self.action_mode:
            self.action_space = _action_space(v["action_mode"])
        self.boxes_mode = v["boxes"]
        self.action_mode = v["action_mode"]
        self.episode_s = float(v["episode_s"])
        self.terminate_on_collision = bool(v["terminate_on_collision"])
        self.expert_labels = bool(v["expert_labels"])
        self._settings = new

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options`` (highway-env's pattern) may hold ``"location"`` (as the
        constructor's argument), ``"episode_s"`` and ``"config"`` (a dict as :meth:`configure`
        takes); all stay in force for later resets, so one env (and its camera caches) can drive a
        sequence of locations. Unknown keys are refused, and a refused reset changes nothing."""
        if options is not None:
            self._apply_options(options)
        if self._pending is not None:
            self._apply(self._pending)
            self._pending = None
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2 ** 31 - 1))
        self.world.reset(episode_seed)
        self.detector.reset(episode_seed ^ 0x5EED)
        self.pid.reset()
        if self._camera is None or self._camera.scene is not self.world.scene:   # a new location
            self._camera = Camera(self.world.scene, self.camera_config)
            self._map = None
        self._needs_reset = False
        self._events = None
        self._command = (0.0, 0.0, 0.0)
        if self.expert_labels:
            self._expert = self._expert or Expert()
            self._expert.reset(self, seed=episode_seed ^ 0xE)
        obs = self._observe()
        info = self._info()
        self._show(new_frame=True)
        return obs, info

    def step(self, action):
        self._require_reset("step()")
        throttle, steer, brake = self._command = self._to_command(action)
        ev = self._events = self.world.step(throttle, steer, brake)
        obs = self._observe()
        reward = step_reward(ev.progress_m, ev.new_collision, ev.offroad, self.world_config.dt)
        terminated = self.terminate_on_collision and ev.collision != NO_COLLISION
        truncated = self.world.time_s >= self.episode_s - 1e-9
        info = self._info()
        self._show(new_frame=True)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        """``rgb_array``: :meth:`debug_view`; ``human``: draws it in the window (``reset`` and
        ``step`` already do) and returns ``None``; no render mode: ``None``."""
        self._require_reset("render()")
        if self.render_mode == "human":
            self._show(new_frame=False)
            return None
        if self.render_mode != "rgb_array":
            return None
        return self.debug_view()

    def close(self) -> None:
        """Close the window of ``render_mode="human"`` (nothing else holds resources)."""
        if self._viewer is not None:
            self._viewer.close()

    def _show(self, new_frame: bool) -> None:
        """Draw :meth:`debug_view` in the ``human`` window, if there is one still open; a new
        frame waits for its turn at ``render_fps``, the same frame drawn again does not."""
        if self._viewer is not None and not self._viewer.closed:
            self._viewer.show(self.debug_view(), wait=new_frame)

    def separate_collision(self, observe: bool = True):
        """Separate the bodies in contact with the ego (and put an ego that is off the road or
        against a wall back on its lane), as the expert does before it drives on.

        With ``observe=True`` returns the new ``(obs, info)`` of the state driven on (the camera
        renders again; ``info`` keeps this frame's events). With ``observe=False`` returns ``None``
        and the last observation stays the one ``step`` gave.
        """
        self._require_reset("separate_collision()")
        self.world.clear_collision()
        if not observe:
            return None
        return self._observe(), self._info()

    # ------------------------------------------------------------------ helpers
    def _require_reset(self, what: str) -> None:
        if self._needs_reset:
            raise OCDriveError(f"{what} before reset(): call reset() first")

    def _apply_options(self, options: dict[str, Any]) -> None:
        options = _checked_keys("reset options", options, RESET_OPTIONS)
        config = _checked_keys("options['config']", options.get("config", {}), ENV_OPTIONS)
        top = {k: v for k, v in options.items() if k != "config"}
        self.configure(_merged(config, top, "in options['config']", "as reset options"))

    def _to_command(self, action) -> tuple[float, float, float]:
        if self.action_mode == "discrete":
            a = np.asarray(action)
            if a.shape not in ((), (1,)) or not np.issubdtype(a.dtype, np.integer) or not 0 <= int(a.reshape(-1)[0]) < N_ACTIONS:
                raise OCDriveError(f"action={action!r} is not in Discrete(9); give an integer 0..8")
            e = self.world.ego
            return self.pid(int(a.reshape(-1)[0]), e.speed, e.yaw_rate)
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or not self.action_space.contains(a.astype(np.float32)):
            raise OCDriveError(f"action={action!r} is not in Box([0, -1, 0], [1, 1, 1]); give "
                               "(throttle in [0, 1], steer in [-1, 1], brake in [0, 1])")
        return float(a[0]), float(a[1]), float(a[2])

    def _gt_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        frame, K = self._last_frame, MAX_BOXES
        n = min(len(frame.boxes), K)
        boxes = np.zeros((K, 4), np.float32)
        boxes[:n] = frame.boxes[:n]
        mask = np.zeros(K, np.uint8)
        mask[:n] = 1
        cls = np.zeros(K, np.uint8)
        cls[:n] = frame.box_class[:n]
        return boxes, mask, cls, mask.astype(np.float32)

    def _noisy_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._noisy is None:
            frame = self._last_frame
            det = self.detector.detect(frame.boxes, frame.box_ids, frame.box_class, frame.visible_fraction,
                                       (self.camera_config.height_px, self.camera_config.width_px))
            p = det.padded(MAX_BOXES)
            self._noisy_source = det.source_id[:MAX_BOXES]
            self._noisy = (p["boxes"], p["box_mask"].astype(np.uint8), p["box_class"].astype(np.uint8),
                           p["box_score"].astype(np.float32))
        return self._noisy

    def _detector_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._learned_boxes is None:
            if self.learned_detector is None:
                self.learned_detector = LearnedDetector(self._settings.learned_config)
            p = self.learned_detector.detect(self._last_frame.image).padded(MAX_BOXES)
            self._learned_boxes = (p["boxes"], p["box_mask"].astype(np.uint8), p["box_class"].astype(np.uint8),
                                   p["box_score"].astype(np.float32))
        return self._learned_boxes

    def _stream(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return {"gt": self._gt_boxes, "noisy": self._noisy_boxes, "detector": self._detector_boxes}[name]()

    def box_streams(self, streams: tuple[str, ...] | None = None) -> dict[str, dict[str, np.ndarray]]:
        """Box streams of the current frame, ``{"gt": {...}, "noisy": {...}}``, each with the
        observation's ``boxes``, ``box_mask``, ``box_class`` and ``box_score``.

        ``streams`` names the ones wanted (of :data:`~ocdrive_env.spec.BOX_STREAMS`); by default
        the two a dataset records (:data:`~ocdrive_env.spec.RECORDED_BOX_STREAMS`, ``gt`` and
        ``noisy``), so the learned detector (about 1.5 ms a frame) runs only when it is the
        observation's stream or named here. Each detector runs once per frame whichever stream
        the observation uses, so asking for several (as dataset collection does) gives the same
        boxes the env of that stream would have seen.
        """
        self._require_reset("box_streams()")
        if streams is None:
            streams = RECORDED_BOX_STREAMS
        for name in streams:
            check_choice("box stream", name, BOX_STREAMS)
        keys = ("boxes", "box_mask", "box_class", "box_score")
        return {name: dict(zip(keys, self._stream(name))) for name in streams}

    def relevant_rows(self, ids) -> dict[str, np.ndarray]:
        """``{"gt": bool[K], "noisy": bool[K]}``: the rows of :meth:`box_streams` that show any of the agent
        ids ``ids`` (GT rows by box id, detections by source: duplicates yes, false positives never)."""
        self._require_reset("relevant_rows()")
        self._noisy_boxes()
        return {"gt": rows_showing(self._last_frame.box_ids, ids, MAX_BOXES),
                "noisy": rows_showing(self._noisy_source, ids, MAX_BOXES)}

    @property
    def expert_relevant(self) -> tuple[int, ...]:
        """The agent ids of the expert's relevant object in the last ``info`` (``()``: none or no ``expert_labels``)."""
        return self._expert.last.relevant if self.expert_labels and self._expert is not None else ()

    def _observe(self) -> dict[str, np.ndarray]:
        w = self.world
        e = w.ego
        self._last_frame = self._camera.render(e.x, e.y, e.heading, w.agents(), w.time_of_day_h)
        self._noisy = self._learned_boxes = None
        boxes, mask, cls, score = self._stream(self.boxes_mode)
        self._last_boxes = (boxes, mask, cls, score)
        front = w.ego_params.length_m / 2
        self._to_line = w.route_plan.to_stop_line_m(e.xy, front)
        self._route_command = w.route_plan.command(e.xy, front, self._to_line)
        return {"image": self._last_frame.image, "boxes": boxes, "box_mask": mask, "box_class": cls,
                "box_score": score.astype(np.float32), "speed": np.array([min(e.speed, 50.0)], np.float32),
                "command": np.array([self._route_command], np.uint8)}

    def _info(self) -> dict[str, Any]:
        w, f, ev = self.world, self._last_frame, self._events
        e = w.ego
        return {
            "gt_boxes": _padded_boxes(f),
            "ego_pose": np.array([e.x, e.y, e.heading]),
            "speed": float(e.speed),
            "distance_m": 0.0 if ev is None else ev.progress_m,
            "collision": NO_COLLISION if ev is None else ev.collision,
            "new_collision": False if ev is None else ev.new_collision,
            "collided_ids": _padded_ids(() if ev is None else ev.collided_ids),
            "offroad": False if ev is None else ev.offroad,
            "location": w.location.name,
            "time_of_day_h": float(w.time_of_day_h),
            "time_s": float(w.time_s),
            "controls": tuple(float(c) for c in self._command),
            "command": tuple(float(c) for c in self._command),      # the old name of controls (deprecated)
            **self._route_info(),
            **light_info(w, -1 if ev is None else ev.red_light),
            **(self._expert_info() if self.expert_labels else {}),
        }

    def ground_truth(self) -> dict[str, np.ndarray]:
        """Every ground-truth box of the current frame, unpadded (``info["gt_boxes"]`` holds the
        nearest ``MAX_BOXES`` padded to a fixed shape): ``boxes`` ``float32[M, 4]``, ``ids``,
        ``class`` ``int64[M]``, ``visible_fraction`` ``float32[M]``, nearest first."""
        self._require_reset("ground_truth()")
        f = self._last_frame
        return {"boxes": f.boxes, "ids": f.box_ids, "class": f.box_class, "visible_fraction": f.visible_fraction}

    def _route_info(self) -> dict[str, Any]:
        """The planned route's entries of ``info`` (fixed shapes; see the class docstring)."""
        w = self.world
        plan = w.route_plan
        return {"route": plan.ahead(), "route_command": int(self._route_command),
                "intersection_m": float(self._to_line),
                "route_deviations": int(plan.deviations)}

    def _expert_info(self) -> dict[str, Any]:
        cmd = self._expert.command(self.world)
        f = self._last_frame
        return {"expert_action": discretise(cmd, self.world.ego.speed, self.world.config.speed_limit, self._expert.cfg),
                "expert_controls": tuple(float(c) for c in cmd),
                "expert_command": tuple(float(c) for c in cmd),   # the old name of expert_controls (deprecated)
                **relevance_info(self._expert.last.relevant, f.box_ids, f.boxes, MAX_BOXES)}

    def debug_view(self, scale: int = 3) -> np.ndarray:
        """The camera (scaled up) with its boxes, beside a top-down map around the ego
        (:meth:`top_down`, as high as the camera)."""
        self._require_reset("debug_view()")
        boxes, mask, cls, score = self._last_boxes
        real = mask.astype(bool)
        img = draw_boxes(self._last_frame.image, boxes[real], cls[real],
                         score[real] if self.boxes_mode != "gt" else None, scale=scale)
        H = img.shape[0]
        top = self.top_down(H)
        e = self.world.ego
        txt = f"{self.world.location.name}  {e.speed * 3.6:4.1f} km/h  {self.world.time_of_day_h:4.1f} h"
        cv2.putText(img, txt, (4, H - 6), cv2.FONT_HERSHEY_PLAIN, 0.9, (255, 255, 255), 1)
        return np.concatenate([img, top], axis=1)

    def top_down(self, size_px: int) -> np.ndarray:
        """``uint8 [size_px, size_px, 3]``: the top-down map around the ego (3 px a metre; the
        ego red, vehicles, pedestrians, lights and the stop lines in their light's colour)."""
        self._require_reset("top_down()")
        if self._map is None:
            self._map = TopDownMap(self.world.scene, px_per_m=3.0)
        return self._map.draw(self.world.agents(), self.world.ego_corners(), center=self.world.ego.xy,
                              size_px=(int(size_px), int(size_px)), stop_lines=signal_bars(self.world))


BOX_CLASS_MAX = len(KIND_NAMES) - 1
"""The largest box class (:data:`~ocdrive_env.world.scene.KIND_NAMES`)."""

MAX_CONTACTS = 8
"""Slots of ``info["collided_ids"]`` (padded with -1)."""


def _padded_boxes(f) -> dict[str, np.ndarray]:
    """``info["gt_boxes"]``: the frame's nearest :data:`MAX_BOXES` ground-truth boxes in fixed
    shapes (so Gymnasium's vector envs can stack ``info``), with ``mask`` and the full ``count``."""
    n = min(len(f.boxes), MAX_BOXES)
    out = {"boxes": np.zeros((MAX_BOXES, 4), np.float32), "ids": np.full(MAX_BOXES, -1, np.int64),
           "class": np.full(MAX_BOXES, -1, np.int64), "visible_fraction": np.zeros(MAX_BOXES, np.float32),
           "mask": np.zeros(MAX_BOXES, bool), "count": int(len(f.boxes))}
    out["boxes"][:n] = f.boxes[:n]
    out["ids"][:n] = f.box_ids[:n]
    out["class"][:n] = f.box_class[:n]
    out["visible_fraction"][:n] = f.visible_fraction[:n]
    out["mask"][:n] = True
    return out


def _padded_ids(ids) -> np.ndarray:
    """``info["collided_ids"]``: ``int64[MAX_CONTACTS]``, the ids in contact then -1."""
    out = np.full(MAX_CONTACTS, -1, np.int64)
    ids = list(ids)[:MAX_CONTACTS]
    out[:len(ids)] = ids
    return out


def _observation_space(h: int, w: int) -> spaces.Dict:
    """The observation space for an ``h x w`` camera (the table of the class docstring). Every
    key is a ``Box`` so that wrappers that stack or flatten Boxes (SB3's ``VecFrameStack``) work."""
    K = MAX_BOXES
    return spaces.Dict({
        "image": spaces.Box(0, 255, (h, w, 3), np.uint8),
        "boxes": spaces.Box(np.zeros((K, 4), np.float32), np.tile(np.array([w, h, w, h], np.float32), (K, 1)),
                            dtype=np.float32),
        "box_mask": spaces.Box(0, 1, (K,), np.uint8),
        "box_class": spaces.Box(0, BOX_CLASS_MAX, (K,), np.uint8),
        "box_score": spaces.Box(0.0, 1.0, (K,), np.float32),
        "speed": spaces.Box(0.0, 50.0, (1,), np.float32),
        "command": spaces.Box(0, len(COMMANDS) - 1, (1,), np.uint8),
    })


def _action_space(action_mode: str) -> spaces.Space:
    if action_mode == "discrete":
        return spaces.Discrete(N_ACTIONS)
    return spaces.Box(np.array([0, -1, 0], np.float32), np.array([1, 1, 1], np.float32), dtype=np.float32)


@dataclass(frozen=True)
class _Settings:
    """A full set of option values (every key of :data:`ENV_OPTIONS`), checked, with the
    configs built from them."""

    values: dict[str, Any]
    world_config: WorldConfig
    location_spec: Location
    camera_config: CameraConfig
    detector_config: DetectorConfig
    learned_config: LearnedDetectorConfig

    @classmethod
    def check(cls, scene: str, values: dict[str, Any]) -> "_Settings":
        """Check every value (raising :class:`OCDriveError` naming the first bad one)."""
        v = values
        check_choice("boxes", v["boxes"], BOX_STREAMS)
        check_choice("action_mode", v["action_mode"], ACTION_MODES)
        if v["render_mode"] is not None:
            check_choice("render_mode", v["render_mode"], OCDriveEnv.metadata["render_modes"])
        h, w = _check_image_size(v["image_size"])
        _check_episode_s(v["episode_s"])
        _check_flag("terminate_on_collision", v["terminate_on_collision"])
        _check_flag("expert_labels", v["expert_labels"])
        det = v["detector"]
        if det is not None and not isinstance(det, (DetectorConfig, LearnedDetectorConfig)):
            raise OCDriveError(f"detector={det!r} must be a DetectorConfig (boxes='noisy'), a LearnedDetectorConfig "
                               "(boxes='detector') or None")
        world = WorldConfig(scene=scene, n_vehicles=v["n_vehicles"], n_pedestrians=v["n_pedestrians"],
                            speed_limit_kmh=v["speed_limit_kmh"], time_of_day_h=v["time_of_day_h"])
        return cls(dict(v), world, parse_location(scene, v["location"]), CameraConfig(height_px=h, width_px=w),
                   det if isinstance(det, DetectorConfig) else DetectorConfig(),
                   det if isinstance(det, LearnedDetectorConfig) else LearnedDetectorConfig())


def _checked_keys(what: str, given: Any, allowed) -> dict[str, Any]:
    """``given`` as a dict, if it is one whose keys are all in ``allowed``."""
    if not isinstance(given, dict):
        raise OCDriveError(f"{what}={given!r} must be a dict with keys among {list(allowed)}")
    unknown = sorted(map(str, set(given) - set(allowed)))
    if unknown:
        raise OCDriveError(f"{what} {unknown} not known; give only keys among {list(allowed)}")
    return given


def _merged(a: dict[str, Any], b: dict[str, Any], a_way: str, b_way: str) -> dict[str, Any]:
    """``a`` and ``b`` in one dict; a key in both is an error (it was given two ways)."""
    both = sorted(set(a) & set(b))
    if both:
        raise OCDriveError(f"{both} given both {b_way} and {a_way}; give each key one way")
    return {**a, **b}


def _check_image_size(image_size) -> tuple[int, int]:
    """``(height, width)`` from a pair of whole numbers of pixels, each within ``IMAGE_SIDE_PX``
    (non-integers are refused, not truncated)."""
    lo, hi = IMAGE_SIDE_PX
    try:
        size = tuple(image_size)
    except TypeError:
        size = ()
    if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in size):
        raise OCDriveError(f"image_size={image_size!r} must be (height, width) in whole pixels, each {lo}..{hi}")
    h, w = int(size[0]), int(size[1])
    if not (lo <= h <= hi and lo <= w <= hi):
        raise OCDriveError(f"image_size={image_size!r} is out of range; each side must be {lo}..{hi} pixels")
    return h, w


def _check_flag(name: str, value) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise OCDriveError(f"{name}={value!r} must be True or False")


def _check_episode_s(episode_s) -> None:
    if isinstance(episode_s, bool) or not (isinstance(episode_s, (int, float)) and 1.0 <= episode_s <= 24 * 3600):
        raise OCDriveError(f"episode_s={episode_s!r} is out of range; expected seconds in [1, 86400]")


class UrbanEnv(OCDriveEnv):
    __doc__ = OCDriveEnv.__doc__

    def __init__(self, **kwargs) -> None:
        if "scene" in kwargs:
            raise OCDriveError("OCDrive-Urban-v0 is the urban scene; use OCDrive-Highway-v0 for the highway")
        super().__init__(scene="urban", **kwargs)


class OCDriveHighwayEnv(OCDriveEnv):
    __doc__ = OCDriveEnv.__doc__

    def __init__(self, **kwargs) -> None:
        if "scene" in kwargs:
            raise OCDriveError("OCDrive-Highway-v0 is the highway scene; use OCDrive-Urban-v0 for the town")
        super().__init__(scene="highway", **kwargs)


HighwayEnv = OCDriveHighwayEnv
"""The old name of :class:`OCDriveHighwayEnv` (deprecated: highway-env has its own ``HighwayEnv``)."""
