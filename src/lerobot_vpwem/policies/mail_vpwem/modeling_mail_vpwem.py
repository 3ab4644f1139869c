"""MaIL-VPWEM policy: VPWEM's policy (memory, training path, stateful inference) with a Mamba denoiser."""

from __future__ import annotations

from lerobot_vpwem.nn.mamba_backend import select_mamba_backend
from lerobot_vpwem.nn.mamba_denoiser import MambaDenoiser
from lerobot_vpwem.policies.mail_vpwem.configuration_mail_vpwem import MailVpwemConfig
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemModel, VpwemPolicy


class MailVpwemModel(VpwemModel):
    def make_denoiser(self, config: MailVpwemConfig) -> MambaDenoiser:
        return MambaDenoiser(
            **self.denoiser_layout(config),
            n_layers=config.mamba_layers,
            d_state=config.mamba_d_state,
            d_conv=config.mamba_d_conv,
            expand=config.mamba_expand,
            dropout=config.denoiser_dropout,
            backend=select_mamba_backend(config.mamba_backend, config.device),
        )


class MailVpwemPolicy(VpwemPolicy):
    config_class = MailVpwemConfig
    name = "mail_vpwem"
    model_class = MailVpwemModel
