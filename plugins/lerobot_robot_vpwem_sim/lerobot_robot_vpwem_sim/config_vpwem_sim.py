from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.robots.config import RobotConfig

from lerobot_vpwem.deploy.sim_task import SimTaskEnv
from lerobot_vpwem.envs import CueRecallEnv


@RobotConfig.register_subclass("vpwem_sim")
@dataclass(kw_only=True)
class VpwemSimConfig(RobotConfig):
    """The task takes the same flags as ``lerobot-eval``'s env, under ``--robot.env``
    (``--robot.env.type=cue_recall --robot.env.go_step=40``)."""

    env: SimTaskEnv = field(default_factory=CueRecallEnv)
    seed: int = 0  # env episode i is reset with seed `seed + i`; replay episode k of a recording with seed + k
    # Length of one episode's wall-clock window; default: the task's episode_length / fps. Pass the same
    # value as --dataset.episode_time_s.
    episode_time_s: float | None = None
    log_path: Path | None = None  # append every finished episode as one JSON line (success, actions, latency)
