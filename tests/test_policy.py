"""VpwemPolicy: denoiser masks, EMA, stateful inference, save/load, determinism and input errors."""

import json
from pathlib import Path

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_vpwem.nn.denoiser import action_frame_index, condition_mixing_mask, condition_visibility_mask
from lerobot_vpwem.nn.ema import ExponentialMovingAverage
from lerobot_vpwem.policies.mail_vpwem.configuration_mail_vpwem import MailVpwemConfig
from lerobot_vpwem.policies.mail_vpwem.modeling_mail_vpwem import MailVpwemPolicy
from lerobot_vpwem.policies.vpwem.batch import prepare_training_batch
from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy, memory_card_section, select_by_past_actions

from helpers import (
    ACTION_DIM,
    STATE_DIM,
    assert_same_actions,
    frame,
    history_batch,
    tiny_config,
    tiny_policy,
    train_batch,
)


def test_condition_mask_hides_future_frames_only():
    mask = condition_visibility_mask(n_action_tokens=4, n_memory_tokens=2, n_obs_tokens=2)
    # columns: step, mem, mem, o_{t-1}, o_t ; rows: a_{t-1}, a_t, a_{t+1}, a_{t+2}
    assert mask.tolist() == [
        [False, False, False, False, True],
        [False, False, False, False, False],
        [False, False, False, False, False],
        [False, False, False, False, False],
    ]


def test_condition_mixing_mask_is_causal_in_time():
    # rows / columns: mem, mem, o_{t-1}, o_t
    assert condition_mixing_mask(n_memory_tokens=2, n_obs_tokens=2).tolist() == [
        [False, False, True, True],
        [False, False, True, True],
        [False, False, False, True],
        [False, False, False, False],
    ]


@pytest.mark.parametrize("policy_cls", [VpwemPolicy, MailVpwemPolicy])
@pytest.mark.parametrize("option", [dict(condition_layers=1, condition_heads=2), dict(memory_fusion="mlp")])
def test_memory_can_rewrite_working_tokens_but_never_shows_a_newer_frame(policy_cls, option):
    """Condition layers and memory fusion both let the memory reach the working-memory tokens."""
    denoiser = tiny_policy(policy_cls=policy_cls, **option).eval().model.denoiser
    working, episodic = torch.randn(3, 2, 32), torch.randn(3, 2, 32)
    base = denoiser.encode_condition(working, episodic)  # (B, M + L, D): mem, mem, o_{t-1}, o_t
    newer = working.clone()
    newer[:, 1] += 1.0  # change o_t only
    changed = denoiser.encode_condition(newer, episodic)
    torch.testing.assert_close(changed[:, :3], base[:, :3])
    assert not torch.allclose(changed[:, 3], base[:, 3])
    other_memory = denoiser.encode_condition(working, episodic + 1.0)
    assert not torch.allclose(other_memory[:, 2:], base[:, 2:])  # the memory reaches the working tokens
    # Off in the paper's denoiser: no extra weights, working tokens independent of the memory.
    plain = tiny_policy(policy_cls=policy_cls, memory_fusion="none").model.denoiser
    assert plain.condition_encoder is None and plain.memory_fusion is None
    torch.testing.assert_close(
        plain.encode_condition(working, episodic + 1.0)[:, 2:], plain.encode_condition(working, episodic)[:, 2:]
    )


def test_each_action_token_is_aligned_with_the_newest_frame_it_may_see():
    # a_{t-1} with o_{t-1}; a_t and every future action with o_t
    assert action_frame_index(n_action_tokens=4, n_obs_tokens=2).tolist() == [0, 1, 1, 1]
    assert action_frame_index(n_action_tokens=3, n_obs_tokens=1).tolist() == [0, 0, 0]
    visible = ~condition_visibility_mask(n_action_tokens=4, n_memory_tokens=0, n_obs_tokens=2)[:, 1:]  # (T_a, L)
    assert visible.long().cumsum(1).argmax(1).tolist() == action_frame_index(4, 2).tolist()


@pytest.mark.parametrize("policy_cls", [VpwemPolicy, MailVpwemPolicy])
def test_frame_conditioned_actions_add_each_action_tokens_frame_to_its_input(policy_cls):
    """With the flag the frames reach the actions besides attention; the transformer's past action a_{t-1}
    still never depends on the newer frame o_t. Without it the denoiser has no such weights (old checkpoints)."""
    torch.manual_seed(0)
    denoiser = tiny_policy(policy_cls=policy_cls, frame_conditioned_actions=True).eval().model.denoiser
    plain = tiny_policy(policy_cls=policy_cls).eval().model.denoiser
    assert plain.frame_to_actions is None and not any("frame_to_actions" in k for k in plain.state_dict())
    working, episodic = torch.randn(3, 2, 32), torch.randn(3, 2, 32)
    actions, steps = torch.randn(3, denoiser.action_frames.numel(), ACTION_DIM), torch.tensor([1, 5, 9])
    base = denoiser(actions, steps, denoiser.encode_condition(working, episodic))
    newer = working.clone()
    newer[:, 1] += 1.0  # change o_t only
    changed = denoiser(actions, steps, denoiser.encode_condition(newer, episodic))
    assert not torch.allclose(changed[:, 1:], base[:, 1:])
    if policy_cls is VpwemPolicy:  # Mamba reads every frame before the first action by design
        torch.testing.assert_close(changed[:, :1], base[:, :1])
    with torch.no_grad():
        denoiser.frame_to_actions.weight.zero_()
        denoiser.frame_to_actions.bias.zero_()
    condition = denoiser.encode_condition(working, episodic)
    torch.testing.assert_close(denoiser.action_inputs(actions @ torch.ones(ACTION_DIM, 32), condition),
                               actions @ torch.ones(ACTION_DIM, 32))


@pytest.mark.parametrize("images", [False, True])
@pytest.mark.parametrize("memory", [True, False])
def test_forward_backward_shapes(images, memory):
    policy = tiny_policy(images=images, use_episodic_memory=memory)
    batch = train_batch(policy, images=images)
    loss, info = policy(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in policy.trainable_parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    assert ("memory_frames" in info) is memory
    per_sample, _ = policy(batch, reduction="none")
    assert per_sample.shape == (4,)


def test_memory_off_is_the_same_denoiser_without_memory_tokens():
    on, off = tiny_policy(), tiny_policy(use_episodic_memory=False)
    assert off.model.compressor is None and off.model.denoiser.memory_in is None
    assert off.config.observation_delta_indices == [-1, 0]
    memory_only = ("memory_in", "memory_fusion", "cond_pos")
    shapes_on = {k: v.shape for k, v in on.model.denoiser.state_dict().items() if not k.startswith(memory_only)}
    shapes_off = {k: v.shape for k, v in off.model.denoiser.state_dict().items() if not k.startswith("cond_pos")}
    assert shapes_on == shapes_off


def test_padded_action_tokens_are_ignored_by_the_loss():
    policy = tiny_policy(memory_dropout=0.0)
    batch = train_batch(policy)
    batch["action_is_pad"][:, -3:] = True
    torch.manual_seed(0)
    loss_a, _ = policy(batch)
    batch["action"][:, -3:] += 100.0
    torch.manual_seed(0)
    loss_b, _ = policy(batch)
    torch.testing.assert_close(loss_a, loss_b)


def test_memory_dropout_zeroes_whole_sets_in_training_only():
    policy = tiny_policy(memory_dropout=0.5)
    memory = torch.ones(200, 2, 8)
    torch.manual_seed(0)
    dropped = policy.train()._drop_memory(memory)
    per_sample = dropped.flatten(1)
    assert ((per_sample == 0).all(1) | (per_sample == 1).all(1)).all()
    assert 0.3 < (per_sample == 0).all(1).float().mean() < 0.7
    assert torch.equal(policy.eval()._drop_memory(memory), memory)


def test_ema_tracks_online_weights_and_is_used_for_inference():
    policy = tiny_policy()
    assert not any(p.requires_grad for p in policy.ema.parameters())
    assert all(id(p) not in {id(q) for q in policy.ema.parameters()} for p in policy.trainable_parameters())
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(1.0)
    before = [p.clone() for p in policy.ema.model.parameters()]
    policy.update()
    first_decay = (1 + 0) / (10 + 0)
    for p_ema, p_old, p_new in zip(policy.ema.model.parameters(), before, policy.model.parameters(), strict=True):
        torch.testing.assert_close(p_ema, first_decay * p_old + (1 - first_decay) * p_new)
    assert int(policy.ema.num_updates) == 1
    assert policy.inference_model is policy.ema.model
    without_ema = tiny_policy(use_ema=False)
    assert without_ema.inference_model is without_ema.model


def test_ema_decay_warms_up_to_its_cap():
    ema = ExponentialMovingAverage(torch.nn.Linear(2, 2), decay=0.999)
    ema.num_updates.fill_(10**6)
    assert ema.current_decay() == 0.999
    assert ExponentialMovingAverage(torch.nn.Linear(2, 2), 0.999, warmup=False).current_decay() == 0.999


@pytest.mark.parametrize(
    "policy_cls,extra", [(VpwemPolicy, {}), (MailVpwemPolicy, {"mamba_layers": 2})], ids=["vpwem", "mail_vpwem"]
)
def test_select_action_queue_and_reset(policy_cls, extra):
    policy = tiny_policy(policy_cls=policy_cls, n_action_steps=4, chunk_size=6, **extra).eval()
    actions = [policy.select_action(frame()) for _ in range(9)]
    assert all(a.shape == (2, ACTION_DIM) for a in actions)
    assert int(policy.memory_state.step[0]) == 8
    assert policy.episodic_memory.shape == (2, policy.config.n_memory_tokens, policy.config.dim_model)
    assert policy.predict_action_chunk(frame()).shape == (2, 4, ACTION_DIM)
    policy.reset()
    assert policy.memory_state is None and policy.queued_actions == 0 and policy.episodic_memory is None


def test_per_step_state_size_is_constant():
    policy = tiny_policy(cache_size=4, subsample_ratio=1).eval()
    sizes = []
    for _ in range(40):
        policy.select_action(frame())
        memory = policy.memory_state
        tensors = [memory.window, *vars(memory.compressor_state).values()]
        sizes.append(sum(t.numel() for t in tensors))
    assert len(set(sizes)) == 1


def test_rows_are_independent_so_finished_envs_do_not_disturb_others():
    """lerobot-eval keeps stepping rows whose env finished (and autoreset); their inputs must not change the
    other rows' actions."""
    policy = tiny_policy().eval()
    torch.manual_seed(1)
    frames = [frame(2) for _ in range(10)]
    altered = [{k: v.clone() for k, v in f.items()} for f in frames]
    for f in altered[5:]:
        f["observation.state"][1] = torch.randn(STATE_DIM) * 10  # row 1 "finished" and restarted
    outputs = []
    for sequence in (frames, altered):
        policy.reset()
        torch.manual_seed(2)
        outputs.append(torch.stack([policy.select_action(f) for f in sequence]))
    torch.testing.assert_close(outputs[0][:, 0], outputs[1][:, 0])
    assert not torch.equal(outputs[0][5:, 1], outputs[1][5:, 1])  # untrained: the actions saturate, but row 1 moved


def test_determinism_under_seed():
    def run():
        policy = tiny_policy(seed=7).eval()
        torch.manual_seed(3)
        return torch.stack([policy.select_action(frame()) for _ in range(10)])

    torch.testing.assert_close(run(), run())


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    policy = tiny_policy(images=True)
    loss, _ = policy(train_batch(policy, images=True))
    loss.backward()
    policy.update()
    policy.save_pretrained(tmp_path)
    loaded = VpwemPolicy.from_pretrained(tmp_path)
    assert loaded.config.summary_cache_mode == policy.config.summary_cache_mode
    assert int(loaded.ema.num_updates) == 1
    torch.manual_seed(0)
    assert_same_actions(policy, loaded, [frame(images=True) for _ in range(12)])


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="summary_cache_mode"):
        tiny_config(summary_cache_mode="both")
    with pytest.raises(ValueError, match="n_action_steps"):
        tiny_config(n_action_steps=9, chunk_size=8)
    with pytest.raises(ValueError, match="divisible"):
        tiny_config(dim_model=33)
    with pytest.raises(ValueError, match="condition_heads"):
        tiny_config(condition_layers=1, condition_heads=5)
    with pytest.raises(ValueError, match="condition_layers"):
        tiny_config(condition_layers=-1)
    with pytest.raises(ValueError, match="memory_fusion"):
        tiny_config(memory_fusion="film")
    with pytest.raises(ValueError, match="memory_fusion='none'"):
        tiny_config(memory_fusion="mlp", use_episodic_memory=False)
    with pytest.raises(ValueError, match="memory_carry"):
        tiny_config(memory_carry=True, summary_cache_mode="input")
    with pytest.raises(ValueError, match="memory_gate_first_write"):
        tiny_config(memory_gate=True, memory_gate_first_write="replace")
    for memory_only in ({"memory_gate": True}, {"memory_carry": True}, {"compressor_bptt_pushes": 4}, {"memory_recall_weight": 1.0}):
        with pytest.raises(ValueError, match=f"`{next(iter(memory_only))}` only act on the episodic memory"):
            tiny_config(use_episodic_memory=False, **memory_only)


def test_error_on_missing_camera():
    policy = tiny_policy(images=True).eval()
    with pytest.raises(ValueError, match=r"Missing input `observation.images.cam`.*camera"):
        policy.select_action(frame())


def test_error_on_wrong_state_dim():
    policy = tiny_policy().eval()
    with pytest.raises(ValueError, match=r"observation.state.*expected \(B, 5\)"):
        policy.select_action({"observation.state": torch.randn(2, STATE_DIM + 1)})
    batch = train_batch(policy)
    batch["observation.state"] = batch["observation.state"][..., :3]
    with pytest.raises(ValueError, match=r"observation.state.*expected \(B, 10, 5\)"):
        policy(batch)


def test_error_on_nan_observation():
    policy = tiny_policy().eval()
    obs = frame()
    obs["observation.state"][0, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        policy.select_action(obs)
    batch = train_batch(policy)
    batch["action"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="`action` contains NaN"):
        policy(batch)


def test_error_on_time_axis_at_inference_and_batch_size_change():
    policy = tiny_policy().eval()
    with pytest.raises(ValueError, match="time axis"):
        policy.select_action({"observation.state": torch.randn(2, 3, STATE_DIM)})
    policy.select_action(frame(2))
    with pytest.raises(ValueError, match="reset"):
        policy.select_action(frame(3))


def test_error_on_dataset_without_episodes(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"s{i}" for i in range(STATE_DIM)]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["a0", "a1"]},
    }
    LeRobotDataset.create("local/empty", 10, features=features, root=tmp_path / "empty", use_videos=False).finalize()
    meta = LeRobotDatasetMetadata("local/empty", root=tmp_path / "empty")
    with pytest.raises(ValueError, match="no episodes"):
        VpwemPolicy(tiny_config(), dataset_meta=meta)


def test_error_on_config_without_inputs():
    config = tiny_config()
    config.input_features = {}
    with pytest.raises(ValueError, match="at least one input"):
        config.validate_features()


def test_loss_includes_the_past_action_tokens():
    """PTP: a_{t-L+1}..a_{t-1} are predicted and scored like the future ones (sample prediction: the targets
    are the actions themselves, so shifting the past ones must raise the loss)."""
    policy = tiny_policy(memory_dropout=0.0, n_obs_steps=3, prediction_type="sample")
    batch = train_batch(policy)
    torch.manual_seed(0)
    reference, _ = policy(batch)
    batch["action"][:, :2] += 100.0
    torch.manual_seed(0)
    assert policy(batch)[0] > reference + 1.0


def test_ptp_selection_executes_the_sample_that_agrees_with_the_executed_past():
    executed = torch.randn(2, 2, ACTION_DIM)
    samples = torch.randn(2, 3, 10, ACTION_DIM)
    samples[0, 2, :2] = executed[0]  # row 0: sample 2 agrees; row 1: sample 1 agrees
    samples[1, 1, :2] = executed[1]
    chosen = select_by_past_actions(samples, executed, step=torch.tensor([4, 4]), n_past=2)
    torch.testing.assert_close(chosen[0], samples[0, 2])
    torch.testing.assert_close(chosen[1], samples[1, 1])
    # Episode start: nothing executed yet -> sample 0; at step 0 no past step exists, so every sample ties.
    torch.testing.assert_close(select_by_past_actions(samples, None, torch.tensor([0, 0]), 2), samples[:, 0])
    torch.testing.assert_close(select_by_past_actions(samples, executed, torch.tensor([0, 0]), 2), samples[:, 0])


def test_ptp_select_action_remembers_what_it_returned():
    policy = tiny_policy(n_obs_steps=3, ptp_num_samples=4, n_action_steps=2, chunk_size=4).eval()
    returned = [policy.select_action(frame(2)) for _ in range(5)]
    assert all(a.shape == (2, ACTION_DIM) for a in returned)
    torch.testing.assert_close(policy.executed_actions, torch.stack(returned[-2:], dim=1))
    with pytest.raises(ValueError, match="n_obs_steps"):
        tiny_config(n_obs_steps=1, ptp_num_samples=2)


def test_memory_guidance_zero_acts_without_the_memory_and_one_with_it():
    """Two episodes whose last frames are the same but whose pushed (earlier) frames differ: their memories
    differ, their working windows do not. Guidance 0 is the memory-less prediction (both act the same under the
    same noise), 1 reads the memory (they do not)."""
    policy = tiny_policy().eval()
    config = policy.config
    shared = [frame(1) for _ in range(config.n_obs_steps)]
    episodes = [[frame(1) for _ in range(3 * config.subsample_ratio)] + shared for _ in range(2)]

    def act(episode: list[dict], scale: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(memory (1, M, D), chunk (1, T_a, A)) after observing the episode, under fixed diffusion noise."""
        config.memory_guidance_scale = scale
        policy.reset()
        for obs in episode:
            policy.observe(obs)
        torch.manual_seed(0)
        return policy.episodic_memory, policy._denoise()

    memories, without = zip(*(act(episode, 0.0) for episode in episodes))
    assert not torch.allclose(memories[0], memories[1])
    torch.testing.assert_close(without[0], without[1])
    with_memory = [act(episode, 1.0)[1] for episode in episodes]
    assert not torch.allclose(with_memory[0], with_memory[1])
    assert not torch.allclose(act(episodes[0], 3.0)[1], with_memory[0])


def test_memory_guidance_needs_a_denoiser_trained_without_the_memory_sometimes():
    with pytest.raises(ValueError, match="memory_dropout"):
        tiny_config(memory_guidance_scale=2.0, memory_dropout=0.0)
    with pytest.raises(ValueError, match="use_episodic_memory"):
        tiny_config(memory_guidance_scale=2.0, use_episodic_memory=False)
    with pytest.raises(ValueError, match=">= 0"):
        tiny_config(memory_guidance_scale=-1.0)


def test_optimiser_groups_give_the_compressor_its_own_learning_rate():
    policy = tiny_policy(compressor_lr_scale=10.0, optimizer_lr=1e-3)
    rest, compressor = policy.get_optim_params()
    assert compressor["lr"] == pytest.approx(1e-2) and "lr" not in rest  # the rest takes the optimiser's lr
    assert {id(p) for p in compressor["params"]} == {id(p) for p in policy.model.compressor.parameters()}
    assert len(rest["params"]) + len(compressor["params"]) == len(policy.trainable_parameters())
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    assert [group["lr"] for group in optimizer.param_groups] == pytest.approx([1e-3, 1e-2])
    (only,) = tiny_policy(use_episodic_memory=False).get_optim_params()  # no compressor, one group
    assert len(only["params"]) == len(list(tiny_policy(use_episodic_memory=False).model.parameters()))


def test_memory_gate_adds_a_trained_write_gate_initialised_to_the_training_push_count():
    assert tiny_policy(memory_gate=False).model.compressor.write_gate is None  # the paper's: the last pass's output
    policy = tiny_policy(memory_gate=True, compressor_bptt_pushes=2).train()
    gate = policy.model.compressor.write_gate
    time_constants = 1 + gate.bias.detach().exp()  # 1 / (1 - sigmoid(b))
    assert time_constants.min() >= 2 - 1e-4 and time_constants.max() <= policy.config.max_memory_frames + 1e-4
    loss, _ = policy(train_batch(policy, batch_size=8))
    loss.backward()
    assert gate.weight.grad is not None and gate.weight.grad.abs().sum() > 0
    card = memory_card_section(policy.config)
    assert "| memory write gate (`memory_gate`) | on, first write in full |" in card
    assert "| backpropagation through the last K memory pushes (`compressor_bptt_pushes`) | 2 |" in card
    assert "| auxiliary losses | observation reconstruction x 1 |" in card
    assert policy.model.compressor.full_first_write  # the default: a row's first pass is the memory
    blend = tiny_policy(memory_gate=True, memory_gate_first_write="blend")
    assert not blend.model.compressor.full_first_write
    assert "| memory write gate (`memory_gate`) | on, first write blended |" in memory_card_section(blend.config)


def test_memory_batch_norm_is_the_default_and_reads_a_normalised_memory():
    paper = tiny_policy(memory_norm="none")
    assert not any("memory_norm" in key for key in paper.state_dict())  # the paper's model: no extra weights
    policy = tiny_policy()
    assert isinstance(policy.model.memory_norm, torch.nn.BatchNorm1d)
    policy.train()
    loss, _ = policy(train_batch(policy, batch_size=8))
    loss.backward()
    assert policy.model.memory_norm.weight.grad is not None
    policy.update()  # the EMA copy takes the running statistics
    assert torch.equal(policy.ema.model.memory_norm.running_mean, policy.model.memory_norm.running_mean)
    policy.eval().reset()
    for _ in range(8):
        policy.select_action(frame(batch_size=3))
    raw = policy.memory_state.episodic
    norm = policy.inference_model.memory_norm
    expected = (raw - norm.running_mean) / torch.sqrt(norm.running_var + norm.eps) * norm.weight + norm.bias
    torch.testing.assert_close(policy.episodic_memory, expected)  # what the denoiser reads
    single = tiny_policy(n_memory_tokens=1).train()
    with pytest.raises(ValueError, match="batch_size x n_memory_tokens"):
        single(train_batch(single, batch_size=1))
    with pytest.raises(ValueError, match="memory_norm"):
        tiny_policy(memory_norm="layer")


def test_diffusion_loss_is_the_training_loss_without_auxiliary_losses():
    policy = tiny_policy(memory_recall_weight=1.0).eval()  # eval: no memory dropout, so both paths match
    batch = train_batch(policy)
    torch.manual_seed(1)
    total, info = policy(batch, reduction="none")  # (B,) diffusion + weighted recall
    torch.manual_seed(1)
    diffusion = policy.diffusion_loss(batch)  # (B,)
    assert diffusion.shape == (4,)
    torch.testing.assert_close(diffusion.mean().item(), info["loss"])
    assert (total >= diffusion).all() and (total > diffusion).any()  # recall is 0 where nothing was pushed


def test_memory_encoder_grad_trains_the_encoder_through_the_memory_without_changing_the_loss():
    losses, gradients = [], []
    for through_memory in (False, True):
        # Same weights; eval: no memory dropout; no reconstruction loss, which reads the memory frames with gradient.
        policy = tiny_policy(memory_encoder_grad=through_memory, observation_reconstruction_weight=0).eval()
        batch = train_batch(policy, batch_size=8)
        torch.manual_seed(1)
        loss, _ = policy(batch)
        loss.backward()
        losses.append(loss.item())
        gradients.append(policy.model.encoder.fuse[0].weight.grad.clone())
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    assert not torch.allclose(gradients[0], gradients[1])  # the memory path adds to the encoder's gradient
    with pytest.raises(ValueError, match="frozen_encoder_path"):
        tiny_config(memory_encoder_grad=True, frozen_encoder_path="stage1")


@pytest.mark.parametrize("bptt", [0, 6])
def test_memory_encoder_grad_keeps_the_graph_only_of_frames_that_get_a_gradient(bptt, monkeypatch):
    """Frames older than the last pass's observation cache and the BPTT pushes are encoded without graph: the
    encoder's gradient is the same as with every memory frame encoded with graph, at fewer frames."""
    torch.manual_seed(3)
    episodes = {"observation.state": torch.randn(4, 60, STATE_DIM)}
    gradients, frames_with_graph = [], []
    for every_frame in (False, True):
        # Encoder grad: default on; the reconstruction loss would read the extra frames with graph.
        policy = tiny_policy(max_history_frames=60, compressor_bptt_pushes=bptt, observation_reconstruction_weight=0).eval()
        if every_frame:
            monkeypatch.setattr(policy.model.compressor, "first_slot_with_gradient", lambda n_frames, bptt_pushes: 0)
        sizes = []
        policy.model.encoder.register_forward_hook(lambda m, i, out: sizes.append((out.shape[0], torch.is_grad_enabled())))
        batch = history_batch(policy.config, episodes, torch.tensor([59, 50, 40, 30]))
        torch.manual_seed(1)
        loss, _ = policy(batch)
        loss.backward()
        gradients.append(policy.model.encoder.fuse[0].weight.grad.clone())
        frames_with_graph.append(sum(n for n, grad in sizes if grad))
    torch.testing.assert_close(gradients[0], gradients[1], rtol=1e-4, atol=1e-10)  # the gradients are ~1e-6 here
    assert frames_with_graph[0] < frames_with_graph[1]


@pytest.mark.parametrize(
    ("config_cls", "overrides", "expected"),
    [
        (VpwemConfig, {}, True),  # DP-VPWEM: on by default
        (VpwemConfig, {"frozen_encoder_path": "stage1"}, False),  # unset + frozen encoder: off, no config error
        (VpwemConfig, {"use_episodic_memory": False}, False),
        (VpwemConfig, {"memory_encoder_grad": False}, False),  # the paper
        (MailVpwemConfig, {}, False),  # MaIL-VPWEM: the sweep showed no gain, so the paper's default
        (MailVpwemConfig, {"memory_encoder_grad": True}, True),
    ],
)
def test_memory_encoder_grad_unset_resolves_per_policy_type(config_cls, overrides, expected):
    config = tiny_config(config_cls=config_cls, **overrides)
    assert config.memory_encoder_grad is overrides.get("memory_encoder_grad")  # saved as given: unset stays None
    assert config.trains_encoder_through_memory is expected


def test_the_memory_recipe_fills_only_what_is_unset_and_the_checkpoint_records_it(tmp_path):
    """DP-VPWEM's unset memory options take the seed sweep's recipe (`VpwemConfig.memory_recipe`), MaIL-VPWEM's
    the paper's; without episodic memory, without low-dim inputs or with a frozen encoder the options that
    cannot act resolve off instead of raising; a value given explicitly always wins."""
    policy = tiny_policy()
    c = policy.config
    assert (c.memory_gate, c.compressor_bptt_pushes, c.memory_fusion, c.observation_reconstruction_weight) == (
        True, 20, "mlp", 1.0
    )
    assert policy.model.compressor.write_gate is not None and policy.model.reconstruction_head is not None
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())  # resolved values, not None: a later recipe
    assert saved["memory_gate"] is True and saved["observation_reconstruction_weight"] == 1.0  # cannot change it
    assert saved["compressor_bptt_pushes"] == 20 and saved["memory_fusion"] == "mlp"
    assert VpwemPolicy.from_pretrained(tmp_path).config.memory_gate is True
    off = tiny_policy(use_episodic_memory=False).config
    assert (off.memory_gate, off.compressor_bptt_pushes, off.memory_fusion, off.observation_reconstruction_weight) == (
        False, 0, "none", 0.0
    )
    images_only = tiny_policy(images=True, input_features={
        "observation.images.cam": PolicyFeature(FeatureType.VISUAL, (3, 24, 24))
    })
    assert images_only.config.observation_reconstruction_weight == 0.0 and images_only.config.memory_gate
    assert tiny_config(frozen_encoder_path="stage1").observation_reconstruction_weight == 0.0
    mail = tiny_policy(policy_cls=MailVpwemPolicy).config
    assert (mail.memory_gate, mail.compressor_bptt_pushes, mail.memory_fusion, mail.observation_reconstruction_weight) == (
        False, 0, "none", 0.0
    )
    explicit = tiny_policy(memory_gate=False, compressor_bptt_pushes=3, memory_fusion="none",
                           observation_reconstruction_weight=0.25).config
    assert (explicit.memory_gate, explicit.compressor_bptt_pushes, explicit.memory_fusion) == (False, 3, "none")
    assert explicit.observation_reconstruction_weight == 0.25


def test_a_checkpoint_whose_config_predates_a_memory_option_fails_to_load_instead_of_running_random_weights(tmp_path):
    tiny_policy(memory_fusion="none").save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    del config["memory_fusion"]  # as written before the option existed: it now resolves to the recipe's "mlp"
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="memory_fusion=none"):
        VpwemPolicy.from_pretrained(tmp_path)


def test_the_recall_loss_is_off_by_default_and_trains_the_compressor_when_on():
    assert not any("recall_head" in key for key in tiny_policy().state_dict())
    policy = tiny_policy(memory_recall_weight=1.0).train()
    loss, info = policy(train_batch(policy, batch_size=8))
    assert info["recall_loss"] > 0 and loss.item() > info["loss"]  # the total adds the weighted recall error
    loss.backward()
    assert policy.model.recall_head.net[0].weight.grad.abs().sum() > 0
    assert policy.model.compressor.queries.grad.abs().sum() > 0
    per_sample, _ = policy(train_batch(policy, batch_size=8), reduction="none")
    assert per_sample.shape == (8,)
    with pytest.raises(ValueError, match="memory_recall_weight"):
        tiny_config(memory_recall_weight=-1.0)
    with pytest.raises(ValueError, match="memory_recall_target"):
        tiny_config(memory_recall_target="logits")


@pytest.mark.parametrize("through_memory", [False, True])
def test_the_observation_reconstruction_loss_reads_back_the_states_of_every_frame_with_encoder_gradient(through_memory):
    assert not any("reconstruction_head" in key for key in tiny_policy(observation_reconstruction_weight=0).state_dict())
    policy = tiny_policy(observation_reconstruction_weight=0.5, memory_encoder_grad=through_memory).eval()
    batch = train_batch(policy, batch_size=8)
    data = prepare_training_batch(batch, policy.config, policy.model.encoder.input_keys, check_finite=True)
    torch.manual_seed(1)  # the same draws of memory frames as the losses below
    history = policy._encode_history(data)
    states = data.observations["observation.state"]  # (B, T, d) normalised, oldest first
    window_only = policy.model.reconstruction_head.errors(history.working, states[:, -policy.config.n_obs_steps :])
    if through_memory:  # the memory frames encoded with gradient count too
        assert not torch.allclose(history.reconstruction, window_only.mean(1))
    else:
        torch.testing.assert_close(history.reconstruction, window_only.mean(1))
    torch.manual_seed(1)
    loss, info = policy(batch)
    torch.manual_seed(1)
    per_sample, _ = policy(batch, reduction="none")
    torch.manual_seed(1)
    torch.testing.assert_close(per_sample, policy.diffusion_loss(batch) + 0.5 * history.reconstruction)
    assert info["reconstruction_loss"] == pytest.approx(history.reconstruction.mean().item(), rel=1e-5)
    loss.backward()
    assert policy.model.reconstruction_head.linear.weight.grad.abs().sum() > 0
    assert policy.model.encoder.low_dim_mlp[0].weight.grad.abs().sum() > 0
    assert "| auxiliary losses | observation reconstruction x 0.5 |" in memory_card_section(policy.config)


def test_the_observation_reconstruction_loss_refuses_what_it_cannot_train():
    with pytest.raises(ValueError, match="observation_reconstruction_weight"):
        tiny_config(observation_reconstruction_weight=-1.0)
    with pytest.raises(ValueError, match="stage 2"):
        tiny_config(observation_reconstruction_weight=1.0, frozen_encoder_path="stage1")
    config = tiny_config(images=True, observation_reconstruction_weight=1.0)
    config.input_features.pop("observation.state")
    with pytest.raises(ValueError, match="observation_reconstruction_weight=0"):
        config.validate_features()


def test_select_action_and_predict_action_chunk_drivers_keep_the_same_memory():
    """Each call observes exactly one frame, so a driver that only calls predict_action_chunk (one per tick)
    and one that only calls select_action hold the same memory after the same frames."""
    frames = [frame() for _ in range(11)]
    by_action, by_chunk = tiny_policy(n_action_steps=4).eval(), tiny_policy(n_action_steps=4).eval()
    for f in frames:
        by_action.select_action(f)
        by_chunk.predict_action_chunk(f)
    a, b = by_action.memory_state, by_chunk.memory_state
    assert int(a.step[0]) == int(b.step[0]) == len(frames) - 1
    torch.testing.assert_close(a.window, b.window)
    torch.testing.assert_close(by_action.episodic_memory, by_chunk.episodic_memory)


def test_an_episode_longer_than_any_training_episode_warns_once_until_reset(caplog):
    policy = tiny_policy().eval()
    policy.config.longest_training_episode = 5
    for _ in range(5):
        policy.select_action(frame())
    assert not caplog.records
    for _ in range(4):
        policy.select_action(frame())
    assert len([r for r in caplog.records if "longest training episode (5 frames)" in r.getMessage()]) == 1
    policy.reset()
    for _ in range(3):
        policy.select_action(frame())
    assert len(caplog.records) == 1


def test_a_continuous_rollout_can_restart_the_memory_or_refuse_past_the_longest_training_episode():
    restarting = tiny_policy(on_long_episode="reset").eval()
    restarting.config.longest_training_episode = 5
    steps = []
    for _ in range(12):
        restarting.select_action(frame())
        steps.append(int(restarting.memory_state.step[0]))
    assert steps == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1]  # never a time stamp the training data did not have

    refusing = tiny_policy(on_long_episode="error").eval()
    refusing.config.longest_training_episode = 5
    for _ in range(5):
        refusing.select_action(frame())
    with pytest.raises(RuntimeError, match="--policy.on_long_episode=reset"):
        refusing.select_action(frame())


def test_an_unknown_long_episode_mode_is_refused():
    with pytest.raises(ValueError, match="on_long_episode"):
        tiny_config(on_long_episode="ignore")


def test_lerobots_async_policy_server_refuses_vpwem():
    """The server drops observations (similar ones, already-predicted steps) before predict_action_chunk, so a
    memory would count messages, not control ticks: that mode must stay refused for the VPWEM family."""
    import importlib.util

    import lerobot

    # Read the constants module itself: the package's __init__ needs the optional grpcio.
    path = Path(lerobot.__file__).parent / "async_inference" / "constants.py"
    spec = importlib.util.spec_from_file_location("policy_server_constants", path)
    constants = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(constants)
    assert "diffusion" in constants.SUPPORTED_POLICIES  # the list is still where this test reads it
    assert not {"vpwem", "mail_vpwem"} & set(constants.SUPPORTED_POLICIES)
