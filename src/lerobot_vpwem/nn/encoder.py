"""Per-frame observation encoder: every camera and the low-dimensional state fused into one D-vector."""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionRgbEncoder
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from lerobot_vpwem.nn.entity_state import EntityStateEncoder
from lerobot_vpwem.nn.mlp import mish_mlp


class ObservationEncoder(nn.Module):
    """One ResNet + spatial-softmax encoder per camera (LeRobot's ``DiffusionRgbEncoder``: GroupNorm, random
    crop in training, centre crop in eval), an MLP on the concatenated state vectors (or, with
    ``state_entities``, the entity encoder of ``nn/entity_state.py``), and a fusion MLP.

    State-only datasets simply have no camera branch.
    """

    def __init__(self, config):
        super().__init__()
        dim = config.dim_model
        self.image_keys = sorted(config.image_features)
        self.low_dim_keys = [
            key for key, ft in ((OBS_STATE, config.robot_state_feature), (OBS_ENV_STATE, config.env_state_feature)) if ft
        ]
        self.cameras = nn.ModuleList([DiffusionRgbEncoder(config) for _ in self.image_keys])
        low_dim = sum(config.input_features[key].shape[0] for key in self.low_dim_keys)
        self.low_dim_mlp = self.entity_state = None
        low_dim_features = 0
        if config.state_entities:
            robot = config.robot_state_feature
            self.entity_state = EntityStateEncoder(
                robot.shape[0] if robot else 0,
                config.env_state_feature.shape[0],
                config.state_entities,
                config.state_entity_size,
                dim,
                config.state_entity_heads,
                slot_in_values=config.state_entity_slots == "keys_values",
                key_dropout=config.state_entity_key_dropout,
                qk_norm=config.state_entity_qk_norm,
            )
            low_dim_features = self.entity_state.feature_dim
        elif self.low_dim_keys:
            self.low_dim_mlp = mish_mlp(low_dim, dim)
            low_dim_features = dim
        fused = sum(cam.feature_dim for cam in self.cameras) + low_dim_features
        self.fuse = mish_mlp(fused, dim)

    @property
    def input_keys(self) -> list[str]:
        return [*self.image_keys, *self.low_dim_keys]

    def forward(self, observation: dict[str, Tensor], entity_query_bias: Tensor | None = None) -> Tensor:
        """observation: key -> (N, ...) for one frame per row (images (N, C, H, W), states (N, d));
        entity_query_bias (N, D): added to the entity encoder's query. Returns (N, D)."""
        features = [camera(observation[key]) for key, camera in zip(self.image_keys, self.cameras, strict=True)]
        if self.entity_state is not None:
            features.append(
                self.entity_state(observation.get(OBS_STATE), observation[OBS_ENV_STATE], entity_query_bias)
            )
        elif self.low_dim_mlp is not None:
            features.append(self.low_dim_mlp(torch.cat([observation[key] for key in self.low_dim_keys], dim=-1)))
        return self.fuse(torch.cat(features, dim=-1))
