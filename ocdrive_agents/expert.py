"""The privileged expert and the reference drivers (defined in :mod:`ocdrive_env.expert`, where the
env's ``expert_labels=True`` uses them; re-exported here for the agents' side)."""

from ocdrive_env.expert import (ConstantDriver, Driver, Expert, ExpertConfig, ExpertPID, ExpertState,
                                command_curvature, discretise, world_of)

__all__ = ["ConstantDriver", "Driver", "Expert", "ExpertConfig", "ExpertPID", "ExpertState", "command_curvature",
           "discretise", "world_of"]
