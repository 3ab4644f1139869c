from lerobot_vpwem.policies.mail_vpwem.configuration_mail_vpwem import MailVpwemConfig

__all__ = ["MailVpwemConfig"]
