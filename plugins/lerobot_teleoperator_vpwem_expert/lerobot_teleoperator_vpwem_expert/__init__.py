"""``--teleop.type=vpwem_expert``: the scripted expert of the task a ``vpwem_sim`` robot simulates."""

from lerobot_teleoperator_vpwem_expert.config_vpwem_expert import VpwemExpertConfig
from lerobot_teleoperator_vpwem_expert.vpwem_expert import VpwemExpert

__all__ = ["VpwemExpert", "VpwemExpertConfig"]
