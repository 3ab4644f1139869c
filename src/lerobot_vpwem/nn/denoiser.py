"""Chi-style causal transformer noise predictor with memory condition tokens.

Condition tokens are ``[diffusion step, episodic memory x M, working memory x L]`` (M = 0 without episodic
memory); with ``memory_fusion="mlp"`` every working-memory token first gets a residual MLP of itself and the
whole memory. Action tokens a_{t-L+1} .. a_{t+H-1} attend causally to each other and, through cross-attention,
to the step and memory tokens always and to working-memory frame j only if it is not newer than the action.
With ``frame_conditioned_actions`` every action token's input also gets a linear projection of its own frame's
condition token (:func:`action_frame_index`), besides reading the condition tokens by attention.
The condition-token interface (``MemoryConditionedDenoiser``) is shared with ``mamba_denoiser``.
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn


def condition_visibility_mask(n_action_tokens: int, n_memory_tokens: int, n_obs_tokens: int) -> Tensor:
    """(T_a, 1 + M + L) bool, True where an action token may NOT attend (nn.Transformer convention).

    Action token i and working-memory token j sit at time offsets i - (L - 1) and j - (L - 1).
    """
    action_time = torch.arange(n_action_tokens)[:, None]
    obs_time = torch.arange(n_obs_tokens)[None, :]
    obs_hidden = obs_time > action_time  # (T_a, L)
    always_visible = torch.zeros(n_action_tokens, 1 + n_memory_tokens, dtype=torch.bool)
    return torch.cat([always_visible, obs_hidden], dim=1)


def action_frame_index(n_action_tokens: int, n_obs_tokens: int) -> Tensor:
    """(T_a,) the working-memory frame each action token is aligned with: action token i and frame j sit at time
    offsets i - (L - 1) and j - (L - 1), so past actions get the frame of their step and every future action
    the newest frame. ``condition_visibility_mask`` lets each action token see exactly frames <= this one."""
    return torch.arange(n_action_tokens).clamp(max=n_obs_tokens - 1)


def condition_mixing_mask(n_memory_tokens: int, n_obs_tokens: int) -> Tensor:
    """(M + L, M + L) bool, True where a condition token may NOT attend (nn.Transformer convention).

    Memory tokens see the memory only; working-memory frame j sees the memory and frames <= j. Mixing
    therefore never shows a token a frame newer than itself, so ``condition_visibility_mask`` still holds.
    """
    time = torch.cat([torch.full((n_memory_tokens,), -1), torch.arange(n_obs_tokens)])  # memory before frame 0
    return time[None, :] > time[:, None]


class MemoryConditionedDenoiser(nn.Module):
    """The interface every noise predictor shares, and the one way they all read memory.

    ``encode_condition`` runs once per decision; ``forward(noisy_actions, steps, condition)`` once per
    denoising step. Subclasses call ``_build_condition_inputs`` where they create their layers.
    """

    def _build_condition_inputs(
        self,
        dim: int,
        n_memory_tokens: int,
        n_obs_tokens: int,
        layers: int,
        heads: int,
        dropout: float,
        memory_fusion: str = "none",
        frame_conditioned_actions: bool = False,
        n_action_tokens: int = 0,
    ) -> None:
        self.n_memory_tokens = n_memory_tokens
        self.memory_in = nn.Linear(dim, dim) if n_memory_tokens > 0 else None
        # In the cross-attention the frames compete with the diffusion-step token (and each other) for every
        # action token's attention, and the encoder learns only through that softmax: offline, on MIKASA
        # RememberColor9 with the cue visible, the state encoder learned to read the cued cube through it on 2 of
        # 3 seeds, with the frame also added to the action token on 3 of 3 (docs/results/state_encoder_probe.md).
        self.frame_to_actions = nn.Linear(dim, dim) if frame_conditioned_actions else None
        if frame_conditioned_actions:
            self.register_buffer("action_frames", action_frame_index(n_action_tokens, n_obs_tokens), persistent=False)
        self.obs_in = nn.Linear(dim, dim)
        self.memory_fusion = None
        if memory_fusion == "mlp":
            if n_memory_tokens == 0:
                raise ValueError("memory_fusion='mlp' mixes the episodic memory into the working memory: it needs memory tokens.")
            # [frame, memory_1 .. memory_M] -> a residual on the frame token
            self.memory_fusion = nn.Sequential(
                nn.Linear((1 + n_memory_tokens) * dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim)
            )
        self.condition_encoder = None
        if layers > 0:
            layer = nn.TransformerEncoderLayer(
                dim, heads, 4 * dim, dropout, activation="gelu", batch_first=True, norm_first=True
            )
            self.condition_encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
            self.register_buffer("mixing_mask", condition_mixing_mask(n_memory_tokens, n_obs_tokens), persistent=False)

    def action_inputs(self, actions: Tensor, condition: Tensor) -> Tensor:
        """The action tokens' input embeddings (B, T_a, D), plus, with ``frame_conditioned_actions``, the
        projection of each token's own frame's condition token (condition (B, M + L, D))."""
        if self.frame_to_actions is None:
            return actions
        frames = condition[:, self.n_memory_tokens :].index_select(1, self.action_frames)  # (B, T_a, D)
        return actions + self.frame_to_actions(frames)

    def encode_condition(self, working: Tensor, episodic: Tensor | None) -> Tensor:
        """Step-independent condition tokens, computed once per decision.

        working (B, L, D); episodic (B, M, D) or None without episodic memory. Returns (B, M + L, D).
        """
        if self.memory_in is not None and episodic is None:
            raise ValueError("This denoiser was built with episodic memory; pass the memory tokens.")
        if self.memory_fusion is not None:
            memory = episodic.flatten(1).unsqueeze(1).expand(-1, working.shape[1], -1)  # (B, L, M * D)
            working = working + self.memory_fusion(torch.cat([working, memory], dim=-1))  # frame j sees only itself
        tokens = [self.obs_in(working)]
        if self.memory_in is not None:
            tokens.insert(0, self.memory_in(episodic))
        condition = torch.cat(tokens, dim=1)
        if self.condition_encoder is not None:
            condition = self.condition_encoder(condition, mask=self.mixing_mask)
        return condition


class CausalTransformerDenoiser(MemoryConditionedDenoiser):
    def __init__(
        self,
        action_dim: int,
        n_action_tokens: int,
        n_obs_tokens: int,
        n_memory_tokens: int,
        dim: int,
        n_layers: int,
        heads: int,
        dropout: float,
        attn_dropout: float,
        condition_layers: int = 0,
        condition_heads: int = 4,
        memory_fusion: str = "none",
        frame_conditioned_actions: bool = False,
    ):
        super().__init__()
        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.zeros(1, n_action_tokens, dim))
        self.step_embedding = DiffusionSinusoidalPosEmb(dim)
        self._build_condition_inputs(
            dim, n_memory_tokens, n_obs_tokens, condition_layers, condition_heads, attn_dropout, memory_fusion,
            frame_conditioned_actions, n_action_tokens,
        )
        self.cond_pos = nn.Parameter(torch.zeros(1, 1 + n_memory_tokens + n_obs_tokens, dim))
        self.cond_mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))
        self.embed_dropout = nn.Dropout(dropout)
        layer = nn.TransformerDecoderLayer(
            dim, heads, 4 * dim, attn_dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, n_layers)
        self.out_norm = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, action_dim)
        self.register_buffer(
            "causal_mask", torch.triu(torch.ones(n_action_tokens, n_action_tokens, dtype=torch.bool), 1), persistent=False
        )
        self.register_buffer(
            "cond_mask", condition_visibility_mask(n_action_tokens, n_memory_tokens, n_obs_tokens), persistent=False
        )
        self.apply(_init_weights)
        nn.init.normal_(self.action_pos, std=0.02)
        nn.init.normal_(self.cond_pos, std=0.02)

    def forward(self, noisy_actions: Tensor, steps: Tensor, condition: Tensor) -> Tensor:
        """noisy_actions (B, T_a, A); steps (B,) diffusion steps; condition (B, M + L, D). Returns (B, T_a, A)."""
        step_token = self.step_embedding(steps.float()).unsqueeze(1).to(condition.dtype)  # (B, 1, D)
        cond = torch.cat([step_token, condition], dim=1) + self.cond_pos
        cond = self.cond_mlp(self.embed_dropout(cond))
        x = self.embed_dropout(self.action_inputs(self.action_in(noisy_actions), condition) + self.action_pos)
        x = self.decoder(x, cond, tgt_mask=self.causal_mask, memory_mask=self.cond_mask)
        return self.action_out(self.out_norm(x))


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
