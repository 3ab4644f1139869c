"""On-disk embedding store: every dataset frame encoded once by a frozen encoder, gathered by global `index`.

Stage 2 of the two-stage recipe trains the compressor and denoiser on histories that span whole episodes.
Decoding and encoding every memory frame of every camera per sample is what makes end-to-end training cost grow
with the episode length; with a frozen encoder the embeddings never change, so the store computes them once.

- Identity: a store is keyed by the dataset's content (its ``meta/info.json`` and every data / video file's
  path, size and modification time), the encoder's weights, its input normalisation and the image geometry
  (resize / crop). Change any of them and a new store is built; otherwise it is reused.
- Build: episode by episode, in chunks of frames (videos decoded sequentially, not per sample), normalised
  exactly as the training preprocessor normalises them, with a progress bar. Finished episodes are committed to
  a memory-mapped file with a progress record, so an interrupted build resumes where it stopped.
- Rows are global frame indices (the dataset's ``index`` column), so a training batch gathers its windows and
  memory frames with one tensor index; ``EpisodeBounds`` gives LeRobot's padding at episode edges.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.utils.import_utils import get_safe_default_video_backend
import torch
from torch import Tensor
from tqdm import tqdm

from lerobot_vpwem.data.episodes import EpisodeBounds
from lerobot_vpwem.data.in_memory import global_index_columns

STORE_FILE = "embeddings.npy"
PARTIAL_FILE = "embeddings.partial.npy"
PROGRESS_FILE = "progress.json"
CHUNK_FRAMES = 64  # frames decoded and encoded together (bounds memory: one chunk of every camera)


def default_store_dir() -> Path:
    return Path(os.environ.get("VPWEM_CACHE", Path.home() / ".cache" / "lerobot-vpwem")) / "embeddings"


@dataclass(frozen=True)
class EmbeddingStore:
    embeddings: Tensor  # (N, D) float32; row i = the frame whose global `index` is i
    bounds: EpisodeBounds
    directory: Path

    def gather(self, index: Tensor) -> Tensor:
        """(...) global frame indices -> (..., D) embeddings on ``index``'s device."""
        return self.embeddings[index.cpu()].to(index.device)


def dataset_fingerprint(meta) -> dict:
    """What identifies a local dataset's content: info.json and every data / video file's size and mtime."""
    root = Path(meta.root)
    files = sorted(p for sub in ("data", "videos") for p in (root / sub).rglob("*") if p.is_file())
    return {
        "info": json.loads((root / "meta" / "info.json").read_text()),
        "files": [[str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns] for p in files],
    }


def store_key(meta, encoder: torch.nn.Module, normalizer_stats: dict, geometry: dict) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps(dataset_fingerprint(meta), sort_keys=True, default=str).encode())
    for name, tensor in sorted(encoder.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    for key in sorted(normalizer_stats):
        for stat in sorted(normalizer_stats[key]):
            digest.update(f"{key}.{stat}".encode())
            digest.update(np.asarray(normalizer_stats[key][stat], dtype=np.float64).tobytes())
    digest.update(json.dumps(geometry, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:20]


class EpisodeFrameReader:
    """Reads a dataset's frames episode by episode, as the training loop hands them to the preprocessor
    (cameras float in [0, 1], CHW), for the given observation keys."""

    def __init__(self, dataset, keys: list[str], n_frames: int):
        self.dataset, self.meta, self.keys = dataset, dataset.meta, keys
        low_dim = [key for key in keys if key not in self.meta.video_keys]
        self.columns = global_index_columns(dataset, [*low_dim, "timestamp"], n_frames)  # key -> (N, ...)
        self.video_backend = get_safe_default_video_backend()  # LeRobotDataset's default, chosen once

    def chunk(self, episode: int, first: int, last: int) -> dict[str, Tensor]:
        """Frames [first, last) (global indices) of ``episode``: key -> (n, ...)."""
        from lerobot.datasets.video_utils import decode_video_frames

        out = {key: column[first:last] for key, column in self.columns.items() if key != "timestamp"}
        ep = self.meta.episodes[episode]
        for key in self.keys:
            if key in self.meta.video_keys:
                start = ep[f"videos/{key}/from_timestamp"]
                timestamps = [start + float(ts) for ts in self.columns["timestamp"][first:last]]
                path = Path(self.meta.root) / self.meta.get_video_file_path(episode, key)
                out[key] = decode_video_frames(path, timestamps, self.dataset.tolerance_s, backend=self.video_backend)
        return out


def load_or_build_store(
    dataset,
    encode: Callable[[dict[str, Tensor]], Tensor],
    normalize: Callable[[dict[str, Tensor]], dict[str, Tensor]],
    keys: list[str],
    dim: int,
    key: str,
    root: Path,
) -> EmbeddingStore:
    """The store ``key`` under ``root``: loaded when complete, else built (resuming a partial build).

    ``normalize`` maps raw frames (key -> (n, ...)) to the policy's inputs, ``encode`` those to (n, D).
    """
    directory = root / key
    bounds = EpisodeBounds.from_meta(dataset.meta)
    final = directory / STORE_FILE
    if final.is_file():
        logging.info("Embedding store %s: reusing %s", key, final)
        return EmbeddingStore(torch.from_numpy(np.load(final)), bounds, directory)
    directory.mkdir(parents=True, exist_ok=True)
    partial, progress = directory / PARTIAL_FILE, directory / PROGRESS_FILE
    done = json.loads(progress.read_text())["episodes_done"] if progress.is_file() and partial.is_file() else 0
    mode = "r+" if done else "w+"
    table = np.lib.format.open_memmap(partial, mode=mode, dtype=np.float32, shape=(bounds.num_frames, dim))
    reader = EpisodeFrameReader(dataset, keys, bounds.num_frames)
    episodes = dataset.meta.episodes
    starts, ends = list(episodes["dataset_from_index"]), list(episodes["dataset_to_index"])
    todo = sum(ends[e] - starts[e] for e in range(done, len(starts)))
    with tqdm(total=todo, desc=f"Embedding store {key}", unit="frame") as bar, torch.no_grad():
        for episode in range(done, len(starts)):
            for first in range(starts[episode], ends[episode], CHUNK_FRAMES):
                last = min(first + CHUNK_FRAMES, ends[episode])
                table[first:last] = encode(normalize(reader.chunk(episode, first, last))).float().cpu().numpy()
                bar.update(last - first)
            table.flush()
            progress.write_text(json.dumps({"episodes_done": episode + 1, "episodes": len(starts)}))
    del table
    partial.rename(final)
    progress.unlink()
    (directory / "store.json").write_text(
        json.dumps({"frames": bounds.num_frames, "dim": dim, "keys": keys, "dataset": str(dataset.meta.root)}, indent=1)
    )
    return EmbeddingStore(torch.from_numpy(np.load(final)), bounds, directory)
