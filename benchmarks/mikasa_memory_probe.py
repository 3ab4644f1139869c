"""Does a trained policy's memory carry MIKASA's cue? An offline probe on the demos, no simulator.

MIKASA rollouts are slow on CPU, and a policy that ignores its memory fails the same way whether the memory
lost the cue or the denoiser never reads it. This probe tells the two apart on the training demos: for each
episode (the cued colour is the one cube visible in its first frame) it builds the training sample at frame
``t`` exactly as training does (``LeRobotDataset`` with the policy's delta indices, the policy's
preprocessor, ``encode_history``, with the EMA weights that inference uses) and measures, with
``memory_probe.separation`` (leave-one-out nearest-centroid accuracy, chance 1 / n_colours; and the cue shift, the mean distance between the per-colour
means over the mean norm), how well the cued colour can be read from

- ``frame 0``: the encoder's embedding of the cue frame (what the compressor is given);
- ``working``: the working memory (L frames; after the cue it should be at chance);
- ``memory``: the episodic memory as the denoiser reads it (after ``memory_norm``);
- ``condition``: the working-memory condition tokens as the denoiser reads them: with
  ``condition_layers > 0`` or ``memory_fusion="mlp"`` the memory can rewrite them, otherwise they equal
  ``working`` up to a linear map.

With ``state_entities`` it also reports how the entity encoder's own read (and, with ``state_entity_memory_query``,
the memory-queried read) weighs the newest frame's cubes (the cube records are in colour order, so the cued
colour is the cued cube): the best head's mean weight on the cued cube, how often that cube is its argmax
(uniform: 1 / n_colours), the heaviest weight, mean over heads (near 1: the heads read single cubes), and the cued
colours whose cube no head picks in at least half of their frames (heads may split the colours between them).

``--frame-loss-episodes N`` also measures the diffusion loss at every episode frame t on the last N demos
(``noise_draws`` draws of noise and diffusion step per sample, seeded by t, so two checkpoints of one dataset
see the same draws): where in the episode the memory lowers the loss, and so where the cue can pay at all
(a memory-off checkpoint gives the baseline; this part runs for it too).

``--replay N`` also feeds N demos frame by frame through ``select_action`` and reports the largest relative
difference between that memory and the training path's (``memory_replay.py``, which runs this check alone on any
dataset: a train / inference mismatch would show here).

    python benchmarks/mikasa_memory_probe.py --policy-path RUN/train/checkpoints/last/pretrained_model \\
        --dataset outputs/bench_mikasa/data/stock_500 --frames 2,6,12,18

Prints a table and writes ``--out``/probe.json and probe.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from checkpoints import load_policy
from lerobot_cli import command_line
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from memory_probe import separation, write_probe
from memory_replay import replay_gap, training_samples, use_inference_weights
from torch.utils.data import default_collate


def cued_colour_column(names: list[str]) -> list[int]:
    """Columns of the ``cube{k}_visible`` flags of a MIKASA state-mode ``environment_state``, in colour order."""
    columns = [i for i, name in enumerate(names) if name.startswith("cube") and name.endswith("_visible")]
    if not columns:
        raise SystemExit(f"{OBS_ENV_STATE} has no cube*_visible columns ({names}): not a MIKASA state-mode dataset.")
    return columns


def probe(policy, preprocessor, dataset: LeRobotDataset, frames: list[int], n_episodes: int) -> list[dict]:
    meta = dataset.meta
    flags = cued_colour_column(meta.features[OBS_ENV_STATE]["names"])
    starts = list(meta.episodes["dataset_from_index"])[:n_episodes]
    lengths = list(meta.episodes["length"])[:n_episodes]
    longest = max(int(length) for length in lengths)
    too_late = [t for t in frames if t >= longest]
    if too_late:
        raise SystemExit(f"--frames {too_late} lie past every probed episode (the longest has {longest} frames).")
    first = [dataset.hf_dataset[int(start)][OBS_ENV_STATE] for start in starts]
    labels = torch.stack([torch.as_tensor(state)[flags].argmax() for state in first])  # (E,) cued colour
    model = policy.model
    rows = []
    with torch.no_grad():
        cue_frames = preprocessor(default_collate([dataset[int(start)] for start in starts]))
        # (E, D): the cue frame alone, the newest frame of each sample's window
        embedding = model.encoder({key: cue_frames[key][:, -1] for key in model.encoder.input_keys})
        rows.append({"frame": 0, "what": "frame 0 embedding", **_separation(embedding, labels)})
        for t in frames:
            keep = [i for i, length in enumerate(lengths) if t < int(length)]
            batch = preprocessor(default_collate([dataset[int(starts[i]) + t] for i in keep]))
            inputs = policy.denoiser_inputs(batch)  # working (E, L, D), episodic (E, M, D)
            working, episodic = inputs.working, inputs.episodic
            condition = inputs.condition[:, episodic.shape[1] :]  # (E, L, D)
            pushed = inputs.info["memory_frames"]
            for what, features in (("working", working), ("memory", episodic), ("condition", condition)):
                rows.append({"frame": t, "what": what, "pushed": pushed, **_separation(features.flatten(1), labels[keep])})
            reads = {}
            if model.encoder.entity_state is not None:
                newest = inputs.newest
                reads["the encoder's read (no memory)"] = model.encoder.entity_state.attention_weights(
                    newest.get(OBS_STATE), newest[OBS_ENV_STATE]
                )
            if model.memory_queries_objects:
                reads["the memory-queried read"] = model.memory_read_weights(working[:, -1], episodic, inputs.newest)
            for what, weights in reads.items():  # (E, heads, cubes)
                rows.append({"frame": t, "what": what, **attention_on_cued(weights, labels[keep])})
    return rows


def attention_on_cued(weights: torch.Tensor, cued: torch.Tensor) -> dict:
    """weights (F, heads, cubes) over frames whose cued cube is cued (F,): the best head (the one that reads the
    cued cube most), its mean weight on the cued cube and how often that cube is its argmax; the cued colours
    that no head picks (its argmax) in at least half of their frames; and, per cued colour, the cube each head
    picks most often with its share of that colour's frames (``picks``: str(colour) -> [[cube, share] per head]).
    Heads can split the colours between them, so a best head that picks the cued cube half of the time may leave
    no colour unread, or two colours to none."""
    on_cued = weights[torch.arange(len(cued)), :, cued]  # (F, heads)
    best = int(on_cued.mean(0).argmax())
    argmax = weights.argmax(-1)  # (F, heads)
    picked = argmax == cued[:, None]
    peak = weights.max(-1).values.mean()  # 1: every head reads one cube alone, 1 / cubes: uniform
    unread = [int(c) for c in cued.unique() if picked[cued == c].float().mean(0).max() < 0.5]
    picks = {}
    for colour in cued.unique():
        chosen = argmax[cued == colour]  # (frames of this colour, heads)
        usual = chosen.mode(0).values  # (heads,)
        share = (chosen == usual).float().mean(0)
        picks[str(int(colour))] = [[int(cube), round(float(part), 3)] for cube, part in zip(usual, share, strict=True)]
    return {
        "head": best, "weight": float(on_cued[:, best].mean()), "argmax": float(picked[:, best].float().mean()),
        "peak": float(peak), "unread_colours": unread, "picks": picks,
    }


def frame_loss(policy, preprocessor, dataset: LeRobotDataset, n_episodes: int, noise_draws: int) -> list[dict]:
    """Mean diffusion loss (no auxiliary losses, no memory dropout) at every frame t of the last
    ``n_episodes`` demos, over ``noise_draws`` seeded draws per sample."""
    meta = dataset.meta
    starts = list(meta.episodes["dataset_from_index"])[-n_episodes:]
    lengths = list(meta.episodes["length"])[-n_episodes:]
    rows = []
    with torch.no_grad():
        for t in range(max(int(length) for length in lengths)):
            keep = [int(start) + t for start, length in zip(starts, lengths, strict=True) if t < int(length)]
            batch = preprocessor(default_collate([dataset[i] for i in keep]))
            torch.manual_seed(t)
            loss = torch.stack([policy.diffusion_loss(batch) for _ in range(noise_draws)])  # (draws, E)
            rows.append({"frame": t, "loss": loss.mean().item(), "episodes": len(keep)})
    return rows


def frame_loss_table(rows: list[dict]) -> str:
    lines = ["| frame t | diffusion loss | episodes |", "|---|---|---|"]
    lines += [f"| {row['frame']} | {row['loss']:.4f} | {row['episodes']} |" for row in rows]
    return "\n".join(lines)


def _separation(features: torch.Tensor, labels: torch.Tensor) -> dict:
    accuracy, shift = separation(features, labels)
    return {"accuracy": accuracy, "cue_shift": shift, "episodes": len(labels)}


def table(rows: list[dict]) -> str:
    lines = ["| frame t | what | frames pushed | accuracy | cue shift |", "|---|---|---|---|---|"]
    for row in rows:
        if "weight" in row:  # a read of the cubes (the encoder's or the memory's): their own table below
            continue
        pushed = f"{row['pushed']:.1f}" if "pushed" in row else "-"
        lines.append(f"| {row['frame']} | {row['what']} | {pushed} | {row['accuracy']:.2f} | {row['cue_shift']:.3f} |")
    reads = [row for row in rows if "weight" in row]
    if reads:
        lines += [
            "",
            "| frame t | read of the newest frame's cubes | best head's weight on the cued cube | cued cube is its "
            "argmax | heaviest weight, mean over heads | cued colours no head picks | the cube each head picks "
            "for them |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['frame']} | {r['what']} | {r['weight']:.3f} | {r['argmax']:.2f} | {r['peak']:.2f} | "
            f"{', '.join(map(str, r['unread_colours'])) or 'none'} | {_usual_cubes(r) or '-'} |"
            for r in reads
        ]
    return "\n".join(lines)


def _usual_cubes(read: dict) -> str:
    """"colour: each head's most-picked cube" for the unread colours of one read, e.g. "0: 8, 1, 7, 5"."""
    picks = read.get("picks", {})  # colour (a JSON key: str) -> [[cube, share] per head]; older records have none
    usual = {colour: picks[str(colour)] for colour in read["unread_colours"] if str(colour) in picks}
    return "; ".join(f"{colour}: {', '.join(str(cube) for cube, _ in heads)}" for colour, heads in usual.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--dataset", type=Path, required=True, help="root of the MIKASA state-mode training dataset")
    parser.add_argument("--frames", default="2,6,12,18", help="comma-separated episode frame indices to probe at")
    parser.add_argument("--episodes", type=int, default=150, help="first this many episodes of the dataset")
    parser.add_argument("--replay", type=int, default=3, help="episodes replayed through select_action (0: none)")
    parser.add_argument(
        "--frame-loss-episodes", type=int, default=0, help="per-frame diffusion loss on the last N demos (0: off)"
    )
    parser.add_argument("--noise-draws", type=int, default=8, help="noise draws per sample for --frame-loss-episodes")
    parser.add_argument("--out", type=Path, default=Path("outputs/mikasa_memory_probe"))
    args = parser.parse_args(argv)
    policy, preprocessor, _ = load_policy(args.policy_path)
    use_inference_weights(policy)
    has_memory = getattr(policy.config, "use_episodic_memory", False)
    if not has_memory and not args.frame_loss_episodes:
        raise SystemExit(
            f"{args.policy_path} has no episodic memory: there is nothing to probe (--frame-loss-episodes still "
            "measures its per-frame loss)."
        )
    dataset = training_samples(policy, args.dataset)
    frames = [int(t) for t in args.frames.split(",")]
    rows = probe(policy, preprocessor, dataset, frames, args.episodes) if has_memory else []
    report = table(rows) if rows else ""
    gap = replay_gap(policy, preprocessor, dataset, args.replay) if args.replay and has_memory else None
    if gap is not None:
        report += f"\n\nInference vs training memory on {args.replay} replayed demos: at most {gap:.2%} relative difference."
    losses = frame_loss(policy, preprocessor, dataset, args.frame_loss_episodes, args.noise_draws) if args.frame_loss_episodes else []
    if losses:
        report += f"\n\nDiffusion loss per frame, last {args.frame_loss_episodes} demos, {args.noise_draws} draws:\n\n"
        report += frame_loss_table(losses)
    command = command_line(["benchmarks/mikasa_memory_probe.py", *(argv or sys.argv[1:])])
    result = {"command": command, "rows": rows, "replay_max_relative_difference": gap, "frame_loss": losses}
    write_probe(args.out, command, result, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
