"""The policy family as a Stable-Baselines3 features extractor, so that PPO can fine-tune it.

::

    import gymnasium, ocdrive_env
    from stable_baselines3 import PPO
    from ocdrive_agents.policies.sb3 import OCDriveExtractor, load_bc_weights

    env = gymnasium.make("OCDrive-Urban-v0")
    ppo = PPO("MultiInputPolicy", env, policy_kwargs=dict(
        features_extractor_class=OCDriveExtractor,
        features_extractor_kwargs=dict(model="sparse"),     # or checkpoint="runs/urban-sparse-gt"
        net_arch=[],                                        # optional: see load_bc_weights
    ))
    load_bc_weights(ppo, "runs/urban-sparse-gt")               # start from behavioural cloning

What the extractor receives
---------------------------
SB3 sees the env's ``image`` as an image space (a uint8 ``Box`` with 3 channels) stored
channels-last, so ``PPO`` wraps the vectorised env in ``VecTransposeImage``, which transposes that
key of the Dict to ``(3, H, W)``; the policy's ``preprocess_obs`` then divides it by 255
(``normalize_images=True``, the default) and turns every other key into float (``box_mask``, a
uint8 ``Box`` of 0/1, arrives as 0.0/1.0). So :meth:`OCDriveExtractor.forward` gets ``image`` as float
``[B, 3, H, W]`` in [0, 1], ``boxes [B, 32, 4]`` float pixels, ``box_mask [B, 32]`` float and
``speed [B, 1]`` and ``command [B, 1]`` float;
:class:`~ocdrive_agents.policies.OCDrivePolicy` accepts exactly that. With
``normalize_images=False`` in ``policy_kwargs`` the image arrives as float 0..255: pass
``normalized_images=False`` to the extractor too (it then divides by 255 itself). If the image
space is left channels-last (a user's own VecEnv without the transpose), the extractor reads
``[B, H, W, 3]`` just as well.

The features are the policy's final-layer input (``[object representation, G]``, plus layout,
speed and command where the model reads them), ``features_dim = model.feature_size``; SB3's
``mlp_extractor`` and ``action_net`` come after. With ``net_arch=[]`` the ``action_net`` is one
linear layer on these features, exactly like the BC model's action layer, and
:func:`load_bc_weights` copies that too, so PPO starts from the BC policy itself. A model with
command *branches* (``command_mode="branch"``) has one action layer per command, which SB3's single
``action_net`` cannot hold: its features get the command's one-hot appended
(``features_dim = feature_size + 4``) so that SB3's heads can condition on it, and its action
layer is not copied.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import torch
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from ocdrive_agents.policies import CheckpointError, ModelConfig, ModelError, OCDrivePolicy, load_checkpoint
from ocdrive_agents.policies.config import N_COMMANDS

#: config fields that may differ between a checkpoint and the extractor it is loaded into
_FREE_FIELDS = ("image_size", "backbone_weights", "dropout")


class OCDriveExtractor(BaseFeaturesExtractor):
    """An :class:`~ocdrive_agents.policies.OCDrivePolicy` (without its action layer) over the env's
    Dict observation.

    :param observation_space: the (possibly ``VecTransposeImage``-d) Dict space with keys
        ``image``, ``boxes``, ``box_mask`` (``speed`` and the route ``command`` if the model reads
        them: a model that reads the command refuses a space without it); other keys
        (``box_class``, ``box_score``, and ``command`` for a model that does not read it) are ignored.
    :param model: a model name (:data:`~ocdrive_agents.policies.MODEL_NAMES`) or a
        :class:`~ocdrive_agents.policies.ModelConfig`; default ``"sparse"``, or the checkpoint's.
    :param checkpoint: a :func:`~ocdrive_agents.policies.save_checkpoint` directory to start from.
        Its model must be the one ``model`` names (if given). The weights survive SB3's
        orthogonal re-initialisation of the extractor (``ortho_init=True``, PPO's default).
    :param normalized_images: whether SB3 divides images by 255 (its ``normalize_images``).
    """

    def __init__(self, observation_space: gym.spaces.Dict, model: str | ModelConfig | None = None,
                 checkpoint: str | os.PathLike | None = None, normalized_images: bool = True) -> None:
        if not isinstance(observation_space, gym.spaces.Dict):
            raise ModelError(f"OCDriveExtractor reads the OCDrive Dict observation; got {type(observation_space).__name__} "
                             "(use the 'MultiInputPolicy')")
        missing = [k for k in ("image", "boxes", "box_mask") if k not in observation_space.spaces]
        if missing:
            raise ModelError(f"observation space lacks {', '.join(missing)}; expected the OCDrive env's Dict "
                             f"(image, boxes, box_mask, ...), got keys {sorted(observation_space.spaces)}")
        image_space = observation_space["image"]
        shape = tuple(image_space.shape)
        if len(shape) != 3 or 3 not in (shape[0], shape[-1]):
            raise ModelError(f"observation 'image' must be (H, W, 3) or (3, H, W), got {shape}")
        image_size = shape[1:] if shape[0] == 3 and shape[-1] != 3 else shape[:2]

        state = None
        if checkpoint is not None:
            bc_model, _ = load_checkpoint(checkpoint)
            config = bc_model.config
            if model is not None:
                wanted = model.name if isinstance(model, ModelConfig) else model
                if wanted != config.name:
                    raise CheckpointError(f"checkpoint {str(checkpoint)!r} holds model {config.name!r}, "
                                          f"but the extractor was asked for {wanted!r}")
                if isinstance(model, ModelConfig):
                    _check_same_architecture(model, config, f"checkpoint {str(checkpoint)!r}")
            state = {k: v.clone() for k, v in bc_model.state_dict().items()}
        elif isinstance(model, ModelConfig):
            config = model
        else:
            config = ModelConfig(name="sparse" if model is None else model)
        config = config.replace(image_size=tuple(int(v) for v in image_size))
        if config.use_speed and "speed" not in observation_space.spaces:
            raise ModelError(f"model {config.name!r} uses speed, but the observation has no 'speed' key")
        if config.uses_command and "command" not in observation_space.spaces:
            raise ModelError(f"model {config.name!r} reads the route command, but the observation has no 'command' key")

        policy = OCDrivePolicy(config)
        # a branched model's features do not hold the command (its branches do): SB3's heads get it as a one-hot
        self.command_one_hot = config.command_mode == "branch"
        super().__init__(observation_space, features_dim=policy.feature_size + (N_COMMANDS if self.command_one_hot else 0))
        self.model = policy
        self.normalized_images = bool(normalized_images)
        self._bc_state: dict[str, torch.Tensor] | None = None
        if state is not None:
            self.model.load_state_dict(state)
            self._bc_state = state  # restored after SB3's orthogonal init, see apply()

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    def apply(self, fn: Any) -> "OCDriveExtractor":
        """``nn.Module.apply``; the first call after construction keeps the checkpoint's weights.

        SB3's ``ActorCriticPolicy`` re-initialises its extractor with ``extractor.apply(init)``
        (``ortho_init``) right after building it, which would silently discard the BC weights
        given as ``checkpoint``; they are put back once, after that first call.
        """
        super().apply(fn)
        if self._bc_state is not None:
            self.model.load_state_dict(self._bc_state)
            self._bc_state = None
        return self

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """SB3's preprocessed observation -> ``Tensor[B, features_dim]``."""
        image = observations["image"]
        channels_first = image.shape[1] == 3 and image.shape[-1] != 3
        if not self.normalized_images and image.is_floating_point() and channels_first:
            image = image / 255.0  # the model reads float channels-first images as [0, 1]
        x = self.model.features(image, observations["boxes"], observations["box_mask"],
                                observations.get("speed"), observations.get("command"))
        if self.command_one_hot:
            x = torch.cat([x, F.one_hot(self.model._command_index(observations["command"], x.shape[0]), N_COMMANDS).to(x)], 1)
        return x


def _check_same_architecture(a: ModelConfig, b: ModelConfig, source: str) -> None:
    da, db = a.to_dict(), b.to_dict()
    diff = [k for k in da if k not in _FREE_FIELDS and da[k] != db[k]]
    if diff:
        detail = ", ".join(f"{k}: {db[k]!r} vs {da[k]!r}" for k in diff)
        raise CheckpointError(f"{source} was trained with another configuration ({detail}); "
                              "build the extractor from the checkpoint's config instead")


def _extractors(policy: torch.nn.Module) -> list[OCDriveExtractor]:
    found = []
    for attr in ("features_extractor", "pi_features_extractor", "vf_features_extractor"):
        ex = getattr(policy, attr, None)
        if isinstance(ex, OCDriveExtractor) and all(ex is not e for e in found):
            found.append(ex)
    return found


def load_bc_weights(ppo_model: Any, checkpoint_dir: str | os.PathLike, action_head: bool = True) -> dict[str, Any]:
    """Copy a behavioural-cloning checkpoint into a PPO (or any SB3 actor-critic) policy.

    Every :class:`OCDriveExtractor` of the policy (one when features are shared, PPO's default;
    the actor's and the critic's otherwise) gets the checkpoint's weights. If ``action_head`` and
    the policy's actor MLP is empty (``net_arch=[]`` or ``dict(pi=[], ...)``), the BC action layer
    is copied into ``action_net`` too, so that PPO's initial action distribution is the BC
    policy's softmax. The value head stays fresh.

    Returns what was copied: ``{"model", "extractors", "action_head"}``. Raises
    :class:`~ocdrive_agents.policies.CheckpointError` if the checkpoint holds another model or
    another configuration of it than the extractor's.
    """
    policy = getattr(ppo_model, "policy", ppo_model)
    extractors = _extractors(policy)
    if not extractors:
        raise CheckpointError("the policy has no OCDriveExtractor; build PPO with policy_kwargs="
                              "dict(features_extractor_class=OCDriveExtractor, ...)")
    bc_model, _ = load_checkpoint(checkpoint_dir)
    source = f"checkpoint {str(checkpoint_dir)!r}"
    for ex in extractors:
        if ex.config.name != bc_model.config.name:
            raise CheckpointError(f"{source} holds model {bc_model.config.name!r}, but the PPO policy's "
                                  f"extractor is {ex.config.name!r}; build PPO with features_extractor_kwargs="
                                  f"dict(model={bc_model.config.name!r})")
        _check_same_architecture(ex.config, bc_model.config, source)
    state = bc_model.state_dict()
    for ex in extractors:
        ex.model.load_state_dict(state)  # copies into the extractor's own tensors, on its device
        ex._bc_state = None
    copied_head = False
    action_net = getattr(policy, "action_net", None)
    mlp = getattr(policy, "mlp_extractor", None)
    pi_layers = len(getattr(mlp, "policy_net", [])) if mlp is not None else -1
    if (action_head and isinstance(action_net, torch.nn.Linear) and pi_layers == 0
            and tuple(action_net.weight.shape) == tuple(bc_model.action_head.weight.shape)):
        with torch.no_grad():
            action_net.weight.copy_(bc_model.action_head.weight)
            action_net.bias.copy_(bc_model.action_head.bias)
        copied_head = True
    return {"model": bc_model.config.name, "extractors": len(extractors), "action_head": copied_head}


__all__ = ["OCDriveExtractor", "load_bc_weights"]
