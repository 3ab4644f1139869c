"""Low-dimensional state read as a set of entity records (one per object) that the rest of the state queries.

A flat MLP over the concatenated state must learn a separate circuit for every pairing of a selector (a cue
colour, a goal id) with the entity it picks, from the layouts the demos happen to show. Every entity here goes
through the same MLP (plus a learned slot embedding, which tells them apart), so what the reader learns about one
entity holds for all. Measured on MIKASA RememberColor9 with the cue visible (docs/results/state_encoder_probe.md):
regressing "cued cube minus gripper" from one frame, it generalises to held-out layouts (0.006 of the target
variance against the flat MLP's 0.28); as the state path of the diffusion policy (12,000 steps, one seed) it
scored 0.18 against the flat MLP's 0.34, so it is off by default.

Where the slot embedding goes: into the attention keys and values (``slot_in_values``, as first built and
measured above), or into the keys only, so that what is read is the record alone. With the slot in the
values, the attended vector is mostly the (unit-scale, random) slot embedding of whichever objects are read, so
the loss's gradient on the attention weights, (value_i - mean value) . dL/d(attended), says little about which
object's *record* the action needs; the trained attention settled on fixed slots whatever the cue.

Key dropout (``key_dropout``, DropKey: Li et al., CVPR 2023) hides each object from each head with that probability
in training, before the softmax. A head whose softmax has settled on one object passes almost no gradient to
the others (d weight_j / d logit_j = w_j (1 - w_j)), so a selector that reads the wrong object for some cue never
learns otherwise; with that object hidden, the weight spreads over the rest and the loss can pull the right
one up, and heads that share the objects are rewarded over heads that split them. QK-norm (``qk_norm``, see
``ObjectAttention``) bounds the logits instead. Measured on MIKASA RememberColor9 with the memory in the query
(docs/results/mikasa_rc5_rc9.md): key dropout 0.14 on the seed whose heads were stuck (0.62 without), QK-norm
0.96 / 0.80 / 0.30 on three seeds (0.62 / 0.94 / 0.92 without); both are off by default.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_vpwem.nn.mlp import mish_mlp


def key_dropout_mask(batch: int, heads: int, n_keys: int, p: float, device: torch.device) -> Tensor | None:
    """A boolean mask (batch, heads, n_keys): True hides that key from that head of that row, each with probability
    p; a row that would hide every key hides none. None when p = 0."""
    if p == 0:
        return None
    hidden = torch.rand(batch, heads, n_keys, device=device) < p
    return hidden & ~hidden.all(-1, keepdim=True)


class ObjectAttention(nn.MultiheadAttention):
    """One query per row over that row's objects, ``nn.MultiheadAttention``'s parameters and arithmetic, plus
    key dropout in training and, with ``qk_norm``, a LayerNorm on each head's query and keys (QK-norm, as in
    Dehghani et al., 2023): the logits are then bounded by the norms' gains instead of growing with the query and
    key scales, so a head cannot drive its softmax to one object far enough to stop learning."""

    def __init__(self, dim: int, heads: int, key_dropout: float = 0.0, qk_norm: bool = False):
        super().__init__(dim, heads, batch_first=True)
        self.key_dropout = key_dropout
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else None
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else None

    def forward(self, query: Tensor, keys: Tensor, values: Tensor) -> tuple[Tensor, Tensor]:
        """query (N, D), keys / values (N, E, D). Returns the attended vector (N, D) and each head's weights
        (N, heads, E)."""
        w_q, w_k, w_v = self.in_proj_weight.chunk(3)
        b_q, b_k, b_v = self.in_proj_bias.chunk(3)
        heads = (self.num_heads, self.head_dim)
        q = nn.functional.linear(query, w_q, b_q).unflatten(-1, heads)  # (N, H, d)
        k = nn.functional.linear(keys, w_k, b_k).unflatten(-1, heads)  # (N, E, H, d)
        v = nn.functional.linear(values, w_v, b_v).unflatten(-1, heads)  # (N, E, H, d)
        if self.q_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)
        logits = torch.einsum("nhd,nehd->nhe", q, k) / self.head_dim**0.5  # (N, H, E)
        hidden = key_dropout_mask(*logits.shape, self.key_dropout if self.training else 0.0, logits.device)
        if hidden is not None:
            logits = logits.masked_fill(hidden, float("-inf"))
        weights = logits.softmax(-1)
        attended = torch.einsum("nhe,nehd->nhd", weights, v).flatten(1)  # (N, D)
        return self.out_proj(attended), weights


class EntityStateEncoder(nn.Module):
    """``environment_state``'s first ``n_entities * entity_size`` features are ``n_entities`` records of
    ``entity_size`` features each; the context (the robot state and any trailing environment features) queries
    them with multi-head cross-attention. Output: [context embedding, attended entities], (N, 2 * dim)."""

    def __init__(
        self,
        robot_dim: int,
        env_dim: int,
        n_entities: int,
        entity_size: int,
        dim: int,
        heads: int,
        slot_in_values: bool = True,
        key_dropout: float = 0.0,
        qk_norm: bool = False,
    ):
        super().__init__()
        self.slot_in_values = slot_in_values
        self.entities_dim = n_entities * entity_size
        if self.entities_dim > env_dim:
            raise ValueError(
                f"`state_entities` x `state_entity_size` = {n_entities} x {entity_size} = {self.entities_dim} "
                f"features, but `observation.environment_state` has {env_dim}: set them to the dataset's layout."
            )
        self.n_entities, self.entity_size = n_entities, entity_size
        self.entity = mish_mlp(entity_size, dim)
        self.slot = nn.Parameter(torch.randn(n_entities, dim))  # unit scale: slots must be told apart at init
        context_dim = robot_dim + env_dim - self.entities_dim
        self.context = mish_mlp(context_dim, dim) if context_dim else None
        self.query = nn.Parameter(torch.zeros(dim))  # the whole query when there is no context
        self.attend = ObjectAttention(dim, heads, key_dropout, qk_norm)
        self.feature_dim = 2 * dim

    def forward(self, robot_state: Tensor | None, env_state: Tensor, query_bias: Tensor | None = None) -> Tensor:
        """robot_state (N, robot_dim) or None, env_state (N, env_dim); query_bias (N, dim), added to the query (what
        the episodic memory says, ``state_entity_memory_query="encoder"``). Returns (N, 2 * dim)."""
        query, attended, _ = self._read(robot_state, env_state, query_bias)
        return torch.cat([query, attended], dim=-1)

    def attention_weights(
        self, robot_state: Tensor | None, env_state: Tensor, query_bias: Tensor | None = None
    ) -> Tensor:
        """How much each head reads each entity: (N, heads, E), rows sum to 1 (what the read-outs are judged by)."""
        return self._read(robot_state, env_state, query_bias)[2]

    def objects(self, env_state: Tensor) -> tuple[Tensor, Tensor]:
        """The attention's keys and values over the objects of env_state (N, env_dim): (N, E, dim) each."""
        records = env_state[:, : self.entities_dim].unflatten(1, (self.n_entities, self.entity_size))  # (N, E, k)
        content = self.entity(records)  # (N, E, dim)
        keys = content + self.slot
        return keys, keys if self.slot_in_values else content

    def _read(self, robot_state: Tensor | None, env_state: Tensor, query_bias: Tensor | None) -> tuple:
        """(query (N, dim), attended (N, dim), per-head weights (N, heads, E))."""
        keys, values = self.objects(env_state)
        context_inputs = [x for x in (robot_state, env_state[:, self.entities_dim :]) if x is not None]
        query = self.query.expand(len(env_state), -1)  # (N, dim)
        if self.context is not None:
            query = query + self.context(torch.cat(context_inputs, dim=-1))
        if query_bias is not None:
            query = query + query_bias
        attended, weights = self.attend(query, keys, values)
        return query, attended, weights


class MemoryQueriedObjectRead(nn.Module):
    """The newest frame's objects read once more, by a query that the episodic memory writes
    (``state_entity_memory_query="second_read"``).

    The entity encoder's query is built from the frame it encodes; on a memory task the selector (the cue
    colour) is no longer in that frame, so the encoder cannot pick the object, and the memory, which holds the
    selector, only meets the objects' blend at the denoiser. Here the query is a projection of the memory
    tokens plus one of the frame's embedding, over the same object keys and values as the encoder's (its
    record MLP and slots, so what either read learns about the records serves both). The result is added to
    the newest working-memory token. Frames pushed into the memory are encoded without it, so the recurrence
    and the embedding store are unchanged. On MIKASA RememberColor9 (one seed) its attention stayed uniform
    while the encoder's own cue-less heads settled on fixed cubes: ``"encoder"`` puts the memory into that
    query instead."""

    def __init__(self, dim: int, n_memory_tokens: int, heads: int, key_dropout: float = 0.0, qk_norm: bool = False):
        super().__init__()
        self.from_memory = nn.Linear(n_memory_tokens * dim, dim)
        self.from_frame = nn.Linear(dim, dim)
        self.attend = ObjectAttention(dim, heads, key_dropout, qk_norm)
        self.out = nn.Linear(dim, dim)

    def forward(self, objects: EntityStateEncoder, env_state: Tensor, frame: Tensor, memory: Tensor) -> Tensor:
        """env_state (B, env_dim) and embedding frame (B, D) of the newest frame, memory (B, M, D). Returns the
        newest working-memory token's residual (B, D)."""
        return self._read(objects, env_state, frame, memory)[0]

    def attention_weights(self, objects: EntityStateEncoder, env_state: Tensor, frame: Tensor, memory: Tensor) -> Tensor:
        """(B, heads, E) how much each head reads each object, rows sum to 1."""
        return self._read(objects, env_state, frame, memory)[1]

    def _read(self, objects, env_state, frame, memory) -> tuple[Tensor, Tensor]:
        keys, values = objects.objects(env_state)  # (B, E, D) each
        query = self.from_memory(memory.flatten(1)) + self.from_frame(frame)  # (B, D)
        attended, weights = self.attend(query, keys, values)  # (B, D), (B, heads, E)
        return self.out(attended), weights
