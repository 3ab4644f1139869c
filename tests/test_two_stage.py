"""Two-stage training: frozen stage-1 encoder, embedding store, in-memory training path, ALOHA-shaped data."""

from __future__ import annotations

import logging
import os
import re

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.policies.factory import make_pre_post_processors
from safetensors.torch import load_file

from lerobot_vpwem.data.episodes import EpisodeBounds
from lerobot_vpwem.data.in_memory import InMemoryLeRobotDataset
from lerobot_vpwem.data.synthetic_aloha import make_synthetic_aloha
from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.vpwem.embedding_store import STORE_FILE
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

from helpers import BIN, TINY_POLICY, TINY_TRANSFORMER_DENOISER, run_cli

LENGTHS = [23, 9, 31]  # episodes of different lengths: gathering must respect every edge
SMALL = dict(
    device="cpu", dim_model=32, denoiser_layers=1, denoiser_heads=2, compressor_heads=2, cache_size=4,
    spatial_softmax_num_keypoints=8, num_train_timesteps=5, subsample_ratio=3, resize_shape=(24, 32),
)


@pytest.fixture(scope="module")
def aloha(tmp_path_factory):
    """3 video cameras, wrist cameras smaller than the high one (as on real rigs), 14-D state / action."""
    root = tmp_path_factory.mktemp("aloha") / "data"
    return make_synthetic_aloha(root, len(LENGTHS), LENGTHS, cameras=3, image_shape=(32, 40), wrist_shape=(24, 32))


def aloha_config(root, **overrides) -> VpwemConfig:
    dataset = LeRobotDataset("local/aloha_synthetic", root=root)
    features = dataset_to_policy_features(dataset.meta.features)
    return VpwemConfig(
        input_features={k: v for k, v in features.items() if k != "action"},
        output_features={"action": features["action"]},
        **{**SMALL, **overrides},
    )


@pytest.fixture(scope="module")
def stage1(aloha, tmp_path_factory):
    """A stage-1 checkpoint (memory off) as lerobot-train writes it: weights + processors."""
    torch.manual_seed(0)
    config = aloha_config(aloha, use_episodic_memory=False)
    meta = LeRobotDataset("local/aloha_synthetic", root=aloha).meta
    policy = VpwemPolicy(config, dataset_meta=meta)
    for p in policy.model.parameters():  # distinct EMA and online weights: stage 2 must take the EMA ones
        p.data.add_(0.01)
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=meta.stats)
    path = tmp_path_factory.mktemp("stage1") / "pretrained_model"
    policy.save_pretrained(path)
    preprocessor.save_pretrained(path)
    postprocessor.save_pretrained(path)
    return path


def stage2_policy(aloha, stage1, store_dir, **overrides):
    meta = LeRobotDataset("local/aloha_synthetic", root=aloha).meta
    config = aloha_config(
        aloha, frozen_encoder_path=str(stage1), embedding_store_dir=str(store_dir), max_history_frames=31, **overrides
    )
    torch.manual_seed(1)
    return VpwemPolicy(config, dataset_meta=meta), meta


def training_batch(root, config, meta, indices):
    """LeRobot's training batch for ``indices``: the dataset with the config's delta windows, the train loop's
    uint8 -> float conversion, then the (stage-2) preprocessor."""
    dataset = LeRobotDataset(
        "local/aloha_synthetic", root=root, delta_timestamps=resolve_delta_timestamps(config, meta), return_uint8=True
    )
    batch = torch.utils.data.default_collate([dataset[i] for i in indices])
    for key in meta.camera_keys:
        batch[key] = batch[key].float() / 255.0
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    return preprocessor(batch)


# --- gathering by global index -------------------------------------------------------------------------------
def test_episode_bounds_query_pads_and_clamps_at_every_episode_edge():
    bounds = EpisodeBounds.from_ranges(torch.tensor([0, 3, 5]), torch.tensor([3, 5, 9]))
    rows, is_pad = bounds.query(torch.tensor([0, 4, 8]), torch.tensor([-2, -1, 0, 1]))
    assert rows.tolist() == [[0, 0, 0, 1], [3, 3, 4, 4], [6, 7, 8, 8]]
    assert is_pad.tolist() == [[True, True, False, False], [True, False, False, True], [False, False, False, True]]
    assert bounds.frame_index(torch.tensor([0, 4, 8])).tolist() == [0, 1, 3]
    assert bounds.longest_episode == 4


def test_in_memory_dataset_gives_lerobots_items_at_every_index(tmp_path):
    root, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=3, seed=0, progress=False, episode_length=14)
    config = VpwemConfig(max_history_frames=12, subsample_ratio=3, history_sampling="strided")
    meta = LeRobotDataset("local/x", root=root).meta
    dataset = LeRobotDataset("local/x", root=root, delta_timestamps=resolve_delta_timestamps(config, meta))
    in_memory = InMemoryLeRobotDataset(dataset)
    assert len(in_memory) == len(dataset) and in_memory.meta is dataset.meta
    for i in range(len(dataset)):  # every frame: episode starts, ends and the frames in between
        expected, item = dataset[i], in_memory[i]
        assert expected.keys() == item.keys()
        for key, value in expected.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == item[key].dtype and torch.equal(value, item[key]), (i, key)
            else:
                assert value == item[key]


def test_in_memory_dataset_refuses_videos_it_would_have_to_decode(aloha):
    dataset = LeRobotDataset("local/aloha_synthetic", root=aloha)
    with pytest.raises(ValueError, match="frozen_encoder_path"):
        InMemoryLeRobotDataset(dataset)
    assert "observation.state" in InMemoryLeRobotDataset(dataset, skip_keys=tuple(dataset.meta.video_keys))[0]


# --- frozen encoder and embedding store ------------------------------------------------------------------------
def test_stage2_loads_the_stage1_ema_encoder_frozen(aloha, stage1, tmp_path):
    policy, _ = stage2_policy(aloha, stage1, tmp_path)
    weights = load_file(stage1 / "model.safetensors")
    for name, value in policy.model.encoder.state_dict().items():
        torch.testing.assert_close(value, weights[f"ema.model.encoder.{name}"], rtol=0, atol=0)
    assert not weights["model.encoder.fuse.0.weight"].equal(weights["ema.model.encoder.fuse.0.weight"])
    assert not any(p.requires_grad for p in policy.model.encoder.parameters())
    assert all(p.requires_grad for p in policy.trainable_parameters())
    assert not policy.model.encoder.training  # already at construction: a store built then uses the centre crop
    policy.train()
    assert not policy.model.encoder.training and policy.model.denoiser.training


def test_store_equals_on_the_fly_encoding_of_every_frame(aloha, stage1, tmp_path):
    policy, meta = stage2_policy(aloha, stage1, tmp_path)
    store = policy.embedding_store()
    assert store.embeddings.shape == (sum(LENGTHS), policy.config.dim_model)
    config = policy.config
    batch = training_batch(aloha, config, meta, range(sum(LENGTHS)))  # current frames, stage-1 normalisation
    with torch.no_grad():
        fresh = policy.model.encoder({key: batch[key] for key in policy.model.encoder.input_keys})
    torch.testing.assert_close(store.embeddings, fresh, rtol=1e-4, atol=1e-4)


def test_store_is_reused_and_rebuilt_when_the_encoder_or_the_dataset_changes(aloha, stage1, tmp_path):
    first, _ = stage2_policy(aloha, stage1, tmp_path)
    directory = first.embedding_store().directory
    built = (directory / STORE_FILE).stat().st_mtime_ns
    again, _ = stage2_policy(aloha, stage1, tmp_path)
    assert again.embedding_store().directory == directory
    assert (directory / STORE_FILE).stat().st_mtime_ns == built  # reused, not rewritten
    changed, _ = stage2_policy(aloha, stage1, tmp_path)
    with torch.no_grad():
        changed.model.encoder.fuse[0].bias.add_(1.0)
    assert changed.embedding_store().directory != directory
    data_file = next((aloha / "data").rglob("*.parquet"))
    os.utime(data_file, ns=(data_file.stat().st_atime_ns, data_file.stat().st_mtime_ns + 10**9))
    touched, _ = stage2_policy(aloha, stage1, tmp_path)
    assert touched.embedding_store().directory not in (directory, changed.embedding_store().directory)


def test_interrupted_store_build_resumes(aloha, stage1, tmp_path, monkeypatch):
    from lerobot_vpwem.policies.vpwem import embedding_store

    reference, _ = stage2_policy(aloha, stage1, tmp_path / "reference")
    expected = reference.embedding_store().embeddings
    policy, _ = stage2_policy(aloha, stage1, tmp_path / "resumed")
    chunk = embedding_store.EpisodeFrameReader.chunk
    calls = []

    def failing_chunk(self, episode, first, last):
        if episode == 1:
            raise KeyboardInterrupt
        calls.append(episode)
        return chunk(self, episode, first, last)

    monkeypatch.setattr(embedding_store.EpisodeFrameReader, "chunk", failing_chunk)
    with pytest.raises(KeyboardInterrupt):
        policy.embedding_store()
    monkeypatch.setattr(embedding_store.EpisodeFrameReader, "chunk", lambda self, e, a, b: (calls.append(e), chunk(self, e, a, b))[1])
    calls.clear()
    torch.testing.assert_close(policy.embedding_store().embeddings, expected, rtol=0, atol=0)
    assert 0 not in calls and calls  # episode 0 was not encoded again


@pytest.mark.parametrize("sampling", ["strided", "dense"])
def test_stage2_loss_through_the_store_equals_on_the_fly_encoding(aloha, stage1, tmp_path, sampling):
    with_store, meta = stage2_policy(aloha, stage1, tmp_path, history_sampling=sampling)
    on_the_fly, _ = stage2_policy(aloha, stage1, tmp_path, history_sampling=sampling, use_embedding_store=False)
    on_the_fly.load_state_dict(with_store.state_dict())
    indices = [0, 1, 5, 22, 23, 24, 31, 32, 40, 62]  # starts, ends and middles of all three episodes
    store_batch = training_batch(aloha, with_store.config, meta, indices)
    window_batch = training_batch(aloha, on_the_fly.config, meta, indices)
    assert with_store.config.observation_delta_indices is None
    losses = []
    for policy, batch in ((with_store, store_batch), (on_the_fly, window_batch)):
        policy.train()
        torch.manual_seed(3)
        losses.append(policy.forward(batch)[0])
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-4, atol=1e-5)


def test_store_mismatching_the_run_normalisation_is_refused(aloha, stage1, tmp_path):
    policy, meta = stage2_policy(aloha, stage1, tmp_path)
    batch = training_batch(aloha, policy.config, meta, [3, 4])
    batch["observation.state"] = batch["observation.state"] + 1.0  # as if normalised with other stats
    with pytest.raises(ValueError, match="disagrees with the frozen encoder"):
        policy.forward(batch)


def test_stage2_needs_a_stage1_checkpoint_folder(aloha, tmp_path):
    meta = LeRobotDataset("local/aloha_synthetic", root=aloha).meta
    with pytest.raises(FileNotFoundError, match="stage-1 checkpoint"):
        VpwemPolicy(aloha_config(aloha, frozen_encoder_path=str(tmp_path)), dataset_meta=meta)


# --- histories, cameras ------------------------------------------------------------------------------------------
def test_a_history_shorter_than_the_longest_episode_warns_once_naming_the_cut(aloha, caplog):
    meta = LeRobotDataset("local/aloha_synthetic", root=aloha).meta
    with caplog.at_level(logging.WARNING):
        VpwemPolicy(aloha_config(aloha, max_history_frames=10), dataset_meta=meta)
    warnings = [r.getMessage() for r in caplog.records if "longest episode" in r.getMessage()]
    assert len(warnings) == 1 and "last 10 frames" in warnings[0] and "31 frames" in warnings[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        VpwemPolicy(aloha_config(aloha, max_history_frames=31), dataset_meta=meta)
    assert not [r for r in caplog.records if "longest episode" in r.getMessage()]


def test_cameras_of_different_shapes_need_resize_shape():
    features = {
        "observation.images.cam_high": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
        "observation.images.cam_left_wrist": PolicyFeature(FeatureType.VISUAL, (3, 24, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (14,)),
    }
    action = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    with pytest.raises(ValueError, match="resize_shape"):
        VpwemConfig(input_features=features, output_features=action).validate_features()
    config = VpwemConfig(input_features=features, output_features=action, resize_shape=(24, 32), **{
        k: v for k, v in SMALL.items() if k != "resize_shape"
    })
    policy = VpwemPolicy(config)
    frame = {key: torch.rand(2, *ft.shape) for key, ft in features.items()}
    assert policy.select_action(frame).shape == (2, 14)


# --- through LeRobot's CLIs -------------------------------------------------------------------------------------
def _logged_losses(stdout: str) -> list[str]:
    return re.findall(r"step:\d+ .*?loss:([0-9.]+)", stdout)


@pytest.mark.slow
def test_two_stage_through_lerobot_train_and_the_in_memory_path(aloha, tmp_path):
    common = [
        "--policy.type=vpwem", "--dataset.repo_id=local/aloha_synthetic", f"--dataset.root={aloha}", "--steps=3",
        "--save_freq=3", "--batch_size=4", "--num_workers=0", "--log_freq=1", "--seed=7", *TINY_POLICY, *TINY_TRANSFORMER_DENOISER,
        "--policy.resize_shape=[24,32]", f"--policy.embedding_store_dir={tmp_path / 'store'}",
    ]
    run_cli([str(BIN / "lerobot-train"), *common, "--policy.use_episodic_memory=false", f"--output_dir={tmp_path / 's1'}"], tmp_path)
    stage1 = tmp_path / "s1" / "checkpoints" / "last" / "pretrained_model"
    stage2 = [*common, f"--policy.frozen_encoder_path={stage1}", "--policy.subsample_ratio=5"]
    stock = run_cli([str(BIN / "lerobot-train"), *stage2, f"--output_dir={tmp_path / 's2'}"], tmp_path)
    fast = run_cli([str(BIN / "lerobot-vpwem-train"), *stage2, f"--output_dir={tmp_path / 's2_fast'}"], tmp_path)
    stock_losses = _logged_losses(stock.stdout + stock.stderr)
    assert len(stock_losses) == 3 and stock_losses == _logged_losses(fast.stdout + fast.stderr)  # same samples, same loss

    # The stage-2 checkpoint is self-contained: it loads and runs from raw frames without the stage-1 folder.
    stage1.rename(tmp_path / "s1_moved")
    checkpoint = tmp_path / "s2" / "checkpoints" / "last" / "pretrained_model"
    policy = VpwemPolicy.from_pretrained(checkpoint)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    moved = load_file(tmp_path / "s1_moved" / "model.safetensors")
    assert torch.equal(policy.model.encoder.fuse[0].weight, moved["ema.model.encoder.fuse.0.weight"])
    dataset = LeRobotDataset("local/aloha_synthetic", root=aloha)
    policy.eval().reset()
    for t in range(12):  # a batched stateful episode: two rows, raw frames
        frames = torch.utils.data.default_collate([dataset[t], dataset[LENGTHS[0] + t]])
        batch = preprocessor({k: v for k, v in frames.items() if k.startswith("observation.")})
        assert policy.select_action(batch).shape == (2, 14)
    assert policy.episodic_memory is not None and policy.episodic_memory.shape[0] == 2


@pytest.mark.slow
def test_in_memory_path_gives_stock_losses_end_to_end_and_whole_histories(tmp_path):
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=4, seed=0, progress=False)
    common = [
        "--policy.type=vpwem", "--dataset.repo_id=local/cue_recall", f"--dataset.root={dataset}", "--steps=3",
        "--save_freq=3", "--batch_size=4", "--num_workers=0", "--log_freq=1", "--seed=3", *TINY_POLICY, *TINY_TRANSFORMER_DENOISER,
    ]
    stock = run_cli([str(BIN / "lerobot-train"), *common, f"--output_dir={tmp_path / 'stock'}"], tmp_path)
    fast = run_cli([str(BIN / "lerobot-vpwem-train"), *common, f"--output_dir={tmp_path / 'fast'}"], tmp_path)
    losses = _logged_losses(stock.stdout + stock.stderr)
    assert len(losses) == 3 and losses == _logged_losses(fast.stdout + fast.stderr)
    uncapped = [c for c in common if not c.startswith("--policy.max_history_frames")]
    run_cli([str(BIN / "lerobot-vpwem-train"), *uncapped, f"--output_dir={tmp_path / 'whole'}"], tmp_path)
    config = VpwemConfig.from_pretrained(tmp_path / "whole" / "checkpoints" / "last" / "pretrained_model")
    assert config.max_history_frames == 20 and config.dataset_fps == 10  # CueRecall: 20-frame episodes at 10 fps
