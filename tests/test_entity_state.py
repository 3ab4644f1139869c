"""The entity state encoder: objects share one record encoder, the context picks among them, bad layouts fail."""

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_vpwem.nn.entity_state import EntityStateEncoder, ObjectAttention, key_dropout_mask
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy, memory_card_section

from helpers import STATE_DIM, history_batch, tiny_config

OBJECTS, RECORD, EXTRA = 3, 4, 2  # three object records of four features, then two other environment features
ENV_DIM = OBJECTS * RECORD + EXTRA


def entity_config(**overrides):
    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV_DIM,)),
    }
    layout = dict(input_features=features, state_entities=OBJECTS, state_entity_size=RECORD)
    return tiny_config(**{**layout, **overrides})


def test_every_object_goes_through_the_same_record_encoder_and_its_slot_tells_it_apart():
    torch.manual_seed(0)
    encoder = EntityStateEncoder(STATE_DIM, ENV_DIM, OBJECTS, RECORD, dim=16, heads=2)
    robot, env = torch.randn(6, STATE_DIM), torch.randn(6, ENV_DIM)
    out = encoder(robot, env)
    assert out.shape == (6, 2 * 16)
    order = torch.tensor([2, 0, 1])
    records = env[:, : OBJECTS * RECORD].unflatten(1, (OBJECTS, RECORD))[:, order].flatten(1)
    swapped = torch.cat([records, env[:, OBJECTS * RECORD :]], dim=1)
    assert not torch.allclose(encoder(robot, swapped), out, atol=1e-4)  # slots differ: order matters
    with torch.no_grad():
        encoder.slot.copy_(encoder.slot[order])  # the same objects in the same slots as before
    torch.testing.assert_close(encoder(robot, swapped), out)


def test_the_slot_embedding_picks_which_record_is_read_and_only_the_records_are_read():
    """Slot in the keys only: two objects with the same record read the same whatever their slots,
    so the attended vector does not depend on how the attention weighs them; with the slot in
    the values too (``slot_in_values``, as first built) it does."""
    torch.manual_seed(0)
    env = torch.randn(5, ENV_DIM)
    env[:, :RECORD] = env[:, RECORD : 2 * RECORD] = env[:, 2 * RECORD : 3 * RECORD]  # three identical records
    robot, attended = torch.randn(5, STATE_DIM), slice(16, 32)
    for slot_in_values in (False, True):
        encoder = EntityStateEncoder(STATE_DIM, ENV_DIM, OBJECTS, RECORD, dim=16, heads=2, slot_in_values=slot_in_values)
        out = encoder(robot, env)[:, attended]
        with torch.no_grad():
            encoder.slot.mul_(3.0)  # other slots, other attention weights
        changed = not torch.allclose(encoder(robot, env)[:, attended], out, atol=1e-4)
        assert changed == slot_in_values, slot_in_values


def test_the_rest_of_the_state_decides_which_object_is_read():
    torch.manual_seed(0)
    encoder = EntityStateEncoder(STATE_DIM, ENV_DIM, OBJECTS, RECORD, dim=16, heads=2)
    robot, env = torch.randn(1, STATE_DIM), torch.randn(1, ENV_DIM)
    other = env.clone()
    other[:, OBJECTS * RECORD :] += 3.0  # only the trailing (non-object) features change
    attended = slice(16, 32)
    assert not torch.allclose(encoder(robot, env)[:, attended], encoder(robot, other)[:, attended], atol=1e-3)
    without_context = EntityStateEncoder(0, OBJECTS * RECORD, OBJECTS, RECORD, dim=16, heads=2)
    assert without_context(None, env[:, : OBJECTS * RECORD]).shape == (1, 32)  # a learned query alone


def test_key_dropout_hides_objects_from_heads_but_never_all_of_them():
    torch.manual_seed(0)
    assert key_dropout_mask(4, 2, OBJECTS, 0.0, torch.device("cpu")) is None
    mask = key_dropout_mask(2000, 4, 9, 0.25, torch.device("cpu"))  # (rows, heads, keys)
    assert mask.shape == (2000, 4, 9)
    assert 0.23 < mask.float().mean() < 0.27
    assert not mask.all(-1).any()
    nearly_all = key_dropout_mask(500, 2, 2, 0.95, torch.device("cpu"))
    assert not nearly_all.all(-1).any() and nearly_all.any()  # a row that would hide both hides neither


def test_key_dropout_acts_in_training_only_and_a_hidden_object_gets_no_weight():
    torch.manual_seed(0)
    plain = EntityStateEncoder(STATE_DIM, ENV_DIM, OBJECTS, RECORD, dim=16, heads=2, slot_in_values=False)
    dropping = EntityStateEncoder(STATE_DIM, ENV_DIM, OBJECTS, RECORD, dim=16, heads=2, slot_in_values=False, key_dropout=0.5)
    dropping.load_state_dict(plain.state_dict())
    robot, env = torch.randn(64, STATE_DIM), torch.randn(64, ENV_DIM)
    plain.eval(), dropping.eval()
    torch.testing.assert_close(dropping(robot, env), plain(robot, env))  # evaluation: every object is read
    dropping.train()
    weights = dropping.attention_weights(robot, env)  # (N, heads, objects)
    torch.testing.assert_close(weights.sum(-1), torch.ones(64, 2))
    hidden = weights == 0
    assert 0.3 < hidden.float().mean() < 0.5  # p = 0.5, less the rows that would have hidden all three
    assert not hidden.all(-1).any()
    assert not torch.allclose(dropping(robot, env), plain(robot, env), atol=1e-4)


def test_a_saturated_head_learns_about_another_object_only_when_its_own_is_hidden():
    """The head reads object 0 alone (weight ~1): the loss's gradient on object 1's record vanishes without
    key dropout and is back whenever object 0 is hidden from that head."""
    torch.manual_seed(0)
    encoder = EntityStateEncoder(0, OBJECTS * RECORD, OBJECTS, RECORD, dim=16, heads=1, slot_in_values=False)
    with torch.no_grad():
        encoder.query.copy_(encoder.slot[0] * 50.0)  # a query aligned with object 0's slot: saturated
    env = torch.randn(32, OBJECTS * RECORD, requires_grad=True)
    record_grad = {}
    for p in (0.0, 0.5):
        encoder.attend.key_dropout = p
        env.grad = None
        encoder(None, env)[:, 16:].sum().backward()
        record_grad[p] = env.grad[:, RECORD : 2 * RECORD].abs().sum()  # object 1's record
    assert record_grad[0.5] > 1000 * record_grad[0.0], record_grad


def test_the_object_attention_computes_what_torch_multihead_attention_does():
    torch.manual_seed(0)
    attention = ObjectAttention(16, 4)
    query, keys, values = torch.randn(5, 16), torch.randn(5, 7, 16), torch.randn(5, 7, 16)
    attended, weights = attention(query, keys, values)
    expected, expected_weights = torch.nn.MultiheadAttention.forward(
        attention, query[:, None], keys, values, average_attn_weights=False
    )
    torch.testing.assert_close(attended, expected[:, 0])
    torch.testing.assert_close(weights, expected_weights[:, :, 0])
    assert "q_norm.weight" not in attention.state_dict()  # checkpoints without QK-norm keep their keys


def test_qk_norm_keeps_a_head_from_saturating_however_large_its_query():
    """Without QK-norm a 100x query drives each head to one object and the others' records get no gradient;
    with it the weights stay where they were and the gradient stays."""
    torch.manual_seed(0)
    grads, peaks = {}, {}
    for qk_norm in (False, True):
        torch.manual_seed(0)
        encoder = EntityStateEncoder(0, OBJECTS * RECORD, OBJECTS, RECORD, dim=16, heads=2, qk_norm=qk_norm)
        env = torch.randn(32, OBJECTS * RECORD, requires_grad=True)
        with torch.no_grad():
            encoder.query.copy_(torch.randn(16) * 100.0)
        peaks[qk_norm] = encoder.attention_weights(None, env).max(-1).values.min()
        encoder(None, env)[:, 16:].sum().backward()
        grads[qk_norm] = env.grad.abs().sum(0).unflatten(0, (OBJECTS, RECORD)).sum(-1).min()  # least-read object
    assert peaks[False] > 0.999 and peaks[True] < 0.99, peaks
    assert grads[True] > 1000 * grads[False], grads


def test_a_policy_with_entity_state_trains_its_record_encoder_instead_of_the_flat_mlp():
    torch.manual_seed(0)
    policy = VpwemPolicy(entity_config())
    policy.config.dataset_fps = 10  # history_batch's time stamps
    assert policy.model.encoder.low_dim_mlp is None
    episodes = {
        "observation.state": torch.randn(4, 30, STATE_DIM),
        "observation.environment_state": torch.randn(4, 30, ENV_DIM),
    }
    loss, _ = policy(history_batch(policy.config, episodes, torch.randint(0, 30, (4,))))
    loss.backward()
    assert policy.model.encoder.entity_state.entity[0].weight.grad.abs().sum() > 0
    assert policy.model.encoder.entity_state.slot.grad.abs().sum() > 0
    assert policy.model.encoder.entity_state.slot_in_values  # the default, as first built
    assert not VpwemPolicy(entity_config(state_entity_slots="keys")).model.encoder.entity_state.slot_in_values


def test_bad_entity_layouts_are_refused_with_the_fix():
    with pytest.raises(ValueError, match="go together"):
        tiny_config(state_entities=3)
    with pytest.raises(ValueError, match="state_entity_heads"):
        entity_config(state_entity_heads=5)
    with pytest.raises(ValueError, match=r"`state_entity_slots` must be one of \('keys', 'keys_values'\)"):
        entity_config(state_entity_slots="values")
    with pytest.raises(ValueError, match=r"`state_entity_key_dropout` is a probability in \[0, 1\), got 1"):
        entity_config(state_entity_key_dropout=1.0)
    for flag in ({"state_entity_key_dropout": 0.2}, {"state_entity_qk_norm": True}):
        with pytest.raises(ValueError, match="set `state_entities` / `state_entity_size`, or leave them off"):
            tiny_config(**flag)
    with pytest.raises(ValueError, match=r"3 x 5 = 15 features, but `observation.environment_state` has 14"):
        VpwemPolicy(entity_config(state_entity_size=5))
    with pytest.raises(ValueError, match="state_entities=0"):
        VpwemPolicy(tiny_config(state_entities=3, state_entity_size=4))  # no environment state at all


@pytest.mark.parametrize(
    "mode, card", [("second_read", "keys, read again by the episodic memory |"),
                   ("encoder", "keys, the episodic memory in the newest frame's query |")]
)
def test_the_memory_picks_which_of_the_newest_frames_objects_is_read(mode, card):
    torch.manual_seed(0)
    policy = VpwemPolicy(entity_config(state_entity_memory_query=mode, state_entity_slots="keys"))
    model = policy.model
    working, episodic = torch.randn(3, 2, 32), torch.randn(3, 2, 32)
    newest = {"observation.state": torch.randn(3, STATE_DIM), "observation.environment_state": torch.randn(3, ENV_DIM)}
    base = model.condition(working, episodic, newest)  # (B, M + L, D)
    assert base.shape == (3, 2 + 2, 32)
    other_memory = episodic.clone()
    other_memory[:, 0] += 2.0
    weights = model.memory_read_weights(working[:, -1], episodic, newest)
    assert weights.shape == (3, policy.config.state_entity_heads, OBJECTS)
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, policy.config.state_entity_heads))
    moved = model.memory_read_weights(working[:, -1], other_memory, newest)
    assert not torch.allclose(weights, moved, atol=1e-4)  # the memory decides which object is read
    other_objects = {**newest, "observation.environment_state": newest["observation.environment_state"].clone()}
    other_objects["observation.environment_state"][:, :RECORD] += 3.0
    assert not torch.allclose(model.condition(working, episodic, other_objects), base, atol=1e-4)
    plain = model.denoiser.encode_condition(working, episodic)
    torch.testing.assert_close(plain[:, :-1], base[:, :-1])  # the memory and older frames' tokens are untouched
    assert not torch.allclose(plain[:, -1], base[:, -1], atol=1e-4)  # the newest frame's token is rebuilt
    with pytest.raises(ValueError, match=r"whose \['observation.state', 'observation.environment_state'\] this batch"):
        model.condition(working, episodic, None)

    policy.config.dataset_fps = 10
    episodes = {
        "observation.state": torch.randn(4, 30, STATE_DIM),
        "observation.environment_state": torch.randn(4, 30, ENV_DIM),
    }
    loss, _ = policy(history_batch(policy.config, episodes, torch.randint(5, 30, (4,))))
    loss.backward()
    memory_weights = model.object_read.from_memory if mode == "second_read" else model.memory_to_query
    assert memory_weights.weight.grad.abs().sum() > 0
    model.zero_grad()
    model.condition(working, episodic, newest).square().sum().backward()  # through the newest token only
    assert model.encoder.entity_state.entity[0].weight.grad.abs().sum() > 0  # the records it reads train too
    assert card in memory_card_section(policy.config)
    dropping = VpwemPolicy(entity_config(state_entity_memory_query=mode, state_entity_key_dropout=0.25))
    assert "key dropout 0.25" in memory_card_section(dropping.config)
    assert dropping.model.encoder.entity_state.attend.key_dropout == 0.25
    if mode == "second_read":
        assert dropping.model.object_read.attend.key_dropout == 0.25
    normed = VpwemPolicy(entity_config(state_entity_memory_query=mode, state_entity_qk_norm=True))
    assert "QK-norm" in memory_card_section(normed.config)
    assert normed.model.encoder.entity_state.attend.q_norm is not None
    if mode == "second_read":
        assert normed.model.object_read.attend.k_norm is not None


@pytest.mark.parametrize("mode", ["second_read", "encoder"])
@pytest.mark.parametrize("n_obs, ptp", [(1, 1), (2, 2)])
def test_inference_reads_the_objects_with_the_memory_training_computes(mode, n_obs, ptp):
    """What predict_action_chunk hands the denoiser at frame t (EMA weights, memory guidance, PTP samples) equals
    the training sample's condition at t, with and without the memory."""
    torch.manual_seed(0)
    config = entity_config(
        state_entity_memory_query=mode, history_sampling="dense", memory_frame_choice="first", n_obs_steps=n_obs,
        memory_guidance_scale=2.0, ptp_num_samples=ptp, num_inference_steps=2,
    )
    policy = VpwemPolicy(config).eval()
    policy.config.dataset_fps = 10
    denoiser = policy.inference_model.denoiser
    assert denoiser is not policy.model.denoiser  # the EMA copy
    seen = []
    encode = denoiser.encode_condition
    denoiser.encode_condition = lambda working, episodic: seen.append(encode(working, episodic)) or seen[-1]
    length = 16
    episode = {
        "observation.state": torch.randn(1, length, STATE_DIM),
        "observation.environment_state": torch.randn(1, length, ENV_DIM),
    }
    with torch.no_grad():
        for t in range(length):
            seen.clear()
            policy.predict_action_chunk({key: value[:, t] for key, value in episode.items()})
            inputs = policy.denoiser_inputs(history_batch(policy.config, episode, torch.tensor([t])))
            without = policy.model.condition(inputs.working, torch.zeros_like(inputs.episodic), inputs.newest)
            assert len(seen) == 2  # with the memory, then without (guidance)
            torch.testing.assert_close(seen[0], inputs.condition, atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(seen[1], without, atol=1e-5, rtol=1e-4)


def test_a_memory_query_without_objects_or_memory_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="needs `state_entities`"):
        tiny_config(state_entity_memory_query="encoder")
    with pytest.raises(ValueError, match="use_episodic_memory=true"):
        entity_config(state_entity_memory_query="second_read", use_episodic_memory=False)
    with pytest.raises(ValueError, match=r"`state_entity_memory_query` must be one of \('none', 'second_read', 'encoder'\)"):
        entity_config(state_entity_memory_query="true")
