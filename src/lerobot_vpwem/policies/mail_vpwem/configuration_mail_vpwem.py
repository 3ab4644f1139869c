"""Configuration of MaIL-VPWEM: DP-VPWEM with MaIL's decoder-only Mamba denoiser instead of the transformer.

Everything but the denoiser (encoder, compressor, time structure, diffusion, EMA, optimiser) is shared with
DP-VPWEM (``MemoryPolicyConfig``), ``denoiser_dropout`` (the input-embedding dropout) included; the
transformer's own fields are not part of this config. With ``use_episodic_memory=false`` this is the plain
MaIL baseline on the same encoder. Unset, the memory options keep the paper's behaviour here (``memory_recipe``
is ``PAPER_RECIPE``): with memory batch-norm the encoder gradient did not lift MaIL-VPWEM's seeds on CueRecall,
and the gate + BPTT that carry its memory to delay 100 were not measured at delay 38 (docs/memory_sweep.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from lerobot_vpwem.nn.mamba_backend import MAMBA_BACKENDS
from lerobot_vpwem.policies.vpwem.configuration_vpwem import MemoryPolicyConfig, _choice, _require


@PreTrainedConfig.register_subclass("mail_vpwem")
@dataclass
class MailVpwemConfig(MemoryPolicyConfig):
    # --- Mamba denoiser (defaults: MaIL as copied in the VPWEM reference code) ------------------------
    mamba_layers: int = 4
    mamba_d_state: int = 16  # N: SSM state size per channel
    mamba_d_conv: int = 4  # width of the causal depthwise convolution
    mamba_expand: int = 2  # inner width = expand * dim_model
    # "auto": mamba-ssm's CUDA kernels when importable and the policy device is CUDA, else pure-PyTorch mambapy.
    # Both have the same parameters, so a checkpoint trained with one runs with the other.
    mamba_backend: str = "auto"

    def __post_init__(self):
        super().__post_init__()
        for name in ("mamba_layers", "mamba_d_state", "mamba_d_conv", "mamba_expand"):
            _require(getattr(self, name) >= 1, f"`{name}` must be >= 1, got {getattr(self, name)}.")
        _choice("mamba_backend", self.mamba_backend, MAMBA_BACKENDS)
