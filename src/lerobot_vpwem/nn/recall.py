"""Auxiliary recall loss: can a pushed frame be read back from the episodic memory?

The diffusion loss only rewards the memory for what the current action needs, and memory frames that matter
much later (a cue at the start of the episode) get no signal until then. The recall head asks the memory, at
every training sample, for one frame the sample pushed, drawn at random, given that frame's time stamp, and
is scored against the frame's (detached) embedding as the compressor saw it. The head is small on purpose:
what it cannot read from the memory, the memory has to hold.

Most of a frame is predictable from its time stamp alone (in a memory task, every episode looks alike between
the cue and the go step), so a plain reconstruction mostly rewards the head for learning that shared part.
``residual=True`` fits a time-only prior alongside and asks the memory only for what the prior misses,
scaled to unit variance over the batch: the part of the frame that differs between episodes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn

class MemoryRecallHead(nn.Module):
    def __init__(self, dim: int, n_tokens: int, residual: bool = False):
        super().__init__()
        self.time_embedding = DiffusionSinusoidalPosEmb(dim)
        self.net = nn.Sequential(nn.Linear((n_tokens + 1) * dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        # The time-only prediction of a frame (residual target only).
        self.prior = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim)) if residual else None

    def forward(self, memory: Tensor, timesteps: Tensor) -> Tensor:
        """memory (B, M, D), timesteps (B,) -> the recalled frame embedding (B, D) (residual: its deviation)."""
        query = self.time_embedding(timesteps.float()).to(memory.dtype)  # (B, D)
        return self.net(torch.cat([memory.flatten(1), query], dim=1))

    def loss(self, memory: Tensor, frames: Tensor, timesteps: Tensor, valid: Tensor) -> Tensor:
        """Per-sample recall error (B,) of one pushed frame drawn uniformly per row; 0 for rows with no push.

        frames (B, K, D) the pushed frames' embeddings, timesteps (B, K), valid (B, K)."""
        has_push = valid.any(dim=1)  # (B,)
        weights = valid.float() + (~has_push)[:, None].float()  # rows with no push draw any slot, then get 0
        slot = torch.multinomial(weights, 1).squeeze(1)  # (B,)
        rows = torch.arange(valid.shape[0], device=valid.device)
        drawn = timesteps[rows, slot]  # (B,)
        target = F.layer_norm(frames[rows, slot], frames.shape[-1:]).detach()  # (B, D) as the compressor stamps it
        error = torch.zeros_like(target[:, 0])
        if self.prior is not None:
            prior = self.prior(self.time_embedding(drawn.float()).to(target.dtype))  # (B, D)
            error = F.mse_loss(prior, target, reduction="none").mean(dim=1)
            residual = (target - prior).detach()
            scale = residual[has_push].std(dim=0, keepdim=True).clamp(min=1e-3) if int(has_push.sum()) > 1 else 1.0
            target = residual / scale
        error = error + F.mse_loss(self(memory, drawn), target, reduction="none").mean(dim=1)
        return torch.where(has_push, error, torch.zeros_like(error))
