"""Small builders shared by the tests: configs and synthetic training batches (no dataset needed)."""

from __future__ import annotations

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

STATE_DIM, ACTION_DIM = 5, 2


def tiny_config(images: bool = False, **overrides) -> VpwemConfig:
    features = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
    if images:
        features["observation.images.cam"] = PolicyFeature(FeatureType.VISUAL, (3, 24, 24))
    kwargs = dict(
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        device="cpu",
        dim_model=32,
        denoiser_layers=2,
        denoiser_heads=2,
        compressor_heads=2,
        cache_size=4,
        max_history_frames=24,
        subsample_ratio=3,
        num_train_timesteps=10,
        spatial_softmax_num_keypoints=8,
        vision_backbone="resnet18",
    )
    kwargs.update(overrides)
    return VpwemConfig(**kwargs)


def tiny_policy(seed: int = 0, fps: int = 10, **overrides) -> VpwemPolicy:
    torch.manual_seed(seed)
    policy = VpwemPolicy(tiny_config(**overrides))
    policy.dataset_fps = fps
    return policy


def history_batch(config: VpwemConfig, episodes: dict[str, torch.Tensor], current: torch.Tensor, fps: int = 10):
    """Slice LeRobot-style training samples out of whole episodes.

    episodes: key -> (B, E, ...) one episode per row; current: (B,) frame index per row. History offsets are
    clamped at the episode start with `*_is_pad` flags, exactly as LeRobotDataset does.
    """
    offsets = torch.tensor(config.observation_delta_indices)
    frames = current[:, None] + offsets[None, :]  # (B, T)
    is_pad = frames < 0
    index = frames.clamp(min=0)
    batch = {}
    for key, value in episodes.items():
        gather = index.view(*index.shape, *([1] * (value.dim() - 2))).expand(-1, -1, *value.shape[2:])
        batch[key] = value.gather(1, gather)
        batch[f"{key}_is_pad"] = is_pad
    batch["action"] = torch.randn(current.shape[0], config.n_action_tokens, config.action_feature.shape[0])
    batch["action_is_pad"] = torch.zeros(current.shape[0], config.n_action_tokens, dtype=torch.bool)
    batch["timestamp"] = current.float() / fps
    return batch
