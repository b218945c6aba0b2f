"""The simulator behind the environments: scenes, traffic, pedestrians, the ego."""

from .scene import PEDESTRIAN, VEHICLE, AgentArrays, StaticScene
from .sim import FrameEvents, World

__all__ = ["World", "FrameEvents", "StaticScene", "AgentArrays", "VEHICLE", "PEDESTRIAN"]
