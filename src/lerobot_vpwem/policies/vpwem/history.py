"""Which history frames a training sample pushes into the memory compressor.

A training sample at episode frame t carries a dense history of T frames (offsets -(T-1)..0, clamped at the
episode start with ``*_is_pad`` flags). Frames <= t - L have left the working window. They are grouped into
segments [k*r, (k+1)*r) counted from the episode start, and one frame per segment is pushed, oldest first:
- "first": the segment's first frame, exactly what inference pushes (it pushes frame k*r once it leaves the
  window);
- "random": a uniform frame of the segment among those that have left the window (the paper's
  robustness trick).
Segments whose frames fall before the history cut (t - T + 1) are dropped, like inference's FIFO caches would
have long forgotten their oldest entries anyway.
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


def select_memory_frames(
    current: Tensor,
    history_len: int,
    n_obs_steps: int,
    ratio: int,
    n_slots: int,
    choice: str,
    generator: torch.Generator | None = None,
) -> MemoryFrames:
    """current (B,) long: the sample's episode frame index t. Returns K = n_slots pushes per row."""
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
