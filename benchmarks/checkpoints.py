"""Load a trained checkpoint (any policy type lerobot-train writes) with its pre/post-processors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

import lerobot_vpwem  # noqa: F401  (registers the vpwem / mail_vpwem policy types for from_pretrained)


def load_policy(path: Path, **config_overrides):
    """``config_overrides`` replace saved config fields before the policy is built (e.g. an inference-only
    ``n_action_steps``), and the config is validated again with them. Returns (policy in eval mode,
    preprocessor, postprocessor)."""
    if not (Path(path) / "config.json").is_file():  # else LeRobot takes it for a hub repo id and says so, offline
        raise SystemExit(
            f"{path} is not a checkpoint folder (no config.json there; relative paths start at {Path.cwd()}): pass "
            "a run's train/checkpoints/<step>/pretrained_model folder."
        )
    config = PreTrainedConfig.from_pretrained(path)
    for name in config_overrides:
        if not hasattr(config, name):
            raise ValueError(f"{config.type!r} configs have no field {name!r}.")
    config = dataclasses.replace(config, **config_overrides)
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(path))
    policy.eval()
    return policy, preprocessor, postprocessor
