"""World configuration: one frozen dataclass per scene, validated on construction.

This is the only place that knows the defaults; everything else receives a config object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .errors import OCDriveError, check_choice, check_range
from .spec import FRAME_HZ, SCENES
from .world.highway import HighwayLayout
from .world.signals import LIGHT_MODES, SignalTiming
from .world.town import TownLayout


@dataclass(frozen=True)
class WorldConfig:
    """How a world is populated and timed.

    Attributes:
        scene: ``"urban"`` (a town of intersections) or ``"highway"`` (a circuit).
        n_vehicles: traffic vehicles kept in the town (urban) or near the ego (highway).
        n_pedestrians: pedestrians kept in the town (urban only; ignored on the highway).
        speed_limit_kmh: for every vehicle, the ego's "fast" target included.
        frame_hz: frames per second of the camera and the policy.
        physics_substeps: ego integration steps per frame.
        time_of_day_h: fixed hour of the day in [8, 19], or None to sample one per episode.
        midblock_crossing_prob: per sidewalk block walked, chance a pedestrian crosses mid-block.
        parked_fraction: share of the kerb slots (driveways aside) holding a parked car, drawn
            per episode (urban only; see :mod:`ocdrive_env.world.parked`).
        corner_pedestrian_share: share of the pedestrians spawned near a crossing's corner
            (the rest anywhere along the sidewalks), so that groups gather at crossings.
        traffic_lights: which town intersections have lights: ``"major"`` (where a major road
            meets another road), ``"all"`` or ``"none"`` (see :mod:`ocdrive_env.world.signals`).
        signal_timing: the lights' phase durations.
        town, highway: geometry of the generated scenes.
    """

    scene: str = "urban"
    n_vehicles: int | None = None
    n_pedestrians: int | None = None
    speed_limit_kmh: float = 20.0
    frame_hz: float = FRAME_HZ
    physics_substeps: int = 3
    time_of_day_h: float | None = None
    midblock_crossing_prob: float = 0.15
    parked_fraction: float = 0.9
    corner_pedestrian_share: float = 0.5
    traffic_lights: str = "major"
    signal_timing: SignalTiming = field(default_factory=SignalTiming)
    town: TownLayout = field(default_factory=TownLayout)
    highway: HighwayLayout = field(default_factory=HighwayLayout)

    def __post_init__(self) -> None:
        check_choice("scene", self.scene, SCENES)
        if self.n_vehicles is None:
            object.__setattr__(self, "n_vehicles", 40 if self.scene == "urban" else 40)
        if self.n_pedestrians is None:
            object.__setattr__(self, "n_pedestrians", 100 if self.scene == "urban" else 0)
        for name, hi in (("n_vehicles", 200), ("n_pedestrians", 300)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise OCDriveError(f"{name}={v!r} must be an integer in [0, {hi}]")
            check_range(name, v, 0, hi)
        check_range("speed_limit_kmh", self.speed_limit_kmh, 0.0, 130.0, low_open=True)
        check_range("frame_hz", self.frame_hz, 1.0, 60.0)
        if not isinstance(self.physics_substeps, int) or not 1 <= self.physics_substeps <= 20:
            raise OCDriveError(f"physics_substeps={self.physics_substeps!r} must be an integer in [1, 20]")
        if self.time_of_day_h is not None:
            check_range("time_of_day_h", self.time_of_day_h, 8.0, 19.0)
        check_range("midblock_crossing_prob", self.midblock_crossing_prob, 0.0, 1.0)
        check_range("parked_fraction", self.parked_fraction, 0.0, 1.0)
        check_range("corner_pedestrian_share", self.corner_pedestrian_share, 0.0, 1.0)
        check_choice("traffic_lights", self.traffic_lights, LIGHT_MODES)
        tm = self.signal_timing
        for name, lo, hi in (("green_s", 1.0, 300.0), ("yellow_s", 0.0, 10.0), ("all_red_s", 0.0, 30.0),
                             ("walk_clear_s", 0.0, 300.0)):
            check_range(f"signal_timing.{name}", getattr(tm, name), lo, hi)
        if self.town.nx < 3 or self.town.ny < 3:
            raise OCDriveError(f"town of {self.town.nx}x{self.town.ny} intersections is too small; need at least 3x3")

    @property
    def speed_limit(self) -> float:
        """m/s."""
        return self.speed_limit_kmh / 3.6

    @property
    def dt(self) -> float:
        return 1.0 / self.frame_hz
