"""Discovery shim: LeRobot imports any installed distribution named ``lerobot_policy_*``.

Importing this module registers the ``vpwem`` and ``mail_vpwem`` policy types (and the bundled envs) with LeRobot.
"""

import lerobot_vpwem  # noqa: F401  (import side effect: registrations)
