"""Pre/post-processing pipelines for VPWEM: LeRobot's standard steps, nothing policy-specific.

Rename -> add batch dim -> device -> normalise on the way in; unnormalise -> CPU on the way out. Input
validation (missing cameras, shapes, NaNs) lives in the policy because it needs the policy's time structure.
A stage-2 run (``frozen_encoder_path``) normalises observations with the stage-1 statistics, because its frozen
encoder only means what stage 1 taught it on inputs normalised that way; actions use this dataset's.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.vpwem.two_stage import stage1_observation_stats


def make_vpwem_pre_post_processors(
    config: VpwemConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    if config.frozen_encoder_path is not None:
        dataset_stats = {**(dataset_stats or {}), **stage1_observation_stats(config.frozen_encoder_path)}
    return make_default_pre_post_processors(config, dataset_stats)
