"""The Gymnasium environments ``OCDrive-Urban-v0`` and ``OCDrive-Highway-v0``."""

from __future__ import annotations

from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import WorldConfig
from .control import N_ACTIONS, PIDController
from .errors import OCDriveError, check_choice
from .locations import parse_location
from .sensors import Camera, CameraConfig, DetectorConfig, NoisyDetector, TopDownMap
from .sensors.overlay import draw_boxes
from .spec import BOX_STREAMS, FRAME_HZ, IMAGE_SIDE_PX, IMAGE_SIZE, MAX_BOXES, NO_COLLISION
from .world.sim import World

RESET_OPTIONS = ("location", "episode_s")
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
    | `box_mask`  | MultiBinary(K)                 | 1 for a real box                               |
    | `box_class` | MultiBinary(K)                 | 0 vehicle, 1 pedestrian                        |
    | `box_score` | Box(0, 1, (K,), float32)       | 1 for ground truth; the detector's confidence  |
    | `speed`     | Box(0, 50, (1,), float32)      | ego speed, m/s                                 |

    ``boxes="gt"`` gives the tight boxes of the visible pixels of each object (nearest first);
    ``boxes="noisy"`` the output of :class:`~ocdrive_env.sensors.detector.NoisyDetector` (by score).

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

    Every step (and reset): ``gt_boxes`` (dict of ``boxes``, ``ids``, ``class``,
    ``visible_fraction``), ``ego_pose`` (x, y, heading), ``speed`` (m/s), ``distance_m`` (progress
    this frame), ``collision`` (``"none"``, ``"vehicle"``, ``"pedestrian"``, ``"static"``),
    ``new_collision``, ``offroad``, ``location``, ``time_of_day_h``, ``time_s``, ``command``
    (the executed throttle, steer, brake). With ``expert_labels=True`` also ``expert_action`` (the
    privileged expert's discrete action for the current state, :mod:`ocdrive_env.expert`; what
    DAgger labels with) and ``expert_command`` (its continuous command); about 1.5 ms a frame.

    ## Arguments

    ```python
    gymnasium.make("OCDrive-Urban-v0", location="train", boxes="gt", action_mode="discrete",
                   image_size=(96, 160), n_vehicles=None, n_pedestrians=None, speed_limit_kmh=20.0,
                   time_of_day_h=None, episode_s=120.0, terminate_on_collision=False,
                   render_mode=None, expert_labels=False)
    ```

    * ``location``: ``"train"`` (a random training location per episode), ``"train-N"``,
      ``"test-K"`` (held out: urban 0-5, highway 0-1) or an integer seed outside the training
      range (a fresh location).
    * ``n_vehicles`` / ``n_pedestrians``: density (defaults: urban 40 / 40, highway 24 / 0).
    * ``render_mode="rgb_array"``: the camera with its boxes beside a top-down map.

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FRAME_HZ}

    def __init__(self, scene: str = "urban", location: str | int | None = "train", boxes: str = "gt",
                 action_mode: str = "discrete", image_size: tuple[int, int] = IMAGE_SIZE,
                 n_vehicles: int | None = None, n_pedestrians: int | None = None,
                 speed_limit_kmh: float = 20.0, time_of_day_h: float | None = None,
                 episode_s: float = 120.0, terminate_on_collision: bool = False,
                 render_mode: str | None = None, detector: DetectorConfig | None = None,
                 expert_labels: bool = False) -> None:
        check_choice("boxes", boxes, BOX_STREAMS)
        check_choice("action_mode", action_mode, ACTION_MODES)
        if render_mode is not None:
            check_choice("render_mode", render_mode, self.metadata["render_modes"])
        h, w = _check_image_size(image_size)
        _check_episode_s(episode_s)
        _check_flag("terminate_on_collision", terminate_on_collision)
        _check_flag("expert_labels", expert_labels)
        self.world_config = WorldConfig(scene=scene, n_vehicles=n_vehicles, n_pedestrians=n_pedestrians,
                                        speed_limit_kmh=speed_limit_kmh, time_of_day_h=time_of_day_h)
        self.location_spec = parse_location(scene, location)
        self.camera_config = CameraConfig(height_px=h, width_px=w)
        self.boxes_mode = boxes
        self.action_mode = action_mode
        self.episode_s = float(episode_s)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.render_mode = render_mode
        self.expert_labels = bool(expert_labels)
        self._expert = None
        self.world = World(self.world_config, self.location_spec)
        self.pid = PIDController(self.world_config.speed_limit, self.world_config.dt)
        self.detector = NoisyDetector(detector or DetectorConfig())
        self._camera: Camera | None = None
        self._map: TopDownMap | None = None
        K = MAX_BOXES
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "boxes": spaces.Box(np.zeros((K, 4), np.float32), np.tile(np.array([w, h, w, h], np.float32), (K, 1)),
                                dtype=np.float32),
            "box_mask": spaces.MultiBinary(K),
            "box_class": spaces.MultiBinary(K),
            "box_score": spaces.Box(0.0, 1.0, (K,), np.float32),
            "speed": spaces.Box(0.0, 50.0, (1,), np.float32),
        })
        if action_mode == "discrete":
            self.action_space = spaces.Discrete(N_ACTIONS)
        else:
            self.action_space = spaces.Box(np.array([0, -1, 0], np.float32), np.array([1, 1, 1], np.float32),
                                           dtype=np.float32)
        self._last_frame = None
        self._last_boxes = None
        self._noisy = None
        self._needs_reset = True

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options`` (highway-env's pattern) may hold ``"location"`` (as the
        constructor's argument) and ``"episode_s"``; both stay in force for later resets, so one
        env (and its camera caches) can drive a sequence of locations. Unknown keys are refused."""
        if options:
            self._apply_options(options)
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
            from .expert import Expert

            self._expert = self._expert or Expert()
            self._expert.reset(self, seed=episode_seed ^ 0xE)
        obs = self._observe()
        return obs, self._info()

    def step(self, action):
        self._require_reset("step()")
        throttle, steer, brake = self._command = self._to_command(action)
        ev = self._events = self.world.step(throttle, steer, brake)
        obs = self._observe()
        reward = ev.progress_m - (COLLISION_PENALTY if ev.new_collision else 0.0) \
            - (OFFROAD_PENALTY_PER_S * self.world_config.dt if ev.offroad else 0.0)
        terminated = self.terminate_on_collision and ev.collision != NO_COLLISION
        truncated = self.world.time_s >= self.episode_s - 1e-9
        return obs, float(reward), bool(terminated), bool(truncated), self._info()

    def render(self):
        self._require_reset("render()")
        if self.render_mode != "rgb_array":
            return None
        return self.debug_view()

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
        if not isinstance(options, dict):
            raise OCDriveError(f"options={options!r} must be a dict with keys among {list(RESET_OPTIONS)}")
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise OCDriveError(f"reset options {unknown} are not known; give only {list(RESET_OPTIONS)}")
        # check every option before applying any, so a refused reset changes nothing
        if "episode_s" in options:
            _check_episode_s(options["episode_s"])
        location = parse_location(self.world_config.scene, options["location"]) if "location" in options else None
        if "episode_s" in options:
            self.episode_s = float(options["episode_s"])
        if location is not None:
            self.location_spec = self.world.location_spec = location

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
        mask = np.zeros(K, np.int8)
        mask[:n] = 1
        cls = np.zeros(K, np.int8)
        cls[:n] = frame.box_class[:n]
        return boxes, mask, cls, mask.astype(np.float32)

    def _noisy_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._noisy is None:
            frame = self._last_frame
            det = self.detector.detect(frame.boxes, frame.box_ids, frame.box_class, frame.visible_fraction,
                                       (self.camera_config.height_px, self.camera_config.width_px))
            p = det.padded(MAX_BOXES)
            self._noisy = (p["boxes"], p["box_mask"].astype(np.int8), p["box_class"].astype(np.int8),
                           p["box_score"].astype(np.float32))
        return self._noisy

    def box_streams(self) -> dict[str, dict[str, np.ndarray]]:
        """Both box streams of the current frame, ``{"gt": {...}, "noisy": {...}}``, each with the
        observation's ``boxes``, ``box_mask``, ``box_class`` and ``box_score``.

        The noisy detector runs once per frame whichever stream the observation uses, so asking
        for both (as dataset collection does) gives the same detections the ``boxes="noisy"``
        environment would have seen.
        """
        self._require_reset("box_streams()")
        keys = ("boxes", "box_mask", "box_class", "box_score")
        return {"gt": dict(zip(keys, self._gt_boxes())), "noisy": dict(zip(keys, self._noisy_boxes()))}

    def _observe(self) -> dict[str, np.ndarray]:
        w = self.world
        e = w.ego
        self._last_frame = self._camera.render(e.x, e.y, e.heading, w.agents(), w.time_of_day_h)
        self._noisy = None
        boxes, mask, cls, score = self._gt_boxes() if self.boxes_mode == "gt" else self._noisy_boxes()
        self._last_boxes = (boxes, mask, cls, score)
        return {"image": self._last_frame.image, "boxes": boxes, "box_mask": mask, "box_class": cls,
                "box_score": score.astype(np.float32), "speed": np.array([min(e.speed, 50.0)], np.float32)}

    def _info(self) -> dict[str, Any]:
        w, f, ev = self.world, self._last_frame, self._events
        e = w.ego
        return {
            "gt_boxes": {"boxes": f.boxes, "ids": f.box_ids, "class": f.box_class, "visible_fraction": f.visible_fraction},
            "ego_pose": np.array([e.x, e.y, e.heading]),
            "speed": float(e.speed),
            "distance_m": 0.0 if ev is None else ev.progress_m,
            "collision": NO_COLLISION if ev is None else ev.collision,
            "new_collision": False if ev is None else ev.new_collision,
            "collided_ids": () if ev is None else ev.collided_ids,
            "offroad": False if ev is None else ev.offroad,
            "location": w.location.name,
            "time_of_day_h": float(w.time_of_day_h),
            "time_s": float(w.time_s),
            "command": tuple(float(c) for c in self._command),
            **(self._expert_info() if self.expert_labels else {}),
        }

    def _expert_info(self) -> dict[str, Any]:
        from .expert import discretise

        cmd = self._expert.command(self.world)
        return {"expert_action": discretise(cmd, self.world.ego.speed, self.world.config.speed_limit, self._expert.cfg),
                "expert_command": tuple(float(c) for c in cmd)}

    def debug_view(self, scale: int = 3) -> np.ndarray:
        """The camera (scaled up) with its boxes, beside a top-down map around the ego."""
        self._require_reset("debug_view()")
        if self._map is None:
            self._map = TopDownMap(self.world.scene, px_per_m=3.0)
        boxes, mask, cls, score = self._last_boxes
        real = mask.astype(bool)
        img = draw_boxes(self._last_frame.image, boxes[real], cls[real],
                         score[real] if self.boxes_mode == "noisy" else None, scale=scale)
        H = img.shape[0]
        top = self._map.draw(self.world.agents(), self.world.ego_corners(), center=self.world.ego.xy, size_px=(H, H))
        e = self.world.ego
        txt = f"{self.world.location.name}  {e.speed * 3.6:4.1f} km/h  {self.world.time_of_day_h:4.1f} h"
        cv2.putText(img, txt, (4, H - 6), cv2.FONT_HERSHEY_PLAIN, 0.9, (255, 255, 255), 1)
        return np.concatenate([img, top], axis=1)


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


class HighwayEnv(OCDriveEnv):
    __doc__ = OCDriveEnv.__doc__

    def __init__(self, **kwargs) -> None:
        if "scene" in kwargs:
            raise OCDriveError("OCDrive-Highway-v0 is the highway scene; use OCDrive-Urban-v0 for the town")
        super().__init__(scene="highway", **kwargs)
