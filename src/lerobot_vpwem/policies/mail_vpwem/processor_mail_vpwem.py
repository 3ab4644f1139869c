"""Pre/post-processing for MaIL-VPWEM: exactly VPWEM's (LeRobot's standard steps)."""

from lerobot_vpwem.policies.vpwem.processor_vpwem import make_vpwem_pre_post_processors

# LeRobot looks the factory up by name (`make_{type}_pre_post_processors`) in this module.
make_mail_vpwem_pre_post_processors = make_vpwem_pre_post_processors

__all__ = ["make_mail_vpwem_pre_post_processors"]
