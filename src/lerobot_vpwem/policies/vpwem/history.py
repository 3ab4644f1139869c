"""Which history frames a training sample pushes into the memory compressor.

At episode frame t, frames <= t - L have left the working window. Inference pushes one frame per segment
[k*r, (k+1)*r) counted from the episode start: the segment's first frame, once it leaves the window.
Training reproduces this from the sample's history in one of two ways (``history_sampling``):

- "strided": the dataset delivers frames t-L, t-L-r, t-L-2r, ... (oldest first, then the window). They hit
  every segment that has left the window exactly once, at the phase (t - L) mod r, so across samples every
  phase is seen, the inference one ((t - L) mod r = 0) included. It loads r times fewer frames.
- "dense": the dataset delivers every frame of the last T; one frame per segment is then picked, the first
  ("first", exactly inference's schedule) or a uniform one among those that left the window ("random",
  the paper's robustness trick).

Slots are right-aligned (a row's pushes occupy its last slots) and frames before the episode start or the
history cut are invalid, like the FIFO caches at inference would hold nothing for them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class MemoryFrames:
    positions: Tensor  # (B, K) long: index into the history axis (0 = oldest fetched frame)
    timesteps: Tensor  # (B, K) long: episode frame index of each pushed frame
    valid: Tensor  # (B, K) bool, right-aligned: each row's pushes occupy its last slots


def strided_memory_frames(current: Tensor, n_slots: int, n_obs_steps: int, ratio: int) -> MemoryFrames:
    """current (B,) long. The history's first ``n_slots`` entries are frames t-L-(K-1)r .. t-L."""
    slot = torch.arange(n_slots, device=current.device)
    timesteps = current[:, None] - n_obs_steps - (n_slots - 1 - slot)[None, :] * ratio  # (B, K)
    valid = timesteps >= 0
    return MemoryFrames(positions=slot.expand_as(timesteps), timesteps=timesteps.clamp(min=0), valid=valid)


def dense_memory_frames(
    current: Tensor,
    n_slots: int,
    n_obs_steps: int,
    ratio: int,
    history_len: int,
    choice: str,
    generator: torch.Generator | None = None,
) -> MemoryFrames:
    """Dense history of ``history_len`` frames. current (B,) long: the sample's episode frame index t.
    Returns K = n_slots pushes per row."""
    lo = (current - (history_len - 1)).clamp(min=0)  # earliest fetched real frame
    last_out = current - n_obs_steps  # newest frame that has left the window (< 0: none yet)
    k_last = torch.div(last_out, ratio, rounding_mode="floor")  # (B,)
    k_first = -torch.div(-lo, ratio, rounding_mode="floor") if choice == "first" else torch.div(lo, ratio, rounding_mode="floor")
    slot = torch.arange(n_slots, device=current.device)
    segment = k_last[:, None] - (n_slots - 1 - slot)[None, :]  # (B, K), newest segment in the last slot
    valid = (segment >= k_first[:, None]) & (last_out[:, None] >= 0)
    start = segment * ratio
    if choice == "first":
        frame = start
    else:
        seg_lo = torch.maximum(start, lo[:, None])
        seg_hi = torch.minimum(start + ratio - 1, last_out[:, None])
        u = torch.rand(segment.shape, generator=generator, device=current.device)
        offset = (u * (seg_hi - seg_lo + 1).clamp(min=1)).long()
        frame = torch.minimum(seg_lo + offset, seg_hi)
    frame = torch.where(valid, frame, lo[:, None])
    positions = frame - current[:, None] + history_len - 1
    return MemoryFrames(positions=positions, timesteps=frame, valid=valid)
