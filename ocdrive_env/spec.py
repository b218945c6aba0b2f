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

BOX_STREAMS: tuple[str, ...] = ("gt", "noisy")
"""Box streams: ground truth from the instance buffer, or the noisy detector's output."""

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
