"""Contextual memory compressor: folds frames that leave the working window into M episodic-memory tokens.

Each *push* of a frame embedding o_tau does, for every batch row selected by ``mask``:
1. append f_tau = LN(o_tau) + PE(tau) (detached) to the observation cache (FIFO, S entries);
2. run the N blocks: block n self-attends over [its summary cache, current queries], cross-attends over the
   observation cache, then an FFN (pre-LN residuals); the first block's queries are learned;
3. append each block's output ("output" mode, a true recurrence) or input ("input" mode, the reference
   code's finite receptive field of N*S pushes) to that block's summary cache (FIFO, S entries, detached);
4. the episodic memory is an output projection of the last block's output.

With ``carry`` the first block's queries are the learned queries plus the previous pass's last-block output
(layer-normalised; the newest entry of the last block's summary cache): the memory tokens become a recurrent
state carried through the blocks' residual stream, so what a pass wrote stays unless a later pass overwrites
it. Without it, a frame that has left the observation cache survives only through self-attention over the
summary caches, which must re-select it at every pass.

With a write gate (``gate_timescale``) the episodic memory is a gated running state rather than the last pass's
output: memory_tau = k * memory_{tau-1} + (1 - k) * out_tau, with a per-feature keep gate k computed from both
and initialised to keep features over 2..T passes (:func:`chrono_gate`). What a pass wrote then decays slowly
instead of having to be re-selected, and the denoiser can discover an old frame's content in the memory
before the compressor has learned to keep it. With ``full_first_write`` a row's first pass writes its output
in full instead of blending it into the empty-memory constant (nothing was written before it), so the first
frame pushed (where a cue usually is) starts as the whole memory rather than the 1 - k share of it.

Every cached entry is projected once, when it is cached, to the attention keys and values each block reads it
with (``CompressorState.frame_kv`` / ``summary_kv``): a pass projects only what is new to it (the pushed frame,
its queries and the entries it caches), not the S frames and S*M summaries it attends over, which made the
per-push cost grow with the caches. A training forward re-projects the caches with graph before the passes
that learn, so the weights receive exactly the gradient of projecting every entry in every pass.

Cached tensors are detached: history reaches the present only through cached embeddings, not through
back-propagation in time, unless training asks for truncated back-propagation through the last K replayed
pushes (``forward(..., bptt_pushes=K)``), which is the only way a loss at the go step can teach earlier passes
what to keep. Frames given to ``forward`` with a gradient (the encoder learning through the memory) keep it in
the last pass's observation cache and in the K replayed pushes. Rows that are not pushed keep their caches and
memory unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn
from torch.profiler import record_function


@dataclass(frozen=True)
class CompressorState:
    """Per-row compressor caches. Cache slots are ordered oldest -> newest; invalid slots are masked.

    ``frame_kv`` and ``summary_kv`` are what each block's attention reads the cached entries as, projected by the
    weights that pushed them: a state belongs to the compressor (and weights) that built it."""

    obs_cache: Tensor  # (B, S, D) time-stamped frame embeddings
    obs_valid: Tensor  # (B, S) bool
    summaries: Tensor  # (N, B, S, M, D) per-block summary caches
    summary_valid: Tensor  # (B, S) bool; all blocks are pushed together, so one mask serves them all
    memory: Tensor  # (B, M, D) episodic memory after the latest push
    frame_kv: Tensor  # (N, B, S, 2D) block n's cross-attention keys | values of each cached frame
    summary_kv: Tensor  # (N, B, S, M, 2D) block n's self-attention keys | values of its summary cache

    # the batch axis of each field (the per-block tensors lead with the block axis)
    _ROW_DIMS = {
        "obs_cache": 0, "obs_valid": 0, "summaries": 1, "summary_valid": 0, "memory": 0, "frame_kv": 1, "summary_kv": 1
    }

    def rows(self, index: Tensor) -> CompressorState:
        """The state of rows ``index`` (K,) only."""
        fields = self._ROW_DIMS.items()
        return CompressorState(**{name: getattr(self, name).index_select(dim, index) for name, dim in fields})

    def head(self, n_rows: int) -> CompressorState:
        """The state of the first ``n_rows`` rows (views, no copy)."""
        return CompressorState(**{name: getattr(self, name).narrow(dim, 0, n_rows) for name, dim in self._ROW_DIMS.items()})

    def concat(self, other: CompressorState) -> CompressorState:
        """This state's rows followed by ``other``'s."""
        fields = self._ROW_DIMS.items()
        return CompressorState(**{name: torch.cat([getattr(self, name), getattr(other, name)], dim) for name, dim in fields})

    def with_rows(self, index: Tensor, rows: CompressorState) -> CompressorState:
        """This state with rows ``index`` (K,) replaced by ``rows`` (a state of K rows)."""
        fields = self._ROW_DIMS.items()
        return CompressorState(
            **{name: getattr(self, name).index_copy(dim, index, getattr(rows, name)) for name, dim in fields}
        )


def fifo_append(
    cache: Tensor, valid: Tensor, entry: Tensor, mask: Tensor | None, slot_dim: int = 1
) -> tuple[Tensor, Tensor]:
    """Append ``entry`` as the newest slot of ``cache`` for rows in ``mask``, evicting the oldest slot.

    cache: (..., B, S, ...) with the slot axis at ``slot_dim``; valid: (B, S); entry: cache without the slot
    axis; mask: (B,) bool, or None for every row. Returns the new (cache, valid); rows outside ``mask`` are
    unchanged.
    """
    shifted = torch.cat([cache.narrow(slot_dim, 1, cache.shape[slot_dim] - 1), entry.unsqueeze(slot_dim)], slot_dim)
    new_valid = torch.cat([valid[:, 1:], torch.ones_like(valid[:, :1])], dim=1)
    if mask is None:
        return shifted, new_valid
    row_dim = slot_dim - 1
    row_mask = mask.view((1,) * row_dim + (-1,) + (1,) * (cache.dim() - row_dim - 1))
    return torch.where(row_mask, shifted, cache), torch.where(mask[:, None], new_valid, valid)


def project_kv(attn: nn.MultiheadAttention, keys: Tensor) -> Tensor:
    """``attn``'s key and value projections of ``keys`` (..., D), concatenated: (..., 2D)."""
    dim = attn.embed_dim
    return F.linear(keys, attn.in_proj_weight[dim:], attn.in_proj_bias[dim:])


def attend(attn: nn.MultiheadAttention, query: Tensor, kv: Tensor, valid: Tensor, dropout: bool) -> Tensor:
    """``attn(query, keys, keys)`` for keys already projected (``kv = project_kv(attn, keys)``), with its
    attention dropout switched by ``dropout``, not by the module's train / eval mode. query (B, Q, D),
    kv (B, K, 2D), valid (B, K) True = attend. Returns (B, Q, D)."""
    dim, heads = attn.embed_dim, attn.num_heads
    q = F.linear(query, attn.in_proj_weight[:dim], attn.in_proj_bias[:dim]).unflatten(-1, (heads, -1)).transpose(1, 2)
    k, v = (part.unflatten(-1, (heads, -1)).transpose(1, 2) for part in kv.chunk(2, dim=-1))  # (B, H, K, D/H)
    out = F.scaled_dot_product_attention(
        q, k, v, attn_mask=valid[:, None, None, :], dropout_p=attn.dropout if dropout else 0.0
    )  # (B, H, Q, D/H)
    return attn.out_proj(out.transpose(1, 2).flatten(2))


class CompressorBlock(nn.Module):
    """Pre-LN block: self-attention over (summary cache + queries), cross-attention over frames, FFN."""

    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        self.dropout = dropout
        self.self_norm = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_norm = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn_in = nn.Linear(dim, 4 * dim)
        self.ffn_out = nn.Linear(4 * dim, dim)

    def summary_kv(self, summaries: Tensor) -> Tensor:
        """Self-attention keys | values of summary-cache entries (..., D) -> (..., 2D)."""
        return project_kv(self.self_attn, self.self_norm(summaries))

    def frame_kv(self, frames: Tensor) -> Tensor:
        """Cross-attention keys | values of projected frames (..., D) -> (..., 2D)."""
        return project_kv(self.cross_attn, frames)

    def forward(
        self,
        queries: Tensor,
        summary_kv: Tensor,
        summary_valid: Tensor,
        frame_kv: Tensor,
        frames_valid: Tensor,
        dropout: bool,
    ) -> Tensor:
        """queries (B, M, D); summary_kv (B, S, M, 2D) this block's projected summary cache; summary_valid (B, S);
        frame_kv (B, S, 2D) its projected observation cache; frames_valid (B, S); ``dropout`` on for a training
        pass only. Returns the output (B, M, D)."""
        batch, _, n_tokens, _ = summary_kv.shape
        normed = self.self_norm(queries)
        kv = torch.cat([summary_kv.flatten(1, 2), project_kv(self.self_attn, normed)], dim=1)  # (B, S*M + M, 2D)
        kv_valid = torch.cat(
            [summary_valid.repeat_interleave(n_tokens, dim=1), summary_valid.new_ones(batch, n_tokens)], dim=1
        )
        x = queries + attend(self.self_attn, normed, kv, kv_valid, dropout)

        # A row whose observation cache is still empty gets no cross-attention update. One slot is unmasked
        # for it so that softmax stays finite (an all-masked row would give NaN forward *and* backward).
        has_frames = frames_valid.any(dim=1)  # (B,)
        safe_valid = frames_valid.clone()
        safe_valid[:, -1] |= ~has_frames
        cross = attend(self.cross_attn, self.cross_norm(x), frame_kv, safe_valid, dropout)
        x = x + cross * has_frames[:, None, None].to(cross.dtype)
        hidden = F.dropout(F.gelu(self.ffn_in(self.ffn_norm(x))), self.dropout, dropout)  # (B, M, 4D)
        return x + F.dropout(self.ffn_out(hidden), self.dropout, dropout)


class ContextualMemoryCompressor(nn.Module):
    def __init__(
        self,
        dim: int,
        n_layers: int,
        n_tokens: int,
        cache_size: int,
        heads: int,
        dropout: float,
        cache_mode: str = "output",
        carry: bool = False,
        gate_timescale: int | None = None,
        full_first_write: bool = False,
    ):
        super().__init__()
        if cache_mode not in ("output", "input"):
            raise ValueError(f"cache_mode must be 'output' or 'input', got {cache_mode!r}.")
        if carry and cache_mode != "output":
            raise ValueError("carry reads the previous pass's output from the summary cache: use cache_mode='output'.")
        if full_first_write and gate_timescale is None:
            raise ValueError("full_first_write changes how the write gate treats a row's first pass: set gate_timescale.")
        self.dim, self.n_tokens, self.cache_size, self.cache_mode = dim, n_tokens, cache_size, cache_mode
        self.queries = nn.Parameter(torch.randn(n_tokens, dim) * dim**-0.5)
        self.time_embedding = DiffusionSinusoidalPosEmb(dim)
        self.frame_proj = nn.Linear(dim, dim)
        self.frame_norm = nn.LayerNorm(dim)
        self.blocks = nn.ModuleList([CompressorBlock(dim, heads, dropout) for _ in range(n_layers)])
        self.out_norm = nn.LayerNorm(dim)
        self.out_proj = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))
        self.carry_norm = nn.LayerNorm(dim) if carry else None
        self.write_gate = None if gate_timescale is None else chrono_gate(dim, gate_timescale)
        self.full_first_write = full_first_write

    # --- state handling -------------------------------------------------------------------------------
    def empty_state(self, batch_size: int) -> CompressorState:
        """Caches with no entry; the memory is the compressor's output over empty caches (a learned constant,
        computed once and shared by the rows)."""
        ref, n_blocks = self.queries, len(self.blocks)
        obs_cache = ref.new_zeros(batch_size, self.cache_size, self.dim)
        obs_valid = torch.zeros(batch_size, self.cache_size, dtype=torch.bool, device=ref.device)
        summaries = ref.new_zeros(n_blocks, batch_size, self.cache_size, self.n_tokens, self.dim)
        summary_valid = obs_valid.clone()
        frame_kv = ref.new_zeros(n_blocks, batch_size, self.cache_size, 2 * self.dim)  # all masked
        summary_kv = ref.new_zeros(n_blocks, batch_size, self.cache_size, self.n_tokens, 2 * self.dim)
        _, memory = self._pass(frame_kv[:, :1], obs_valid[:1], summaries[:, :1], summary_kv[:, :1], summary_valid[:1])
        memory = memory.expand(batch_size, -1, -1)
        return CompressorState(obs_cache, obs_valid, summaries, summary_valid, memory, frame_kv, summary_kv)

    def frame_kv(self, stamped: Tensor) -> Tensor:
        """Every block's cross-attention keys | values of stamped frames (B, ..., D) -> (N, B, ..., 2D)."""
        frames = self.frame_norm(self.frame_proj(stamped))
        return torch.stack([block.frame_kv(frames) for block in self.blocks])

    def summary_kv(self, summaries: Tensor) -> Tensor:
        """Each block's self-attention keys | values of its summary entries (N, B, ..., M, D) -> (N, B, ..., M, 2D)."""
        return torch.stack([block.summary_kv(entries) for block, entries in zip(self.blocks, summaries, strict=True)])

    def reproject(self, state: CompressorState) -> CompressorState:
        """``state`` with its keys and values projected afresh from its caches (with graph, when grad is on)."""
        return replace(state, frame_kv=self.frame_kv(state.obs_cache), summary_kv=self.summary_kv(state.summaries))

    def stamp(self, frames: Tensor, timesteps: Tensor) -> Tensor:
        """f_tau = LN(o_tau) + PE(tau), with a float sinusoidal PE (an integer-dtype PE collapses to 2 live dims).

        The parameter-free LayerNorm puts the frame on the PE's scale: nothing fixes the encoder's output scale
        (it may be frozen, or trained through the working memory only), and a PE that dwarfs it would bury the content.
        """
        content = F.layer_norm(frames, frames.shape[-1:])
        return content + self.time_embedding(timesteps.float()).to(frames.dtype)

    def push(
        self, state: CompressorState, frames: Tensor, timesteps: Tensor, mask: Tensor | None, keep_graph: bool = False
    ) -> CompressorState:
        """Push one frame per row. frames (B, D) working-memory embeddings leaving the window; timesteps (B,)
        their episode frame index; mask (B,) bool selects the rows that push (None: every row). ``keep_graph`` (training only)
        caches the blocks' outputs and the pushed frame without detaching them, so a later loss reaches this
        pass's weights and, when ``frames`` require grad, the encoder that produced them. The pass reads the
        older entries through the state's projections (no graph to the weights unless :meth:`reproject` gave
        them one)."""
        stamped = self.stamp(frames, timesteps)
        return self._push_stamped(state, stamped, self.frame_kv(stamped), mask, keep_graph)

    def _push_stamped(
        self, state: CompressorState, stamped: Tensor, stamped_kv: Tensor, mask: Tensor | None, keep_graph: bool
    ) -> CompressorState:
        """:meth:`push` of frames already stamped (B, D) and projected to every block's keys | values (N, B, 2D)."""
        stamped = stamped if keep_graph else stamped.detach()
        obs_cache, obs_valid = fifo_append(state.obs_cache, state.obs_valid, stamped, mask)
        frame_kv, _ = fifo_append(state.frame_kv, state.obs_valid, stamped_kv, mask, slot_dim=2)
        cached, memory = self._pass(
            frame_kv, obs_valid, state.summaries, state.summary_kv, state.summary_valid, state.memory
        )
        cached_kv = self.summary_kv(cached)  # (N, B, M, 2D)
        if not keep_graph:
            frame_kv, cached, cached_kv = frame_kv.detach(), cached.detach(), cached_kv.detach()
        summaries, summary_valid = fifo_append(state.summaries, state.summary_valid, cached, mask, slot_dim=2)
        summary_kv, _ = fifo_append(state.summary_kv, state.summary_valid, cached_kv, mask, slot_dim=2)
        if mask is not None:
            memory = torch.where(mask[:, None, None], memory, state.memory)
        return CompressorState(obs_cache, obs_valid, summaries, summary_valid, memory, frame_kv, summary_kv)

    def forward(self, frames: Tensor, timesteps: Tensor, valid: Tensor, bptt_pushes: int = 0) -> Tensor:
        """Episodic memory after pushing a sequence of frames (training path).

        frames (B, K, D), timesteps (B, K), valid (B, K) right-aligned (a row's pushes occupy its last slots).
        Only the last pass keeps a gradient (and, in train mode, dropout): earlier passes just fill the
        (detached) caches, exactly as :meth:`push` does at inference; with ``bptt_pushes = K`` the last K of
        them keep their graph too (same values, gradient through the recurrence at K times the cost).
        Returns (B, M, D).
        """
        batch, n_frames = valid.shape
        if n_frames == 0:
            return self.empty_state(batch).memory
        if bool((valid[:, :-1] & ~valid[:, 1:]).any()):
            raise ValueError("Memory frames must be right-aligned: a valid slot cannot precede an invalid one.")
        # The prefix only rebuilds what inference would have cached, so it runs as inference does: without
        # gradient and without dropout. Only the last pass is a training pass.
        first = int(valid.any(dim=0).long().argmax()) if bool(valid.any()) else n_frames
        split = max(first, n_frames - 1 - bptt_pushes)  # pushes [first, split) without graph, [split, n-1) with
        state = self._replay(frames, timesteps, valid, first, split)
        with record_function("vpwem.compressor_last_pass"):
            if frames.requires_grad:  # the same cache, rebuilt with graph: the loss reaches every cached frame
                obs_cache, obs_valid = self.observation_cache(frames[:, first:], timesteps[:, first:], valid[:, first:])
            else:
                stamped = self.stamp(frames[:, -1], timesteps[:, -1]).detach()
                obs_cache, obs_valid = fifo_append(state.obs_cache, state.obs_valid, stamped, valid[:, -1])
            # Rows with no push at all have empty caches here, so this pass yields their empty-memory output too.
            _, memory = self.compress(
                obs_cache, obs_valid, state.summaries, state.summary_valid, state.memory, dropout=self.training
            )
        return memory

    def _replay(self, frames: Tensor, timesteps: Tensor, valid: Tensor, first: int, split: int) -> CompressorState:
        """The state before the last pass of right-aligned rows (frames (B, K, D), timesteps and valid (B, K)):
        the pushes of slots [first, split) without graph, as inference runs them, then those of [split, K - 1)
        with graph (the BPTT pushes). Returns the state in the rows' own order.

        Each pass is computed on the rows that push only. A row's pushes are its last slots, so with the rows
        ordered by their first push the rows that push at a slot are a leading block that only grows, a row
        joining it with the empty state: no pass is spent on a row before its first push (on whole episodes
        about half of the passes a masked replay would run) and no row needs masking. The pushed frames are
        stamped and projected in one batch beforehand, the prefix's without graph."""
        batch, n_frames = valid.shape
        starts = torch.where(valid.any(dim=1), valid.long().argmax(dim=1), n_frames)  # (B,) a row's first push
        order = torch.argsort(starts, stable=True)
        joined = torch.searchsorted(starts[order], torch.arange(n_frames - 1, device=starts.device), right=True).tolist()
        frames, timesteps = frames[order], timesteps[order]
        with torch.no_grad():
            empty = self.empty_state(batch)
            prefix = self.stamp(frames[:, first:split], timesteps[:, first:split])  # (B, split - first, D)
            prefix_kv = self.frame_kv(prefix)  # (N, B, split - first, 2D)
        learning = self.stamp(frames[:, split:-1], timesteps[:, split:-1])  # (B, K - 1 - split, D), with graph
        # slot k of the rows' pushes is index k - first of these
        stamped, stamped_kv = torch.cat([prefix, learning], dim=1), torch.cat([prefix_kv, self.frame_kv(learning)], dim=2)
        state, active = empty.head(0), 0

        def push(k: int, keep_graph: bool) -> None:
            nonlocal state, active
            if joined[k] > active:
                state, active = state.concat(empty.head(joined[k] - active)), joined[k]
            index = k - first
            state = self._push_stamped(state, stamped[:active, index], stamped_kv[:, :active, index], None, keep_graph)

        with torch.no_grad(), record_function("vpwem.compressor_prefix"):
            for k in range(first, split):  # leading slots that no row uses change nothing: skip
                push(k, keep_graph=False)
        with record_function("vpwem.compressor_bptt_pushes"):
            if split < n_frames - 1:  # the passes that learn read the prefix's entries through their projections
                state = self.reproject(state)
            for k in range(split, n_frames - 1):
                push(k, keep_graph=True)
        return state.concat(empty.head(batch - active)).rows(torch.argsort(order))

    def first_slot_with_gradient(self, n_frames: int, bptt_pushes: int) -> int:
        """Of ``n_frames`` right-aligned frames given to :meth:`forward`, the first slot whose frame can receive a
        gradient: the last pass's observation cache holds the last ``cache_size``, and the BPTT passes push the
        ``bptt_pushes`` before the last one."""
        return max(0, n_frames - max(self.cache_size, bptt_pushes + 1))

    def observation_cache(self, frames: Tensor, timesteps: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """The observation cache after pushing ``frames`` (B, K, D) in order, without detaching them (the
        values ``push`` caches). Returns (B, S, D) and its validity (B, S)."""
        cache = frames.new_zeros(frames.shape[0], self.cache_size, self.dim)
        cache_valid = torch.zeros(frames.shape[0], self.cache_size, dtype=torch.bool, device=frames.device)
        for k in range(max(0, frames.shape[1] - self.cache_size), frames.shape[1]):  # older ones are evicted
            cache, cache_valid = fifo_append(cache, cache_valid, self.stamp(frames[:, k], timesteps[:, k]), valid[:, k])
        return cache, cache_valid

    # --- one pass through the blocks ---------------------------------------------------------------------
    def compress(
        self,
        obs_cache: Tensor,
        obs_valid: Tensor,
        summaries: Tensor,
        summary_valid: Tensor,
        previous: Tensor | None = None,
        dropout: bool = False,
    ) -> tuple[Tensor, Tensor]:
        """One pass through the blocks over raw caches (projected here: the training forward's last pass, whose
        loss reaches every cached entry's projection); ``dropout`` only in a training pass; ``previous``
        (B, M, D) is the memory before this pass (None for the empty state), which the write gate blends in.
        Returns (entries to cache per block (N, B, M, D), memory (B, M, D))."""
        return self._pass(
            self.frame_kv(obs_cache), obs_valid, summaries, self.summary_kv(summaries), summary_valid, previous, dropout
        )

    def _pass(
        self,
        frame_kv: Tensor,
        obs_valid: Tensor,
        summaries: Tensor,
        summary_kv: Tensor,
        summary_valid: Tensor,
        previous: Tensor | None = None,
        dropout: bool = False,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`compress` over projected caches: frame_kv (N, B, S, 2D), summary_kv (N, B, S, M, 2D); the raw
        ``summaries`` (N, B, S, M, D) only give the carried previous output."""
        batch = obs_valid.shape[0]
        x = self.queries.unsqueeze(0).expand(batch, -1, -1)  # (B, M, D)
        if self.carry_norm is not None:  # the last block's output in the latest pass; nothing before the first push
            x = x + self.carry_norm(summaries[-1, :, -1]) * summary_valid[:, -1, None, None].to(x.dtype)
        cached = []
        for block, block_summary_kv, block_frame_kv in zip(self.blocks, summary_kv, frame_kv, strict=True):
            out = block(x, block_summary_kv, summary_valid, block_frame_kv, obs_valid, dropout)
            cached.append(out if self.cache_mode == "output" else x)
            x = out
        memory = self.out_proj(self.out_norm(x))
        if self.write_gate is not None and previous is not None:
            keep = torch.sigmoid(self.write_gate(torch.cat([previous, memory], dim=-1)))  # (B, M, D) in (0, 1)
            if self.full_first_write:  # no summary cached yet: this is the row's first pass, nothing to keep
                keep = keep * summary_valid.any(dim=1)[:, None, None].to(keep.dtype)
            memory = keep * previous + (1 - keep) * memory
        return torch.stack(cached), memory


def chrono_gate(dim: int, timescale: int) -> nn.Linear:
    """The write gate's projection [previous memory, new memory] (2D) -> per-feature keep logits (D).

    Chrono initialisation (Tallec & Ollivier, 2018): zero weights and biases log(U(1, T - 1)), so at
    initialisation feature j keeps a fraction sigmoid(b_j) of the memory at every pass, i.e. forgets with a
    time constant of 1 + e^b_j passes, spread over [2, T]: what an early pass wrote is still a sizeable part of
    the memory T passes later, before any gradient has taught the gate to keep it.
    """
    gate = nn.Linear(2 * dim, dim)
    nn.init.zeros_(gate.weight)
    with torch.no_grad():
        gate.bias.copy_(torch.empty(dim).uniform_(1, max(timescale - 1, 1) + 1e-6).log())
    return gate

