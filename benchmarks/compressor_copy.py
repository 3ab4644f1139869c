"""Compressor-only cue copy: can the contextual memory compressor carry a cue through K pushes, and what
does it need to learn to? The policy-free counterpart of the CueRecall delay sweep, seconds per run.

Every episode pushes the same fixed trajectory of frame embeddings (as CueRecall's frames between the cue and
the go step are nearly the same in every episode) with a little per-episode jitter, plus one of 3 cue vectors
added to its first two frames. A
linear read-out of the batch-normalised memory (the policy's ``memory_norm="batch"``) must name the cue. The
rows of a batch have random push counts (a policy batch mixes time steps) and only the rows at or past the
go push carry the loss, as only the actions after CueRecall's go step depend on the cue. The compressor is
the CueRecall benchmarks' (D = 64, N = 2, M = 2, S = 8, 4 heads, dropout 0.1). The memory after the go
push is measured with the sweep probe's metrics (``memory_probe.separation``: leave-one-out nearest-centroid
cue accuracy and cue shift) before training and after it, on 300 held-out episodes.

    python benchmarks/compressor_copy.py                          # every variant, seeds 0-2, 300 steps
    python benchmarks/compressor_copy.py --variants "22 pushes + BPTT 20" --seeds 0

Writes ``--out`` (default ``outputs/compressor_copy``): results.json and results.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from memory_probe import separation
from torch import Tensor, nn

from lerobot_cli import command_line, machine
from lerobot_vpwem.nn.compressor import ContextualMemoryCompressor

DIM, LAYERS, TOKENS, HEADS, DROPOUT, N_CUES, BATCH, HELD_OUT = 64, 2, 2, 4, 0.1, 3, 32, 300
FRAME_STRIDE = 5  # the pushed frames' episode indices, as with subsample_ratio = 5
JITTER = 0.3  # per-episode noise on every frame (a policy's own actions differ between episodes)


@dataclass(frozen=True)
class Variant:
    pushes: int = 22  # pushes up to the last loss row (CueRecall delay 100: 20 before the go step)
    go: int = 20  # rows with at least this many pushes carry the loss
    cache_size: int = 8
    bptt_pushes: int = 0
    gate: bool = False
    full_first_write: bool = False  # the gate's first pass writes in full (not blended into the empty memory)


VARIANTS = {
    "10 pushes (the cue 2 pushes past the observation cache)": Variant(pushes=10, go=8),
    "22 pushes": Variant(),
    "22 pushes + BPTT 20": Variant(bptt_pushes=20),
    "22 pushes + gate": Variant(gate=True),
    "22 pushes + gate + BPTT 20": Variant(bptt_pushes=20, gate=True),
    "22 pushes + gate (full first write)": Variant(gate=True, full_first_write=True),
    "22 pushes + gate (full first write) + BPTT 20": Variant(bptt_pushes=20, gate=True, full_first_write=True),
    "22 pushes + cache 24": Variant(cache_size=24),
}


class CopyTask:
    """The episodes of one seed: a fixed trajectory (pushes, D) and the cue vectors (N_CUES, D)."""

    def __init__(self, variant: Variant, generator: torch.Generator):
        self.variant = variant
        self.trajectory = torch.randn(variant.pushes, DIM, generator=generator).cumsum(0) * 0.3
        self.cues = torch.randn(N_CUES, DIM, generator=generator)

    def batch(self, n: int, generator: torch.Generator, full: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Right-aligned frames (n, K, D), their time stamps (n, K), validity (n, K), cues (n,) and the loss mask
        (n,): every row pushes frames 0..length-1, length random in [1, K] (K with ``full``)."""
        pushes = self.variant.pushes
        cue = torch.randint(0, N_CUES, (n,), generator=generator)
        episodes = self.trajectory + JITTER * torch.randn(n, pushes, DIM, generator=generator)
        episodes[:, :2] += self.cues[cue][:, None]
        lengths = torch.full((n,), pushes) if full else torch.randint(1, pushes + 1, (n,), generator=generator)
        index = torch.arange(pushes)[None] - (pushes - lengths[:, None])  # (n, K) frame index per slot
        valid = index >= 0
        index = index.clamp(min=0)
        frames = torch.gather(episodes, 1, index[..., None].expand(-1, -1, DIM))
        return frames, index * FRAME_STRIDE, valid, cue, lengths >= self.variant.go


def held_out_memory(compressor: ContextualMemoryCompressor, task: CopyTask, generator: torch.Generator) -> dict:
    compressor.eval()
    frames, timesteps, valid, cue, _ = task.batch(HELD_OUT, generator, full=True)
    with torch.no_grad():
        memory = compressor(frames, timesteps, valid).flatten(1)  # (E, M*D)
    accuracy, shift = separation(memory, cue)
    return {"cue_accuracy": round(accuracy, 3), "cue_shift": round(shift, 4)}


def run(variant: Variant, seed: int, steps: int) -> dict:
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    task = CopyTask(variant, generator)
    compressor = ContextualMemoryCompressor(
        DIM, LAYERS, TOKENS, variant.cache_size, HEADS, DROPOUT,
        gate_timescale=variant.pushes if variant.gate else None, full_first_write=variant.full_first_write,
    )
    readout = nn.Sequential(nn.BatchNorm1d(TOKENS * DIM), nn.Linear(TOKENS * DIM, N_CUES))
    optimizer = torch.optim.AdamW([*compressor.parameters(), *readout.parameters()], lr=1e-3)
    before = held_out_memory(compressor, task, torch.Generator().manual_seed(10_000 + seed))
    start = time.perf_counter()
    for _ in range(steps):
        compressor.train()
        frames, timesteps, valid, cue, in_loss = task.batch(BATCH, generator)
        logits = readout(compressor(frames, timesteps, valid, bptt_pushes=variant.bptt_pushes).flatten(1))
        per_row = nn.functional.cross_entropy(logits, cue, reduction="none")
        loss = (per_row * in_loss).sum() / in_loss.sum().clamp(min=1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = held_out_memory(compressor, task, torch.Generator().manual_seed(10_000 + seed))
    return {"seed": seed, "steps": steps, "before": before, "after": after, "train_s": round(time.perf_counter() - start, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variant names")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", type=Path, default=Path("outputs/compressor_copy"))
    args = parser.parse_args()
    unknown = [name for name in args.variants.split(",") if name not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    runs, rows = [], []
    for name in args.variants.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            result = {"variant": name, **asdict(VARIANTS[name]), **run(VARIANTS[name], seed, args.steps)}
            runs.append(result)
            before, after = result["before"], result["after"]
            rows.append(
                f"| {name} | {seed} | {before['cue_accuracy']:.2f} / {before['cue_shift']:.3f} | "
                f"{after['cue_accuracy']:.2f} / {after['cue_shift']:.3f} | {result['train_s']:.0f} |"
            )
            print(rows[-1], flush=True)
    text = "\n".join(
        [
            f"`{command_line(sys.argv)}`: {args.steps} steps x batch {BATCH} per run; {machine()}. Memory after "
            f"the last push of {HELD_OUT} held-out episodes: nearest-centroid cue accuracy (chance {1 / N_CUES:.2f}) "
            "/ cue shift.",
            "",
            "| variant | seed | before training | after training | train s |",
            "|---|---|---|---|---|",
            *rows,
        ]
    )
    (args.out / "results.json").write_text(json.dumps({"machine": machine(), "runs": runs}, indent=2))
    (args.out / "results.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
