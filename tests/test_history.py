"""Which frames a training sample pushes, and whether inference pushes the same ones."""

import pytest
import torch

from lerobot_vpwem.policies.vpwem.history import dense_memory_frames, strided_memory_frames

from helpers import STATE_DIM, history_batch, tiny_policy


def pushed(current, history_len=30, n_obs=2, ratio=5, slots=8, choice="first", generator=None):
    frames = dense_memory_frames(torch.tensor([current]), slots, n_obs, ratio, history_len, choice, generator)
    return frames.timesteps[0][frames.valid[0]].tolist(), frames


def test_first_choice_pushes_segment_starts_that_left_the_window():
    assert pushed(0)[0] == []
    assert pushed(1)[0] == []
    assert pushed(2)[0] == [0]  # frame 0 leaves the 2-frame window at t = 2
    assert pushed(6)[0] == [0]
    assert pushed(7)[0] == [0, 5]
    assert pushed(29)[0] == [0, 5, 10, 15, 20, 25]


def test_history_cut_drops_old_segments_and_positions_index_the_history():
    timesteps, frames = pushed(60, history_len=30)  # fetched frames 31..60, out of window <= 58
    assert timesteps == [35, 40, 45, 50, 55]
    positions = frames.positions[0][frames.valid[0]]
    assert (positions == torch.tensor(timesteps) - 60 + 29).all()


def test_valid_slots_are_right_aligned():
    _, frames = pushed(12)
    valid = frames.valid[0].tolist()
    assert valid == sorted(valid)  # False ... False True ... True


def test_random_choice_stays_inside_its_segment_and_the_past():
    generator = torch.Generator().manual_seed(0)
    for current in range(2, 40):
        timesteps, _ = pushed(current, history_len=50, choice="random", generator=generator)
        assert [t // 5 for t in timesteps] == list(range(len(timesteps)))
        assert all(t <= current - 2 for t in timesteps)
    draws = {pushed(29, choice="random", generator=generator)[0][1] for _ in range(200)}
    assert draws == {5, 6, 7, 8, 9}


def test_too_few_slots_keep_the_newest_segments():
    timesteps, _ = pushed(29, slots=3)
    assert timesteps == [15, 20, 25]


@pytest.mark.parametrize(
    "n_obs,options",
    [(1, {}), (2, {}), (3, {}), (2, {"memory_carry": True}), (2, {"memory_gate": True}),
     (2, {"memory_gate": True, "memory_gate_first_write": "blend"}), (2, {"memory_carry": True, "memory_gate": True})],
)
def test_inference_memory_equals_training_memory(n_obs, options):
    """Unrolling select_action's caches frame by frame gives the episodic memory that training computes
    from the same episode's history (memory_frame_choice='first', eval mode so no dropout)."""
    policy = tiny_policy(
        history_sampling="dense", memory_frame_choice="first", use_ema=False, n_obs_steps=n_obs, **options
    ).eval()
    if policy.model.compressor.write_gate is not None:  # a trained gate: the keep gate depends on both of its inputs
        torch.nn.init.normal_(policy.model.compressor.write_gate.weight, std=0.3)
    length = 20
    episode = {"observation.state": torch.randn(1, length, STATE_DIM)}
    memories = []
    with torch.no_grad():
        for t in range(length):
            policy.observe({"observation.state": episode["observation.state"][:, t]})
            memories.append((policy.memory_state.episodic.clone(), policy.memory_state.window.clone()))
        for t in [0, 1, 4, 7, 13, 19]:
            batch = history_batch(policy.config, episode, torch.tensor([t]))
            working, episodic, _ = policy.encode_history(batch)
            torch.testing.assert_close(episodic, memories[t][0], atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(working, memories[t][1], atol=1e-5, rtol=1e-4)


def test_strided_slots_hit_each_segment_once_at_the_sample_phase():
    frames = strided_memory_frames(torch.tensor([1, 2, 13, 40]), n_slots=5, n_obs_steps=2, ratio=5)
    pushed = [row[valid].tolist() for row, valid in zip(frames.timesteps, frames.valid, strict=True)]
    assert pushed == [[], [0], [1, 6, 11], [18, 23, 28, 33, 38]]  # t=40: history cut keeps the newest 5
    assert frames.positions[0].tolist() == [0, 1, 2, 3, 4]


def test_strided_delta_indices_fetch_only_the_memory_candidates():
    policy = tiny_policy(max_history_frames=24, subsample_ratio=3, n_obs_steps=2)
    assert policy.config.observation_delta_indices == [-23, -20, -17, -14, -11, -8, -5, -2, -1, 0]
    assert policy.config.max_memory_frames == 8


@pytest.mark.parametrize("n_obs,options", [(1, {}), (2, {}), (2, {"memory_gate": True}), (3, {"memory_carry": True})])
def test_strided_training_memory_equals_inference_at_every_frame(n_obs, options):
    """A strided sample at frame t pushes t-L, t-L-r, ...; inference keeps one state per phase and reads the
    one that just took frame t-L, so both compute the same memory at every t, not only at (t - L) mod r = 0."""
    policy = tiny_policy(use_ema=False, n_obs_steps=n_obs, max_history_frames=40, **options).eval()
    if policy.model.compressor.write_gate is not None:  # a trained gate: the keep gate depends on both of its inputs
        torch.nn.init.normal_(policy.model.compressor.write_gate.weight, std=0.3)
    ratio, length = policy.config.subsample_ratio, 23
    assert policy.config.history_sampling == "strided" and ratio > 1
    episodes = {"observation.state": torch.randn(2, length, STATE_DIM)}
    memories = []
    with torch.no_grad():
        for t in range(length):
            policy.observe({"observation.state": episodes["observation.state"][:, t]})
            memories.append(policy.memory_state.episodic.clone())
        assert policy.memory_state.compressor_state.memory.shape[0] == 2 * ratio  # one state per phase and row
        for t in range(length):
            _, episodic, _ = policy.encode_history(history_batch(policy.config, episodes, torch.tensor([t, t])))
            torch.testing.assert_close(episodic, memories[t], atol=1e-5, rtol=1e-4)
        assert not torch.allclose(memories[n_obs + 1], memories[n_obs + ratio])  # the phases hold other frames


def test_padding_that_disagrees_with_timestamps_is_rejected():
    policy = tiny_policy()
    batch = history_batch(policy.config, {"observation.state": torch.randn(2, 30, STATE_DIM)}, torch.tensor([3, 20]))
    batch["timestamp"] = batch["timestamp"] + 0.5  # 5 frames off at 10 fps
    with pytest.raises(ValueError, match="disagree"):
        policy.encode_history(batch)
