"""Where every dataset frame sits in its episode, and LeRobot's delta-window semantics on whole batches.

LeRobotDataset answers one item at a time: the frames at ``index + delta`` clamped into the item's episode,
with ``<key>_is_pad`` True where the offset left the episode. ``EpisodeBounds.query`` does the same for a
batch of global frame indices at once, so in-memory tables (the embedding store, the in-memory training
dataset) can be gathered without a per-item Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class EpisodeBounds:
    """Per global frame index (the dataset's ``index`` column): its episode's first and one-past-last index."""

    start: Tensor  # (N,) long
    end: Tensor  # (N,) long

    @classmethod
    def from_meta(cls, meta) -> EpisodeBounds:
        """From a LeRobotDatasetMetadata: episodes' ``dataset_from_index`` / ``dataset_to_index``."""
        starts = torch.as_tensor(list(meta.episodes["dataset_from_index"]), dtype=torch.long)
        ends = torch.as_tensor(list(meta.episodes["dataset_to_index"]), dtype=torch.long)
        return cls.from_ranges(starts, ends)

    @classmethod
    def from_ranges(cls, starts: Tensor, ends: Tensor) -> EpisodeBounds:
        """starts / ends (E,): episode e covers global frames [starts[e], ends[e])."""
        n_frames = int(ends.max()) if len(ends) else 0
        start = torch.full((n_frames,), -1, dtype=torch.long)
        end = torch.full((n_frames,), -1, dtype=torch.long)
        for first, last in zip(starts.tolist(), ends.tolist(), strict=True):
            start[first:last], end[first:last] = first, last
        return cls(start=start, end=end)

    @property
    def num_frames(self) -> int:
        return self.start.shape[0]

    @property
    def longest_episode(self) -> int:
        return int((self.end - self.start).max()) if self.num_frames else 0

    def frame_index(self, index: Tensor) -> Tensor:
        """(...) global indices -> their frame index inside the episode."""
        return index - self.start.to(index.device)[index]

    def query(self, index: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
        """LeRobot's ``_get_query_indices`` for a batch.

        index (B,) global frame indices; offsets (T,) frame deltas. Returns (B, T) global indices clamped into
        each row's episode (first/last-frame copies) and (B, T) bool, True where the offset left the episode.
        """
        start = self.start.to(index.device)[index][:, None]  # (B, 1)
        end = self.end.to(index.device)[index][:, None]
        wanted = index[:, None] + offsets.to(index.device)[None, :]  # (B, T)
        is_pad = (wanted < start) | (wanted >= end)
        return torch.minimum(torch.maximum(wanted, start), end - 1), is_pad
