from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("vpwem_expert")
@dataclass(kw_only=True)
class VpwemExpertConfig(TeleoperatorConfig):
    """Drives the connected ``vpwem_sim`` robot's task (the one whose ``--robot.id`` equals ``--teleop.id``
    when several are connected) with its privileged scripted expert, as ``lerobot-vpwem-collect`` does."""

    noise: float | None = None  # relative action noise; default per task (lerobot_vpwem.envs.experts.DEFAULT_NOISE)
    seed: int = 0  # episode i's noise stream uses seed `seed + i`
