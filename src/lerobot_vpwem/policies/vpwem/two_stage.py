"""Stage 1 -> stage 2: what a stage-2 run takes from its stage-1 checkpoint.

Stage 1 is any VPWEM-family checkpoint (typically `use_episodic_memory=false`, a short-context run). Stage 2
takes its encoder, EMA weights when it has them (what its evaluation used), and its observation
normalisation: the frozen encoder only means what stage 1 taught it on inputs normalised the same way.
"""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.normalize_processor import NormalizerProcessorStep
from lerobot.utils.constants import OBS_PREFIX
from safetensors.torch import load_file
from torch import Tensor, nn

PREPROCESSOR_FILE = "policy_preprocessor.json"
WEIGHTS_FILE = "model.safetensors"


def _checkpoint_dir(path: str | Path) -> Path:
    directory = Path(path)
    if not (directory / WEIGHTS_FILE).is_file():
        raise FileNotFoundError(
            f"`frozen_encoder_path` {directory} holds no {WEIGHTS_FILE}. Pass a stage-1 checkpoint folder, e.g. "
            "`outputs/stage1/checkpoints/last/pretrained_model`."
        )
    return directory


def load_frozen_encoder(encoder: nn.Module, path: str | Path) -> None:
    """Copy the stage-1 encoder weights (its EMA copy if it has one) into ``encoder`` and freeze it."""
    weights = load_file(_checkpoint_dir(path) / WEIGHTS_FILE)
    for prefix in ("ema.model.encoder.", "model.encoder."):
        state = {key[len(prefix) :]: value for key, value in weights.items() if key.startswith(prefix)}
        if state:
            break
    else:
        raise ValueError(f"{path} has no VPWEM observation encoder (no `model.encoder.*` weights).")
    try:
        encoder.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise ValueError(
            f"The stage-1 encoder in {path} does not fit this policy's encoder; stage 2 must use the same inputs "
            f"(cameras, state keys) and encoder fields (dim_model, vision_backbone, spatial_softmax_num_keypoints, "
            f"use_group_norm, crop/resize) as stage 1.\n{error}"
        ) from error
    encoder.requires_grad_(False)


def load_stage1_normalizer(path: str | Path) -> NormalizerProcessorStep:
    """The normaliser step of the stage-1 preprocessor (stats and modes exactly as stage 1 trained with)."""
    directory = _checkpoint_dir(path)
    if not (directory / PREPROCESSOR_FILE).is_file():
        raise FileNotFoundError(
            f"{directory} has no {PREPROCESSOR_FILE}: stage 2 needs the stage-1 observation normalisation. Use a "
            "checkpoint written by lerobot-train (or lerobot-vpwem-train)."
        )
    pipeline = PolicyProcessorPipeline.from_pretrained(directory, config_filename=PREPROCESSOR_FILE)
    for step in pipeline.steps:
        if isinstance(step, NormalizerProcessorStep):
            return step
    raise ValueError(f"The preprocessor in {directory} has no normaliser step.")


def stage1_observation_stats(path: str | Path) -> dict[str, dict[str, Tensor]]:
    """Normalisation stats of every observation key stage 1 normalised."""
    stats = load_stage1_normalizer(path).stats
    return {key: {name: torch.as_tensor(v) for name, v in value.items()} for key, value in stats.items() if key.startswith(OBS_PREFIX)}
