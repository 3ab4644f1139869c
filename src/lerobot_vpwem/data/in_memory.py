"""A LeRobotDataset held in memory: the same items, gathered by tensor indexing instead of Arrow queries.

``LeRobotDataset.__getitem__`` costs several milliseconds per item even for a 2-frame state window (an Arrow
row query per key and offset), so on a 2-core machine stock ``lerobot-train`` is data-bound on small state
datasets whatever the model does. ``InMemoryLeRobotDataset`` loads every non-video column once into a tensor
indexed by the global frame ``index`` and answers items with LeRobot's own delta-window semantics
(``EpisodeBounds.query``: clamped indices, ``<key>_is_pad``), so a training step reads the same samples as the
stock loader at a fraction of the cost. Everything else (``meta``, ``episodes``, ...) is the wrapped dataset's.
"""

from __future__ import annotations

import logging

import numpy as np
import pyarrow as pa
import torch
from torch import Tensor
from torch.utils.data import Dataset

from lerobot_vpwem.data.episodes import EpisodeBounds

MAX_IN_MEMORY_BYTES = 8 * 2**30


class InMemoryLeRobotDataset(Dataset):
    """Wraps a finalized, non-streaming LeRobotDataset (with its ``delta_indices``).

    ``skip_keys``: features left out of the items (e.g. cameras that a frozen-encoder embedding store
    replaces). Video features must be skipped: decoding a whole video dataset into memory is what the
    embedding store exists to avoid.
    """

    def __init__(self, dataset, skip_keys: tuple[str, ...] = ()):
        self.dataset = dataset
        meta = dataset.meta
        video = [key for key in meta.video_keys if key not in skip_keys]
        if video:
            raise ValueError(
                f"The in-memory training path does not decode videos ({video}). Train the encoder with stock "
                "`lerobot-train`, or train in two stages: `--policy.frozen_encoder_path=<stage-1 checkpoint>` "
                "reads the cameras from the embedding store instead."
            )
        self.bounds = EpisodeBounds.from_meta(meta)
        hf = dataset.hf_dataset
        index = torch.as_tensor(hf.data.column("index").to_numpy(), dtype=torch.long)
        self.index = index  # (n,) global index of each item, in the dataset's (possibly filtered) order
        keys = [
            key
            for key in hf.column_names
            if key not in skip_keys and key not in meta.video_keys and key != "task"
        ]
        self.columns = global_index_columns(dataset, keys, self.bounds.num_frames)
        n_bytes = sum(table.numel() * table.element_size() for table in self.columns.values())
        self.delta_indices = {
            key: torch.as_tensor(offsets, dtype=torch.long)
            for key, offsets in (dataset._ensure_reader().delta_indices or {}).items()
            if key in self.columns
        }
        self.tasks = list(meta.tasks.index)
        self.image_transforms = dataset.image_transforms
        logging.info("In-memory dataset: %d frames, %d columns, %.1f MB", len(index), len(keys), n_bytes / 2**20)

    def __len__(self) -> int:
        return len(self.index)

    def __getattr__(self, name):  # meta, episodes, num_frames, absolute_to_relative_idx, ...: the wrapped dataset's
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def __getitem__(self, idx: int) -> dict:
        absolute = self.index[idx : idx + 1]  # (1,)
        item: dict = {}
        for key, table in self.columns.items():
            offsets = self.delta_indices.get(key)
            if offsets is None:
                item[key] = table[absolute[0]]
                continue
            rows, is_pad = self.bounds.query(absolute, offsets)
            item[key] = table[rows[0]]
            item[f"{key}_is_pad"] = is_pad[0]
        if self.image_transforms is not None:
            for cam in self.dataset.meta.camera_keys:
                if cam in item:
                    item[cam] = self.image_transforms(item[cam])
        item["task"] = self.tasks[int(item["task_index"])]
        return item


def global_index_columns(dataset, keys: list[str], n_frames: int) -> dict[str, Tensor]:
    """Non-video columns of a LeRobotDataset as tensors whose row i is the frame with global ``index`` i.

    Refuses more than MAX_IN_MEMORY_BYTES: a dataset that large trains through stock ``lerobot-train`` or an
    embedding store instead."""
    hf = dataset.hf_dataset
    index = torch.as_tensor(hf.data.column("index").to_numpy(), dtype=torch.long)
    columns, n_bytes = {}, 0
    for key in keys:
        values = torch.stack(list(hf[key])) if key in dataset.meta.camera_keys else _column_tensor(hf, key)
        table = values.new_zeros((n_frames, *values.shape[1:]))
        table[index] = values
        columns[key] = table
        n_bytes += table.numel() * table.element_size()
        if n_bytes > MAX_IN_MEMORY_BYTES:
            raise ValueError(
                f"The dataset's columns exceed {MAX_IN_MEMORY_BYTES / 2**30:.0f} GiB in memory; train with stock "
                "`lerobot-train`, or in two stages with an embedding store for the cameras."
            )
    return columns


def _column_tensor(hf, key: str) -> Tensor:
    """A whole Arrow column as one tensor, with the dtypes LeRobot's per-item transform gives."""
    column = hf.data.column(key)
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        values = np.stack(column.to_numpy(zero_copy_only=False))
    else:
        values = column.to_numpy()
    tensor = torch.from_numpy(np.ascontiguousarray(values))
    if tensor.dtype == torch.float64:
        tensor = tensor.float()
    return tensor
