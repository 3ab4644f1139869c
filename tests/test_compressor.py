"""Contextual memory compressor: FIFO caches, masks, detachment, recurrence vs input-cache receptive field."""

import pytest
import torch

from lerobot_vpwem.nn.compressor import ContextualMemoryCompressor, fifo_append

DIM, TOKENS, CACHE, LAYERS = 16, 2, 4, 2


def make_compressor(mode="output", seed=0, carry=False, gate_timescale=None, full_first_write=False):
    torch.manual_seed(seed)
    return ContextualMemoryCompressor(
        DIM, LAYERS, TOKENS, CACHE, heads=2, dropout=0.0, cache_mode=mode, carry=carry, gate_timescale=gate_timescale,
        full_first_write=full_first_write,
    ).eval()


def unroll(compressor, frames, timesteps=None):
    """Push frames (B, K, D) one by one on every row; return the memory after each push."""
    batch, n_frames, _ = frames.shape
    timesteps = torch.arange(n_frames).expand(batch, -1) if timesteps is None else timesteps
    state = compressor.empty_state(batch)
    memories = []
    for k in range(n_frames):
        state = compressor.push(state, frames[:, k], timesteps[:, k], torch.ones(batch, dtype=torch.bool))
        memories.append(state.memory)
    return state, memories


def test_fifo_append_evicts_oldest_and_respects_mask():
    cache = torch.arange(2 * 3, dtype=torch.float).view(2, 3, 1)  # (B=2, S=3, 1)
    valid = torch.tensor([[False, True, True], [False, False, True]])
    entry = torch.tensor([[10.0], [20.0]])
    new_cache, new_valid = fifo_append(cache, valid, entry, torch.tensor([True, False]))
    assert new_cache[0, :, 0].tolist() == [1.0, 2.0, 10.0]
    assert new_valid[0].tolist() == [True, True, True]
    assert torch.equal(new_cache[1], cache[1]) and torch.equal(new_valid[1], valid[1])


def test_shapes_and_cache_sizes_stay_constant():
    compressor = make_compressor()
    state, memories = unroll(compressor, torch.randn(3, 3 * CACHE, DIM))
    assert state.memory.shape == (3, TOKENS, DIM)
    assert state.obs_cache.shape == (3, CACHE, DIM)
    assert state.summaries.shape == (LAYERS, 3, CACHE, TOKENS, DIM)
    assert state.obs_valid.all() and state.summary_valid.all()
    assert all(torch.isfinite(m).all() for m in memories)


def test_empty_state_is_finite_and_masked():
    compressor = make_compressor()
    state = compressor.empty_state(2)
    assert not state.obs_valid.any() and not state.summary_valid.any()
    assert torch.isfinite(state.memory).all()
    # An empty cache must not depend on what sits in its (invalid) slots.
    garbage = state.obs_cache + 100.0
    _, memory = compressor.compress(garbage, state.obs_valid, state.summaries, state.summary_valid)
    torch.testing.assert_close(memory, state.memory)


def test_unpushed_rows_keep_their_state():
    compressor = make_compressor()
    state, _ = unroll(compressor, torch.randn(2, 3, DIM))
    new = compressor.push(state, torch.randn(2, DIM), torch.tensor([3, 3]), torch.tensor([True, False]))
    for field in ("obs_cache", "obs_valid", "summary_valid", "memory"):
        assert torch.equal(getattr(new, field)[1], getattr(state, field)[1]), field
    assert torch.equal(new.summaries[:, 1], state.summaries[:, 1])
    assert not torch.equal(new.memory[0], state.memory[0])


def test_pushing_a_subset_of_rows_equals_pushing_them_in_the_whole_state():
    """What inference's per-phase states rely on: select rows, push them, put them back."""
    compressor = make_compressor()
    state, _ = unroll(compressor, torch.randn(5, 3, DIM))
    frames, index = torch.randn(2, DIM), torch.tensor([3, 1])
    sub = compressor.push(state.rows(index), frames, torch.tensor([3, 3]), torch.ones(2, dtype=torch.bool))
    whole = torch.zeros(5, DIM).index_copy(0, index, frames)
    mask = torch.zeros(5, dtype=torch.bool).index_fill(0, index, True)
    expected = compressor.push(state, whole, torch.full((5,), 3), mask)
    merged = state.with_rows(index, sub)
    for name in vars(expected):
        torch.testing.assert_close(getattr(merged, name), getattr(expected, name), msg=name)


def test_cached_tensors_are_detached_and_only_last_pass_has_gradient():
    compressor = make_compressor().train()
    frames = torch.randn(2, 5, DIM, requires_grad=True)
    state, _ = unroll(compressor, frames)
    for field in ("obs_cache", "summaries", "frame_kv", "summary_kv"):
        assert not getattr(state, field).requires_grad, field
    valid = torch.ones(2, 5, dtype=torch.bool)
    memory = compressor(frames.detach(), torch.arange(5).expand(2, -1), valid)  # as the policy encodes them
    memory.sum().backward()
    # Pushed frames enter the caches detached; the compressor's weights learn from the last pass.
    assert frames.grad is None
    assert compressor.queries.grad is not None and compressor.frame_proj.weight.grad is not None


def test_sequence_forward_matches_step_by_step_pushes_with_right_aligned_padding():
    compressor = make_compressor()
    frames = torch.randn(2, 6, DIM)
    valid = torch.tensor([[True] * 6, [False, False, False, True, True, True]])
    timesteps = torch.arange(6).expand(2, -1)
    memory = compressor(frames, timesteps, valid)
    _, full = unroll(compressor, frames[:1])
    _, short = unroll(compressor, frames[1:, 3:], timesteps[1:, 3:])
    torch.testing.assert_close(memory[0], full[-1][0])
    torch.testing.assert_close(memory[1], short[-1][0])
    with pytest.raises(ValueError, match="right-aligned"):
        compressor(frames, timesteps, valid.flip(1))


@pytest.mark.parametrize("bptt", [0, 3, 20])
def test_rows_starting_at_different_slots_get_what_each_row_gets_alone(bptt):
    """The training forward computes each pass on the rows that push only (rows reordered by their first push):
    every row's memory and the gradients to its frames and to the weights are those of the row pushed alone."""
    compressor = make_compressor(carry=True, gate_timescale=6, full_first_write=True)
    torch.nn.init.normal_(compressor.write_gate.weight, std=0.3)
    starts, n_frames = [3, 0, 9, 0, 5, 9], 9  # unordered, ties, and rows without any push
    frames = torch.randn(len(starts), n_frames, DIM, requires_grad=True)
    timesteps = torch.arange(n_frames).expand(len(starts), -1) * 2
    valid = torch.arange(n_frames)[None, :] >= torch.tensor(starts)[:, None]
    memory = compressor(frames, timesteps, valid, bptt_pushes=bptt)
    weights = torch.randn_like(memory)
    (memory * weights).sum().backward()
    batch_grads = {name: param.grad.clone() for name, param in compressor.named_parameters()}
    alone_grads = {name: torch.zeros_like(grad) for name, grad in batch_grads.items()}
    for row, start in enumerate(starts):
        compressor.zero_grad()
        row_frames = frames[row : row + 1, start:].detach().requires_grad_(True)
        alone = compressor(row_frames, timesteps[row : row + 1, start:], valid[row : row + 1, start:], bptt_pushes=bptt)
        torch.testing.assert_close(memory[row], alone[0])
        (alone * weights[row : row + 1]).sum().backward()
        if start < n_frames:
            torch.testing.assert_close(frames.grad[row, start:], row_frames.grad[0])
        assert frames.grad[row, :start].abs().sum() == 0
        for name, param in compressor.named_parameters():
            if param.grad is not None:  # a row without pushes reaches only the empty-state weights
                alone_grads[name] += param.grad
    torch.testing.assert_close(batch_grads, alone_grads)


def test_no_push_rows_get_the_empty_memory():
    compressor = make_compressor()
    valid = torch.tensor([[False, False], [True, True]])
    memory = compressor(torch.randn(2, 2, DIM), torch.zeros(2, 2, dtype=torch.long), valid)
    torch.testing.assert_close(memory[0], compressor.empty_state(1).memory[0])


def test_timestep_embedding_is_float_and_distinguishes_steps():
    compressor = make_compressor()
    zero = torch.zeros(2, DIM)
    stamped = compressor.stamp(zero, torch.tensor([0, 44]))
    cosine = torch.nn.functional.cosine_similarity(stamped[0], stamped[1], dim=0)
    assert cosine < 0.9  # an integer-dtype PE gives ~0.99999 here


@pytest.mark.parametrize("mode,survives", [("output", True), ("input", False)])
def test_receptive_field_recurrence_vs_input_cache(mode, survives):
    """Perturb frame 0 and unroll 3*N*S pushes: only the output-caching recurrence still remembers it."""
    compressor = make_compressor(mode)
    n_pushes = 3 * LAYERS * CACHE
    frames = torch.randn(1, n_pushes, DIM)
    perturbed = frames.clone()
    perturbed[:, 0] += 3.0 * torch.randn(DIM)  # content change (a constant shift would vanish in the LayerNorm)
    _, base = unroll(compressor, frames)
    _, moved = unroll(compressor, perturbed)
    difference = (base[-1] - moved[-1]).abs().max().item()
    assert (difference > 1e-4) is survives, difference
    # Both variants see frame 0 while it is in the caches.
    assert (base[0] - moved[0]).abs().max() > 1e-3


def test_carry_feeds_the_previous_output_to_the_next_pass():
    """With every block's updates switched off, a pass returns its queries: without carry a constant, with carry
    the learned queries plus the previous pass's output, so the first push's frame reaches every later memory."""
    memories = {}
    for carry in (False, True):
        compressor = make_compressor(carry=carry)
        with torch.no_grad():
            for block in compressor.blocks:
                for layer in (block.self_attn.out_proj, block.cross_attn.out_proj, block.ffn_out):
                    layer.weight.zero_()
                    layer.bias.zero_()
            compressor.blocks[0].cross_attn.out_proj.weight.normal_()  # only block 1 reads frames
        frames = torch.randn(2, 3 * CACHE, DIM)
        frames[1, 1:] = frames[0, 1:]  # the rows differ only in the first pushed frame
        _, memories[carry] = unroll(compressor, frames)
    for carry, expected in ((False, False), (True, True)):
        last = memories[carry][-1]
        assert bool((last[0] - last[1]).abs().max() > 1e-4) is expected  # frame 0 left the cache 2*S pushes ago
    with pytest.raises(ValueError, match="cache_mode='output'"):
        make_compressor("input", carry=True)


@pytest.mark.parametrize(
    "options",
    [{"carry": True}, {"gate_timescale": 20}, {"carry": True, "gate_timescale": 20},
     {"gate_timescale": 20, "full_first_write": True}],
)
def test_recurrent_options_forward_matches_step_by_step_pushes(options):
    compressor = make_compressor(**options)
    if compressor.write_gate is not None:  # a trained gate: the keep gate depends on both of its inputs
        torch.nn.init.normal_(compressor.write_gate.weight, std=0.3)
    frames, valid = torch.randn(2, 7, DIM), torch.tensor([[True] * 7, [False] * 3 + [True] * 4])
    timesteps = torch.arange(7).expand(2, -1)
    memory = compressor(frames, timesteps, valid, bptt_pushes=2)
    _, full = unroll(compressor, frames[:1])
    _, short = unroll(compressor, frames[1:, 3:], timesteps[1:, 3:])
    torch.testing.assert_close(memory, torch.cat([full[-1], short[-1]]))


def test_input_cache_receptive_field_is_n_times_s():
    compressor = make_compressor("input")
    n_pushes = LAYERS * CACHE + 2
    frames = torch.randn(1, n_pushes, DIM)
    perturbed = frames.clone()
    perturbed[:, 0] += 3.0 * torch.randn(DIM)  # content change (a constant shift would vanish in the LayerNorm)
    _, base = unroll(compressor, frames)
    _, moved = unroll(compressor, perturbed)
    changed = [bool((a - b).abs().max() > 1e-5) for a, b in zip(base, moved, strict=True)]
    last_influenced = max(i for i, c in enumerate(changed) if c)
    assert last_influenced == LAYERS * CACHE - 1  # frame 0 influences exactly N*S pushes: 0 .. N*S-1


def test_dropout_is_in_the_training_pass_only_whatever_the_module_mode():
    torch.manual_seed(0)
    compressor = ContextualMemoryCompressor(DIM, LAYERS, TOKENS, CACHE, heads=2, dropout=0.5).train()
    frames, timesteps, valid = torch.randn(2, 5, DIM), torch.arange(5).expand(2, -1), torch.ones(2, 5, dtype=torch.bool)
    # push() is the inference pass (and rebuilds the training prefix): no dropout even in train mode.
    torch.testing.assert_close(unroll(compressor, frames)[1][-1], unroll(compressor, frames)[1][-1], rtol=0, atol=0)
    assert not torch.allclose(compressor(frames, timesteps, valid), compressor(frames, timesteps, valid))
    compressor.eval()  # without dropout the training forward is exactly the unrolled inference
    torch.testing.assert_close(compressor(frames, timesteps, valid), unroll(compressor, frames)[1][-1])


def test_write_gate_blends_each_pass_into_the_previous_memory_with_chrono_time_constants():
    """memory = k * previous + (1 - k) * pass output; at initialisation k = sigmoid(b) per feature with time
    constants 1 / (1 - k) in [2, T], so a frame's write outlives the caches: T passes later the gated memory
    still differs where the ungated one has forgotten."""
    timescale = 40
    gated = make_compressor(gate_timescale=timescale)
    keep = torch.sigmoid(gated.write_gate.bias)
    assert ((1 / (1 - keep) >= 2 - 1e-4) & (1 / (1 - keep) <= timescale + 1e-4)).all()
    state = gated.empty_state(2)
    frames = torch.randn(2, DIM)
    pushed = gated.push(state, frames, torch.zeros(2, dtype=torch.long), torch.tensor([True, False]))
    _, output = gated.compress(pushed.obs_cache, pushed.obs_valid, state.summaries, state.summary_valid)
    torch.testing.assert_close(pushed.memory[0], keep * state.memory[0] + (1 - keep) * output[0])
    torch.testing.assert_close(pushed.memory[1], state.memory[1])  # a row that did not push keeps its memory

    differences = {}
    # Input caching forgets a frame exactly N*S pushes after it (test above): whatever is left is the gate's.
    for name, compressor in (("gated", make_compressor("input", gate_timescale=timescale)), ("plain", make_compressor("input"))):
        frames = torch.randn(2, 3 * LAYERS * CACHE, DIM)
        frames[1, 1:] = frames[0, 1:]  # the rows differ only in the first pushed frame
        _, memories = unroll(compressor, frames)
        differences[name] = (memories[-1][0] - memories[-1][1]).abs().max().item()
    assert differences["plain"] < 1e-5 < 1e-3 < differences["gated"], differences


def test_full_first_write_makes_a_rows_first_pass_the_memory_and_blends_every_later_one():
    """The empty memory holds nothing written: with ``full_first_write`` the first pass's output is the memory
    (the cue frame is not diluted by the empty-memory constant), and from the second pass on the gate blends."""
    compressor = make_compressor(gate_timescale=20, full_first_write=True)
    state = compressor.empty_state(2)
    timestep, both = torch.zeros(2, dtype=torch.long), torch.ones(2, dtype=torch.bool)
    first = compressor.push(state, torch.randn(2, DIM), timestep, torch.tensor([True, False]))
    _, output = compressor.compress(first.obs_cache, first.obs_valid, state.summaries, state.summary_valid)
    torch.testing.assert_close(first.memory[0], output[0])
    torch.testing.assert_close(first.memory[1], state.memory[1])  # a row that did not push keeps the empty memory
    second = compressor.push(first, torch.randn(2, DIM), timestep + 1, both)
    _, output = compressor.compress(second.obs_cache, second.obs_valid, first.summaries, first.summary_valid)
    keep = torch.sigmoid(compressor.write_gate.bias)
    torch.testing.assert_close(second.memory[0], keep * first.memory[0] + (1 - keep) * output[0])  # a second pass
    torch.testing.assert_close(second.memory[1], output[1])  # row 1's first pass
    with pytest.raises(ValueError, match="gate_timescale"):
        ContextualMemoryCompressor(DIM, LAYERS, TOKENS, CACHE, heads=2, dropout=0.0, full_first_write=True)


def test_bptt_pushes_change_the_gradient_not_the_memory():
    """Keeping the graph of the last K replayed pushes gives the same memory, but the loss now reaches the
    weights through those passes too (truncated back-propagation through the recurrence)."""
    compressor = make_compressor()
    frames, timesteps, valid = torch.randn(2, 6, DIM), torch.arange(6).expand(2, -1), torch.ones(2, 6, dtype=torch.bool)
    gradients = []
    for bptt in (0, 3):
        compressor.zero_grad()
        memory = compressor(frames, timesteps, valid, bptt_pushes=bptt)
        memory.square().sum().backward()
        gradients.append((memory.detach(), compressor.frame_proj.weight.grad.clone()))
    torch.testing.assert_close(gradients[0][0], gradients[1][0])
    assert not torch.allclose(gradients[0][1], gradients[1][1])
    with pytest.raises(ValueError, match="compressor_bptt_pushes"):
        from helpers import tiny_config

        tiny_config(compressor_bptt_pushes=-1)


def test_frames_with_a_gradient_keep_it_in_the_last_pass_cache_only():
    """Frames that require grad (the encoder learning through the memory) give the same memory, and the loss
    reaches every frame still in the observation cache (S = 4 of 6 pushes here), none that were evicted."""
    compressor = make_compressor()
    frames, timesteps = torch.randn(2, 6, DIM), torch.arange(6).expand(2, -1)
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[1, :3] = False  # row 1 pushed 3 frames: all still cached
    plain = compressor(frames, timesteps, valid)
    trained = frames.clone().requires_grad_(True)
    memory = compressor(trained, timesteps, valid)
    torch.testing.assert_close(memory, plain)
    memory.square().sum().backward()
    reached = trained.grad.abs().sum(dim=-1) > 0  # (B, K)
    assert reached.tolist() == [[False, False, True, True, True, True], [False, False, False, True, True, True]]


def test_cached_projections_are_the_caches_projected_by_the_weights_that_pushed_them():
    compressor = make_compressor(carry=True)
    state, _ = unroll(compressor, torch.randn(2, CACHE + 3, DIM))
    fresh = compressor.reproject(state)
    torch.testing.assert_close(state.frame_kv, fresh.frame_kv)
    torch.testing.assert_close(state.summary_kv, fresh.summary_kv)


def test_bptt_through_cached_projections_gives_the_gradient_of_projecting_every_entry_in_every_pass():
    """The training forward projects each cached entry once; the reference below re-projects every cache at
    every pass (as a pass over raw caches does), the prefix without gradient. Same memory, same gradients to
    the weights and frames."""
    from dataclasses import replace

    compressor = make_compressor(carry=True, gate_timescale=20, full_first_write=True)
    torch.nn.init.normal_(compressor.write_gate.weight, std=0.3)
    frames, timesteps = torch.randn(2, 2 * CACHE, DIM), torch.arange(2 * CACHE).expand(2, -1)
    valid = torch.ones(2, 2 * CACHE, dtype=torch.bool)
    valid[1, :3] = False
    bptt = 3  # pushes 0-3 are the prefix, 4-6 back-propagated, 7 the last pass
    gradients = []
    for reference in (False, True):
        compressor.zero_grad()
        trained = frames.clone().requires_grad_(True)
        if reference:
            state = compressor.empty_state(2)
            for k in range(frames.shape[1]):
                with torch.set_grad_enabled(k >= frames.shape[1] - 1 - bptt):  # the prefix: as forward replays it
                    stamped = compressor.stamp(trained[:, k], timesteps[:, k])
                    obs_cache, obs_valid = fifo_append(state.obs_cache, state.obs_valid, stamped, valid[:, k])
                    cached, memory = compressor.compress(
                        obs_cache, obs_valid, state.summaries, state.summary_valid, state.memory
                    )
                    summaries, summary_valid = fifo_append(
                        state.summaries, state.summary_valid, cached, valid[:, k], slot_dim=2
                    )
                    memory = torch.where(valid[:, k, None, None], memory, state.memory)
                    state = replace(state, obs_cache=obs_cache, obs_valid=obs_valid, summaries=summaries,
                                    summary_valid=summary_valid, memory=memory)
            memory = state.memory
        else:
            memory = compressor(trained, timesteps, valid, bptt_pushes=bptt)
        memory.square().sum().backward()
        gradients.append((memory.detach(), trained.grad, {n: p.grad for n, p in compressor.named_parameters()}))
    (memory, frame_grad, weight_grads), (expected, expected_frame_grad, expected_weight_grads) = gradients
    torch.testing.assert_close(memory, expected)
    torch.testing.assert_close(frame_grad, expected_frame_grad)
    for name, grad in expected_weight_grads.items():
        torch.testing.assert_close(weight_grads[name], grad, msg=name)


def test_bptt_pushes_carry_the_frames_gradient_through_the_recurrence():
    """With BPTT over the last K passes, a frame pushed in one of them reaches the loss through the summaries
    even after it left the observation cache (8 pushes, S = 4, K = 6: frames 1-3 only through the recurrence);
    the prefix frame does not, and the memory is unchanged."""
    compressor = make_compressor()
    frames, timesteps, valid = torch.randn(2, 8, DIM), torch.arange(8).expand(2, -1), torch.ones(2, 8, dtype=torch.bool)
    trained = frames.clone().requires_grad_(True)
    memory = compressor(trained, timesteps, valid, bptt_pushes=6)
    torch.testing.assert_close(memory, compressor(frames, timesteps, valid))
    memory.square().sum().backward()
    reached = trained.grad.abs().sum(dim=-1) > 0  # (B, K)
    assert reached.tolist() == [[False] + [True] * 7] * 2


def test_the_recall_loss_reads_only_pushed_frames_and_is_zero_without_a_push():
    from lerobot_vpwem.nn.recall import MemoryRecallHead

    torch.manual_seed(0)
    head = MemoryRecallHead(dim=8, n_tokens=2)
    memory = torch.randn(3, 2, 8, requires_grad=True)
    frames = torch.randn(3, 4, 8)
    valid = torch.tensor([[False, False, True, True], [False, False, False, False], [True, True, True, True]])
    frames[0, :2] = float("nan")  # a slot that was not pushed must never be a row's target
    frames[1] = 0.0  # a row with no push: its (zero) slots are drawn, and its error is 0
    timesteps = torch.arange(4).expand(3, -1) * 5
    error = head.loss(memory, frames, timesteps, valid)
    assert error.shape == (3,) and torch.isfinite(error).all()
    assert error[1] == 0 and (error[[0, 2]] > 0).all()
    error.sum().backward()
    assert memory.grad[[0, 2]].abs().sum() > 0  # the loss reaches the memory it reads


def test_the_residual_recall_target_is_what_a_time_only_prior_misses():
    from lerobot_vpwem.nn.recall import MemoryRecallHead

    torch.manual_seed(0)
    head = MemoryRecallHead(dim=8, n_tokens=2, residual=True)
    memory = torch.randn(6, 2, 8, requires_grad=True)
    frames, valid = torch.randn(6, 3, 8), torch.ones(6, 3, dtype=torch.bool)
    error = head.loss(memory, frames, torch.arange(3).expand(6, -1), valid)
    error.sum().backward()
    assert head.prior[0].weight.grad.abs().sum() > 0  # the prior is fitted to the frames
    assert memory.grad.abs().sum() > 0  # and the memory is asked for the rest
