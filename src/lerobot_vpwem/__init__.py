"""lerobot-vpwem: VPWEM (working + episodic memory) diffusion policies for LeRobot.

Importing the package registers, with LeRobot's registries:
- the policy types ``vpwem`` and ``mail_vpwem`` (configs only; modeling/processor modules are imported
  lazily by LeRobot's factory);
- the env types shipped with the package (``cue_recall``, ``reacher_memory``, ``mikasa``) and their gym ids.

It also shortens LeRobot's torchcodec traceback to one line where torchcodec cannot load (``video_backend``).
"""

from lerobot_vpwem.video_backend import shorten_torchcodec_fallback_warning

shorten_torchcodec_fallback_warning()

from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig  # noqa: E402
from lerobot_vpwem.policies.mail_vpwem.configuration_mail_vpwem import MailVpwemConfig  # noqa: E402
from lerobot_vpwem import envs  # noqa: E402, F401  (registers env configs and gym ids)

__all__ = ["MailVpwemConfig", "VpwemConfig"]
