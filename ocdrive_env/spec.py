"""The world's fixed facts, each defined here once and imported everywhere else.

Which registered id drives which scene, the box streams an observation can carry, the frame
rate, the box slots of an observation, and the kinds of collision the world reports. Policy-side
names (models, incident causes) live in :mod:`ocdrive_agents.names`.
"""

from __future__ import annotations

SCENES: tuple[str, ...] = ("urban", "highway")
"""Scene families: a procedural town of intersections, and a multi-lane highway circuit."""

ENV_SCENES: dict[str, str] = {"OCDrive-Urban-v0": "urban", "OCDrive-Highway-v0": "highway"}
"""Registered Gymnasium id -> the scene it drives."""

SCENE_ENV_IDS: dict[str, str] = {scene: env_id for env_id, scene in ENV_SCENES.items()}
"""Scene -> its registered Gymnasium id."""

BOX_STREAMS: tuple[str, ...] = ("gt", "noisy", "detector")
"""Box streams: ground truth from the instance buffer, the noisy detector's output (drawn from
the ground truth), or the learned detector's (a network that sees only the image)."""

RECORDED_BOX_STREAMS: tuple[str, ...] = ("gt", "noisy")
"""The box streams a collected dataset records for every frame and the study trains its models on
(the learned detector's boxes are computed from a dataset's images when asked for)."""

FRAME_HZ: float = 12.0
"""Frames per simulated second, of the camera and of the policy."""

MAX_BOXES: int = 32
"""Box slots K of an observation (padded, with a mask)."""

COLLISION_KINDS: tuple[str, ...] = ("vehicle", "pedestrian", "static")
"""What the ego can hit; ``info["collision"]`` is one of these or ``"none"``."""

IMAGE_SIZE: tuple[int, int] = (96, 160)
"""The camera's default image ``(height, width)`` in pixels."""

IMAGE_SIDE_PX: tuple[int, int] = (8, 2048)
"""Smallest and largest camera image side (height or width) in pixels, inclusive."""


def frames_for(seconds: float, hz: float = FRAME_HZ) -> int:
    """Whole frames in ``seconds`` of simulated time (rounded to the nearest frame)."""
    return int(round(seconds * hz))


def seconds_for(frames: int, hz: float = FRAME_HZ) -> float:
    """Simulated seconds that ``frames`` frames span."""
    return frames / hz


NO_COLLISION: str = "none"
"""``info["collision"]`` (and ``FrameEvents.collision``) when the ego touches nothing."""

COMMANDS: tuple[str, ...] = ("follow", "left", "straight", "right")
"""Route commands (conditional imitation learning, Codevilla et al. 2018); the ``command``
observation is the index: 0 follow the lane, 1 turn left, 2 go straight, 3 turn right at the next
intersection (:mod:`ocdrive_env.world.route_plan`)."""

FOLLOW: int = 0
"""``COMMANDS.index("follow")``: no intersection within :data:`COMMAND_DISTANCE_M` (and the highway)."""

COMMAND_DISTANCE_M: float = 30.0
"""The turn at the next intersection is commanded once the ego's front is this close to its stop
line (and holds through the box). 30 m because that is what the camera sees of an intersection:
the approach over which the governing traffic light must be legible (issue 15: from the stop line
and from 30 m before it); at 30 m the 60 degree, 160 px wide camera shows the crossing road's
mouth (7 m of road is about 30 px wide) and the box ahead, while from farther off the far side
of a 60-110 m block's intersection is a few pixels. At the 20 km/h limit it is 5 s of driving,
room to slow for a turn (a stop from 5.6 m/s takes 5 m) and to be in the turning lane. The
shortest approach of the default towns is about 37 m, so every road lane starts with a stretch
of ``follow`` after the box it leaves."""

ROUTE_INFO_LANES: int = 8
"""Lanes of the planned route in ``info["route"]`` (the current lane first, then connectors and
road lanes in driving order: about the next four intersections), padded with -1."""
