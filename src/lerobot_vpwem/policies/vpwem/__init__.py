from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig

__all__ = ["VpwemConfig"]
