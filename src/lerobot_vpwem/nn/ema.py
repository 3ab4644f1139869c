"""Exponential moving average of a module's weights, kept as a registered submodule.

Being a submodule means the EMA copy lives in ``state_dict``: LeRobot's checkpoints (``model.safetensors``)
carry it, ``from_pretrained`` restores it and ``--resume`` continues it, with no extra hooks.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class ExponentialMovingAverage(nn.Module):
    def __init__(self, model: nn.Module, decay: float, warmup: bool = True):
        super().__init__()
        self.model = copy.deepcopy(model).requires_grad_(False)
        self.decay, self.warmup = decay, warmup
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    def current_decay(self) -> float:
        """min(decay, (1 + n) / (10 + n)) with warm-up: early updates track the online weights closely."""
        n = int(self.num_updates)
        return min(self.decay, (1 + n) / (10 + n)) if self.warmup else self.decay

    @torch.no_grad()
    def update(self, online: nn.Module) -> None:
        weight = 1.0 - self.current_decay()
        ema_params, params = list(self.model.parameters()), list(online.parameters())
        torch._foreach_lerp_(ema_params, [p.detach() for p in params], weight)
        for ema_buffer, buffer in zip(self.model.buffers(), online.buffers(), strict=True):
            ema_buffer.copy_(buffer)
        self.num_updates += 1
