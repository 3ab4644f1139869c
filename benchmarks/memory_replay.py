"""Is the memory a policy builds at inference the one it was trained on? A check on the training demos.

Feeds demos frame by frame through ``select_action`` (the inference path: one frame at a time, the memory pushed
as the episode goes) and compares, at every frame, the episodic memory it holds with the one the training path
(``encode_history`` on the training sample at that frame, built by ``LeRobotDataset`` with the policy's delta
indices) computes, both with the EMA weights that inference uses. The largest relative difference is ~0 where
training pushes the frames inference pushes: ``history_sampling=strided`` (inference keeps one state per phase) and
``dense`` with ``memory_frame_choice=first``; ``random`` training reads other frames of the same segments by design.

    python benchmarks/memory_replay.py --policy-path RUN/train/checkpoints/last/pretrained_model \\
        --dataset outputs/seed_sweep/data/cue_recall_delay100_60 --episodes 3
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from memory_probe import load_memory_policy
from torch.utils.data import default_collate


def training_samples(policy, root: Path) -> LeRobotDataset:
    """The dataset at ``root`` with the policy's delta windows: item i is training's sample at frame i."""
    meta = LeRobotDatasetMetadata("local/probe", root=root)
    return LeRobotDataset("local/probe", root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta))


def replay_gap(policy, preprocessor, dataset: LeRobotDataset, n_episodes: int) -> float:
    """Largest relative difference, over every frame of the first ``n_episodes`` demos, between the episodic
    memory that inference builds (the demo's frames fed one by one through ``select_action``) and the one
    training computes for the same frame: a large value would be a train / inference mismatch."""
    meta = dataset.meta
    keys = policy.model.encoder.input_keys
    worst = 0.0
    with torch.no_grad():
        for start, length in list(zip(meta.episodes["dataset_from_index"], meta.episodes["length"], strict=True))[:n_episodes]:
            policy.reset()
            for t in range(int(length)):
                sample = default_collate([dataset[int(start) + t]])
                newest = preprocessor({key: sample[key][:, -1] for key in keys})  # (1, ...) this frame only
                policy.select_action(newest)
                _, trained, _ = policy.encode_history(preprocessor(sample))  # (1, M, D)
                trained = policy.model.normalize_memory(trained)  # as the denoiser reads it, like episodic_memory
                worst = max(worst, float((policy.episodic_memory - trained).norm() / trained.norm()))
    return worst


def use_inference_weights(policy) -> None:
    """Copy the EMA weights into the training path, so that both paths run the weights that act
    (``encode_history`` runs the online copy, inference the EMA)."""
    policy.model.load_state_dict(policy.inference_model.state_dict())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--dataset", type=Path, required=True, help="root of the policy's training dataset")
    parser.add_argument("--episodes", type=int, default=3, help="demos replayed through select_action")
    args = parser.parse_args(argv)
    policy, preprocessor, _ = load_memory_policy(args.policy_path)
    use_inference_weights(policy)
    gap = replay_gap(policy, preprocessor, training_samples(policy, args.dataset), args.episodes)
    print(f"Inference vs training memory on {args.episodes} replayed demos: at most {gap:.2e} relative difference.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
