"""``lerobot-vpwem-train``: stock ``lerobot-train`` with the training dataset held in memory.

Same flags, same loop, same logs (``data_s`` / ``updt_s``), checkpoints, ``--resume`` and hub push: this is
LeRobot's own ``lerobot_train.train``. The one difference is the dataset it iterates: LeRobot's dataset
factory still builds the LeRobotDataset (delta timestamps, episodes, eval split, image transforms), which is
then wrapped in an ``InMemoryLeRobotDataset`` that answers the same items from tensors, so a small state
dataset no longer costs milliseconds per item. Because the dataset is known before its delta windows are
built here, a VPWEM policy with ``max_history_frames`` unset trains on whole episodes.

``--num_workers`` keeps its meaning: loader workers get a copy of the tensors and, items being cheap, idle
most of the time. With the same flags the run draws the same random numbers as ``lerobot-train`` and gives
the same losses throughout (with ``--num_workers=0`` too; only a different worker count changes the stream,
as it does for ``lerobot-train``: without persistent workers the loader draws a seed per epoch).

Videos are not decoded into memory: a video dataset trains its encoder with stock ``lerobot-train``
(stage 1) and its long-context head here with ``--policy.frozen_encoder_path`` (stage 2), where the
embedding store replaces the cameras.
"""

from __future__ import annotations

import logging

from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.scripts import lerobot_train

from lerobot_vpwem.data.episodes import EpisodeBounds
from lerobot_vpwem.data.in_memory import InMemoryLeRobotDataset
from lerobot_vpwem.policies.vpwem.configuration_vpwem import MemoryPolicyConfig


def resolve_whole_history(cfg) -> None:
    """A VPWEM policy without a history cap gets the dataset's longest episode (before the delta windows exist)."""
    policy = cfg.trainable_config
    if not isinstance(policy, MemoryPolicyConfig) or policy.max_history_frames is not None or policy.uses_embedding_store:
        return
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    policy.max_history_frames = max(EpisodeBounds.from_meta(meta).longest_episode, policy.n_obs_steps)
    logging.info("VPWEM: whole-episode histories, max_history_frames=%d", policy.max_history_frames)


def in_memory_datasets(make_train_eval_datasets):
    """Wrap LeRobot's dataset factory so that both returned datasets are held in memory."""

    def make(cfg):
        resolve_whole_history(cfg)
        train, evaluation = make_train_eval_datasets(cfg)
        # With the embedding store the policy reads its cameras from the store, not from the batch.
        skip = tuple(train.meta.camera_keys) if getattr(cfg.trainable_config, "uses_embedding_store", False) else ()
        return InMemoryLeRobotDataset(train, skip), InMemoryLeRobotDataset(evaluation, skip) if evaluation else None

    return make


def main() -> None:
    lerobot_train.make_train_eval_datasets = in_memory_datasets(lerobot_train.make_train_eval_datasets)
    lerobot_train.main()


if __name__ == "__main__":
    main()
