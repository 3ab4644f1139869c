"""lerobot-vpwem: VPWEM (working + episodic memory) diffusion policies for LeRobot.

Importing the package registers, with LeRobot's registries:
- the policy types ``vpwem`` and ``mail_vpwem`` (configs only; modeling/processor modules are imported
  lazily by LeRobot's factory);
- the env types shipped with the package (``cue_recall``, ``reacher_memory``) and their gym ids.
"""

from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.mail_vpwem.configuration_mail_vpwem import MailVpwemConfig
from lerobot_vpwem import envs  # noqa: F401  (registers env configs and gym ids)

__all__ = ["MailVpwemConfig", "VpwemConfig"]
