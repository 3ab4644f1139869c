"""MaIL-style decoder-only Mamba noise predictor (Jia et al., CoRL 2024) with memory condition tokens.

One sequence ``[diffusion step, episodic memory x M, working memory x L, noisy actions x T_a]`` plus learned
positions goes through ``n_layers`` pre-LayerNorm residual Mamba blocks and a final LayerNorm; a Linear head
reads the action positions. A Mamba scan is causal, so the condition tokens come first: every action token
has seen the whole condition, and an action token sees only the actions before it.
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn

from lerobot_vpwem.nn.denoiser import MemoryConditionedDenoiser, _init_weights
from lerobot_vpwem.nn.mamba_backend import make_mamba_mixer


class PreNormResidual(nn.Module):
    """x + mixer(LayerNorm(x)): MaIL's block shape (mambapy's own ResidualBlock uses RMSNorm instead)."""

    def __init__(self, dim: int, mixer: nn.Module):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.mixer = mixer

    def forward(self, x: Tensor) -> Tensor:
        return x + self.mixer(self.norm(x))


class MambaDenoiser(MemoryConditionedDenoiser):
    def __init__(
        self,
        action_dim: int,
        n_action_tokens: int,
        n_obs_tokens: int,
        n_memory_tokens: int,
        dim: int,
        n_layers: int,
        d_state: int,
        d_conv: int,
        expand: int,
        dropout: float,
        backend: str,
        condition_layers: int = 0,
        condition_heads: int = 4,
        memory_fusion: str = "none",
        frame_conditioned_actions: bool = False,
    ):
        super().__init__()
        self.n_action_tokens = n_action_tokens
        self.backend = backend
        self.action_in = nn.Linear(action_dim, dim)
        # As in MaIL: a sinusoid of the diffusion step, then an MLP.
        self.step_embedding = nn.Sequential(
            DiffusionSinusoidalPosEmb(dim), nn.Linear(dim, 2 * dim), nn.Mish(), nn.Linear(2 * dim, dim)
        )
        self._build_condition_inputs(
            dim, n_memory_tokens, n_obs_tokens, condition_layers, condition_heads, dropout, memory_fusion,
            frame_conditioned_actions, n_action_tokens,
        )
        self.pos = nn.Parameter(torch.zeros(1, 1 + n_memory_tokens + n_obs_tokens + n_action_tokens, dim))
        self.embed_dropout = nn.Dropout(dropout)
        self.out_norm = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, action_dim)
        self.apply(_init_weights)  # before the mixers exist: they keep their own (dt / A_log) initialisation
        nn.init.normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList(
            [PreNormResidual(dim, make_mamba_mixer(backend, dim, d_state, d_conv, expand)) for _ in range(n_layers)]
        )

    def forward(self, noisy_actions: Tensor, steps: Tensor, condition: Tensor) -> Tensor:
        """noisy_actions (B, T_a, A); steps (B,) diffusion steps; condition (B, M + L, D). Returns (B, T_a, A)."""
        if self.backend == "mamba_ssm" and not noisy_actions.is_cuda:
            raise RuntimeError(
                "This Mamba denoiser was built with mamba_backend='mamba_ssm', whose kernels need CUDA tensors; "
                "build the policy for CPU with `mamba_backend='auto'` or 'mambapy' (the weights load unchanged)."
            )
        step_token = self.step_embedding(steps.float()).unsqueeze(1).to(condition.dtype)  # (B, 1, D)
        actions = self.action_inputs(self.action_in(noisy_actions), condition)  # (B, T_a, D)
        x = torch.cat([step_token, condition, actions], dim=1) + self.pos  # (B, 1+M+L+T_a, D)
        x = self.embed_dropout(x)
        for block in self.blocks:
            x = block(x)
        return self.action_out(self.out_norm(x[:, -self.n_action_tokens :]))  # (B, T_a, A)
