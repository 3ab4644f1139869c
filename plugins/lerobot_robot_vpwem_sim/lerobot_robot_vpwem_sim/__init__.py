"""``--robot.type=vpwem_sim``: a bundled memory task as a LeRobot robot (see ``lerobot_vpwem.deploy.sim_task``)."""

from lerobot_robot_vpwem_sim.config_vpwem_sim import VpwemSimConfig
from lerobot_robot_vpwem_sim.vpwem_sim import VpwemSim

__all__ = ["VpwemSim", "VpwemSimConfig"]
