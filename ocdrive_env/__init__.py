"""OCDrive world: an urban town and a highway on highway-env, seen through a front camera.

Importing this package registers ``OCDrive-Urban-v0`` and ``OCDrive-Highway-v0`` with Gymnasium
(idempotently). ``ocdrive_env`` never imports ``ocdrive_agents``.
"""

from gymnasium.envs.registration import register, registry

from .control import ACTION_NAMES, N_ACTIONS, PIDController, SoftAction, action_index, soft_action, split_action
from .errors import OCDriveError
from .locations import held_out_locations, parse_location
from .spec import BOX_STREAMS, ENV_SCENES, FRAME_HZ, MAX_BOXES, SCENE_ENV_IDS, SCENES

__version__ = "0.1.0"

_ENTRY_POINTS = {"urban": "ocdrive_env.envs:UrbanEnv", "highway": "ocdrive_env.envs:OCDriveHighwayEnv"}
ENV_IDS = {env_id: _ENTRY_POINTS[scene] for env_id, scene in ENV_SCENES.items()}
"""Registered id -> entry point."""


def _register() -> None:
    for env_id, entry in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry)


_register()

__all__ = ["ACTION_NAMES", "N_ACTIONS", "PIDController", "SoftAction", "action_index", "soft_action", "split_action",
           "OCDriveError",
           "held_out_locations", "parse_location", "ENV_IDS", "ENV_SCENES", "SCENE_ENV_IDS", "SCENES",
           "BOX_STREAMS", "FRAME_HZ", "MAX_BOXES"]
