"""OCDrive world: an urban town and a highway on highway-env, seen through a front camera.

Importing this package registers ``OCDrive-Urban-v0`` and ``OCDrive-Highway-v0`` with Gymnasium
(idempotently). ``ocdrive_env`` never imports ``ocdrive_agents``.
"""

from gymnasium.envs.registration import register, registry

from .control import ACTION_NAMES, N_ACTIONS, PIDController, action_index, split_action
from .errors import OCDriveError
from .locations import held_out_locations, parse_location

__version__ = "0.1.0"

ENV_IDS = {"OCDrive-Urban-v0": "ocdrive_env.envs:UrbanEnv", "OCDrive-Highway-v0": "ocdrive_env.envs:HighwayEnv"}


def _register() -> None:
    for env_id, entry in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry)


_register()

__all__ = ["ACTION_NAMES", "N_ACTIONS", "PIDController", "action_index", "split_action", "OCDriveError",
           "held_out_locations", "parse_location", "ENV_IDS"]
