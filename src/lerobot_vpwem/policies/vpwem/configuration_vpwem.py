"""Configuration of DP-VPWEM: a transformer diffusion policy with working and episodic memory.

``MemoryPolicyConfig`` holds what every VPWEM-family policy shares (time structure, encoder, compressor,
diffusion, EMA, optimiser); ``VpwemConfig`` adds the transformer denoiser, ``MailVpwemConfig`` (in
``policies/mail_vpwem``) the Mamba one, so each policy type takes only the fields it reads. Defaults follow
Table I of Lei et al. (RA-L 2026) for "DP-VPWEM" unless a comment says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

SUMMARY_CACHE_MODES = ("output", "input")
MEMORY_FRAME_CHOICES = ("random", "first")
HISTORY_SAMPLINGS = ("strided", "dense")
LONG_EPISODE_MODES = ("warn", "reset", "error")
RECALL_TARGETS = ("frame", "residual")
MEMORY_NORMS = ("none", "batch")
GATE_FIRST_WRITES = ("blend", "full")
MEMORY_FUSIONS = ("none", "mlp")
NOISE_SCHEDULERS = ("DDPM", "DDIM")
ENTITY_SLOT_MODES = ("keys", "keys_values")
ENTITY_MEMORY_QUERY_MODES = ("none", "second_read", "encoder")
# History that stock `lerobot-train` fetches per end-to-end sample when `max_history_frames` is None: it builds
# the dataset's delta windows before the policy sees the dataset, so it cannot know the longest episode.
DELTA_WINDOW_HISTORY = 128


@dataclass(frozen=True)
class MemoryRecipe:
    """What the memory options left unset (None) mean for a policy type: the ones the seed sweep showed to make
    memory use reliable for it (docs/memory_sweep.md). Every field off is the paper's behaviour (``PAPER_RECIPE``).
    Without episodic memory they all resolve off, so ``use_episodic_memory=false`` stays the plain DP."""

    encoder_grad: bool = False  # `memory_encoder_grad`
    gate: bool = False  # `memory_gate`
    bptt_pushes: int = 0  # `compressor_bptt_pushes`
    fusion: str = "none"  # `memory_fusion`
    reconstruction_weight: float = 0.0  # `observation_reconstruction_weight` (where the dataset has low-dim inputs)


PAPER_RECIPE = MemoryRecipe()


@dataclass
class MemoryPolicyConfig(PreTrainedConfig):
    """Hyperparameters every VPWEM-family policy shares (not a policy type itself).

    Time structure of one decision at env step t (L = ``n_obs_steps``):
    - working memory: embeddings of frames t-L+1 .. t (first-frame padding at the episode start);
    - episodic memory: ``n_memory_tokens`` embeddings summarising the frames that have left the window
      (<= t-L), one frame per segment of ``subsample_ratio`` frames counted from the episode start;
    - the denoiser predicts ``L - 1`` past actions plus ``chunk_size`` future ones; the first
      ``n_action_steps`` future actions are executed.
    """

    # What the memory options left unset mean for this policy type: on only where the seed sweep showed that
    # they help (docs/memory_sweep.md); the paper's behaviour (off) otherwise.
    memory_recipe: ClassVar[MemoryRecipe] = PAPER_RECIPE

    # --- Time structure -------------------------------------------------------------------------
    n_obs_steps: int = 2  # L: working-memory window
    chunk_size: int = 8  # H: future actions predicted per decision
    n_action_steps: int = 8  # actions executed per decision (<= chunk_size)
    # Longest history (in frames, current frame included) a training sample carries; older frames are cut.
    # None: whole episodes. With the embedding store (two-stage training) and with `lerobot-vpwem-train` that
    # is the dataset's longest episode; stock `lerobot-train` fetches end-to-end histories through LeRobot's
    # delta windows before the policy sees the dataset, so there None means DELTA_WINDOW_HISTORY frames, and the
    # policy warns when that cuts the dataset's episodes.
    max_history_frames: int | None = None
    # How a training sample gets its memory frames from the dataset (see `history.py`):
    # "strided": fetch only every `subsample_ratio`-th frame before the window (t-L, t-L-r, ...): one frame
    #   per segment at a per-sample phase, `subsample_ratio` times cheaper to load than "dense";
    # "dense": fetch every frame and pick one per segment with `memory_frame_choice`.
    history_sampling: str = "strided"
    # What the policy knows about its training data (set from the dataset at training time, saved with the
    # checkpoint): its frame rate (training samples locate themselves in their episode from
    # `timestamp * dataset_fps`; the push schedule is in frames; inference warns once when a paced control
    # loop runs at another rate) and its longest episode.
    dataset_fps: float | None = None
    longest_training_episode: int | None = None
    # What inference does when an episode runs past the longest training episode without a reset() (episode
    # time stamps beyond it were never trained on; lerobot-rollout's sentry / highlight / base strategies
    # never reset): "warn" once, "reset" the memory and go on as from a new episode, or "error".
    on_long_episode: str = "warn"

    # --- Two-stage training (frozen encoder + embedding store) -------------------------------------
    # Stage 2: path to a stage-1 checkpoint (`.../pretrained_model`, e.g. a `use_episodic_memory=false` run).
    # Its EMA encoder is loaded and frozen (eval mode: centre crop, no gradient) and its observation
    # normalisation is reused; the stage-2 checkpoint carries the encoder, so evaluation needs only it.
    frozen_encoder_path: str | None = None
    # With a frozen encoder, encode every dataset frame once into an on-disk embedding store and gather
    # training histories from it by the frames' global `index` (no camera frame decoded per sample).
    # False: encode the delta-window histories on the fly (same loss, for checks and tiny datasets).
    use_embedding_store: bool = True
    # Where stores live (one folder per dataset x encoder); None: $VPWEM_CACHE or ~/.cache/lerobot-vpwem/embeddings.
    embedding_store_dir: str | None = None

    # --- Observation encoder ---------------------------------------------------------------------
    dim_model: int = 256  # D: one embedding per frame, shared by all modules
    # Field names mirror LeRobot's DiffusionConfig so its `DiffusionRgbEncoder` is reused as is.
    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = True
    spatial_softmax_num_keypoints: int = 32
    resize_shape: tuple[int, int] | None = None
    crop_ratio: float = 0.9  # crop_shape = ratio * image size unless crop_shape is given
    crop_shape: tuple[int, int] | None = None
    crop_is_random: bool = True
    # Read `observation.environment_state` as a set of objects: its first `state_entities` x `state_entity_size`
    # features are one record per object (e.g. position + visibility), each encoded by one shared MLP plus a
    # learned slot embedding and queried, with `state_entity_heads`-head cross-attention, by the rest of the state
    # (robot state, trailing environment features). 0 = one MLP over the concatenated state (LeRobot's DP). With
    # a selector that picks one of several objects (a cue colour among nine cubes) the shared record encoder
    # generalises to new layouts where the flat MLP does not (offline regression), but as the diffusion policy's
    # state path it scored lower on MIKASA RememberColor9 with the cue visible (0.18 vs 0.34; nn/entity_state.py).
    state_entities: int = 0
    state_entity_size: int = 0
    state_entity_heads: int = 4
    # Where the slot embedding goes: the attention keys and values ("keys_values", as first built and measured at
    # 0.18 above; the attention settled on fixed slots), or the keys only ("keys": the values are the records'
    # encodings, so the loss's gradient on which object to read comes from the records, not the slots).
    state_entity_slots: str = "keys_values"
    # Let the episodic memory choose which of the newest frame's objects is read: on a memory task the selector
    # has left the frame, so the encoder's own query cannot pick the object. "none"; "second_read": a second
    # attention over the objects, queried by the memory, added to the newest working token
    # (nn/entity_state.py's MemoryQueriedObjectRead); "encoder": a projection of the memory joins the entity
    # encoder's own query when it encodes the newest frame (frames pushed into the memory are encoded without).
    # Needs `state_entities` and the episodic memory.
    state_entity_memory_query: str = "none"
    # Hide each object from each attention head with this probability in training (DropKey, before the softmax;
    # every read of the objects). A head whose softmax has settled on the wrong object for some cue gets no
    # gradient towards the right one (nn/entity_state.py); hiding what it reads lets the loss move it. 0 = off.
    state_entity_key_dropout: float = 0.0
    # LayerNorm on each entity-attention head's query and keys (QK-norm): bounds the logits, so no head's softmax
    # settles on one object so hard that the loss stops moving it (nn/entity_state.py's ObjectAttention).
    state_entity_qk_norm: bool = False

    # --- Contextual memory compressor -------------------------------------------------------------
    use_episodic_memory: bool = True  # False: the plain transformer DP with the same denoiser
    compressor_layers: int = 2  # N
    n_memory_tokens: int = 2  # M
    cache_size: int = 8  # S: FIFO size of the observation cache and of every summary cache
    compressor_heads: int = 8
    compressor_dropout: float = 0.1
    # "output": each block caches its output (a true recurrence: a frame can influence the memory forever).
    # "input": each block caches its input queries, as the reference code does (receptive field N*S pushes).
    summary_cache_mode: str = "output"
    # Carry the memory tokens from pass to pass: each pass's first block starts from the learned queries plus
    # the previous pass's output (False = the paper: from the learned queries alone, so a frame that has left
    # the observation cache lives on only through attention over the summary caches). Needs "output" caching.
    memory_carry: bool = False
    # Make the episodic memory a gated running state: each pass blends its output into the previous memory
    # through a learned per-feature keep gate, initialised to keep features for 2 .. max_memory_frames passes
    # (chrono initialisation), so a frame's content stays in the memory long after it left the caches
    # (False = the paper: the memory is the last pass's output). None: the policy type's `memory_recipe`.
    memory_gate: bool | None = None
    # How the gate treats a row's first pass: write it in "full" (nothing was written before it), so the first
    # pushed frame starts as the whole memory, or "blend" it into the learned empty-memory constant like every
    # later pass (a (1 - keep) share of it; the gate as first built). Only read with `memory_gate`.
    memory_gate_first_write: str = "full"
    subsample_ratio: int = 5  # one memory frame per segment of this many frames (paper: 5 MIKASA / 20 others)
    # With dense histories, which frame of a segment is pushed in training: "random" (the paper's robustness
    # trick) or "first" (exactly what inference pushes). Inference always pushes the segment's first frame.
    memory_frame_choice: str = "random"
    memory_dropout: float = 0.3  # whole-set zeroing of the episodic memory per training sample
    # Classifier-free guidance on the episodic memory (inference only; 1 = off, the paper). Memory dropout
    # trains the denoiser with and without the memory, so every denoising step can extrapolate from the
    # memory-less prediction through the memory-conditioned one: prediction = without + w * (with - without).
    # w > 1 pushes harder toward what the memory decides (which cube, which peg). On MIKASA `stock` w = 3 lowered
    # success (docs/memory_sweep.md), so it is off. A second denoiser pass per step; needs a checkpoint
    # trained with `memory_dropout` > 0.
    memory_guidance_scale: float = 1.0
    # Learning rate of the compressor relative to `optimizer_lr` (its own AdamW parameter group).
    compressor_lr_scale: float = 1.0
    # Truncated back-propagation through the last K compressor passes a training sample replays (0 = the
    # paper: only the last pass learns, so nothing teaches earlier passes to keep what matters later).
    # None: the policy type's `memory_recipe`.
    compressor_bptt_pushes: int | None = None
    # Weight of an auxiliary recall loss (0 = the paper: none): from the episodic memory and the time stamp of
    # one frame the sample pushed (drawn at random), a small head must reconstruct that frame's embedding, so
    # the memory is trained to keep every pushed frame, not only what the current action needs.
    memory_recall_weight: float = 0.0
    # What the recall head reconstructs: "frame" (the frame's embedding) or "residual" (what a time-only
    # prior misses, at unit scale: the part of the frame that differs between episodes; see nn/recall.py).
    memory_recall_target: str = "frame"
    # How the episodic memory is normalised before the denoiser reads it. "batch" (default): BatchNorm of every
    # memory token's features over the batch (running statistics at inference), so the part of the memory that
    # differs between episodes reaches the denoiser at unit scale however small it starts next to the memory's
    # shared constant part (docs/memory_sweep.md: memory use on 9-10 of 10 training seeds against 1 of 6).
    # "none": as the compressor outputs it (the paper).
    memory_norm: str = "batch"
    # Train the observation encoder through the episodic memory too. False = the paper: memory frames are
    # encoded without gradient, so nothing teaches the encoder to keep a feature that matters only later, e.g.
    # a cue colour that no action during the cue depends on. True: the last compressor pass back-propagates into
    # every frame in its observation cache, and with `compressor_bptt_pushes` = K into the frames of the K
    # replayed pushes too (a cue that has left the cache); costs an encoder backward pass per such frame.
    # None (auto, the default): the policy type's `memory_recipe`, off when the encoder is frozen
    # (`frozen_encoder_path`) or there is no episodic memory.
    memory_encoder_grad: bool | None = None
    # Weight of an auxiliary loss (0 = the paper: none) that gives back, with one linear layer, each encoded
    # frame's low-dimensional inputs (the normalised `observation.state` / `observation.environment_state`) from
    # its embedding: the window frames, and the memory frames encoded with gradient (`memory_encoder_grad`).
    # Without it nothing stops training from embedding a cue between two other cues on a line, where the denoiser
    # reads it as their blend (nn/reconstruction.py). Needs low-dim inputs and a trained encoder. None: the
    # policy type's `memory_recipe` where the dataset has low-dim inputs and the encoder trains, else 0.
    observation_reconstruction_weight: float | None = None

    # --- Denoiser input ---------------------------------------------------------------------------
    denoiser_dropout: float = 0.1  # dropout of the denoiser's input token embeddings (any denoiser)
    # Pre-LN transformer-encoder layers over the condition tokens [episodic memory, working memory] before any
    # denoiser reads them (Chi's `n_cond_layers`; 0 = the paper: each token enters on its own). With them a
    # working-memory token can be rewritten by the memory (e.g. "which of the visible cubes is the cued one")
    # instead of the denoiser's cross-attention having to combine two separate tokens. Causal in time: memory
    # tokens see only the memory, working frame j sees the memory and frames <= j.
    condition_layers: int = 0
    condition_heads: int = 4
    # How the episodic memory reaches the working-memory tokens. "none": only through the denoiser's attention
    # (the paper). "mlp": every working-memory token also gets a residual MLP of [itself, all M memory tokens],
    # so a feature that needs both at once ("the position of the cube of the remembered colour") is one MLP
    # away, as it is when the cue is part of the observation, instead of a composition across attention layers.
    # None: the policy type's `memory_recipe`.
    memory_fusion: str | None = None
    # Also add a linear projection of each action token's own frame's condition token (the working-memory frame
    # at its time step, the newest one for future actions; after `memory_fusion` / `condition_layers`) to that
    # action token's input. False = the paper: the denoiser reads the condition by attention only, where the
    # frames compete with the diffusion-step token and the encoder learns through that softmax alone. Any denoiser.
    frame_conditioned_actions: bool = False

    # --- Past-token prediction (DP-PTP, Torne et al.) ----------------------------------------------
    # Every predicted sequence starts with the L-1 past actions a_{t-L+1}..a_{t-1}, and they are in the loss
    # (PTP); with a long window and no episodic memory this is the DP-PTP baseline.
    # Test-time self-verification: draw this many chunks per decision and execute the one whose predicted past
    # actions best match the actions select_action actually returned (1 = off; needs n_obs_steps >= 2).
    ptp_num_samples: int = 1

    # --- Diffusion --------------------------------------------------------------------------------
    noise_scheduler_type: str = "DDPM"
    num_train_timesteps: int = 50
    num_inference_steps: int | None = None  # None: as many as training steps (DDIM can use fewer)
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    do_mask_loss_for_padding: bool = True  # ignore action tokens past the episode end

    # --- EMA --------------------------------------------------------------------------------------
    use_ema: bool = True
    ema_decay: float = 0.999
    # Decay warm-up min(ema_decay, (1 + n) / (10 + n)) so short runs are not dominated by the random init.
    ema_warmup: bool = True

    # --- Optimiser presets ------------------------------------------------------------------------
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-2
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # LeRobot's base default is True, which makes every local run fail without --policy.repo_id.
    push_to_hub: bool = False

    def __post_init__(self):
        super().__post_init__()
        self._resolve_memory_recipe()
        _require(self.n_obs_steps >= 1, f"`n_obs_steps` must be >= 1, got {self.n_obs_steps}.")
        _require(
            1 <= self.n_action_steps <= self.chunk_size,
            f"`n_action_steps` ({self.n_action_steps}) must be in [1, chunk_size={self.chunk_size}].",
        )
        _require(
            self.max_history_frames is None or self.max_history_frames >= self.n_obs_steps,
            f"`max_history_frames` ({self.max_history_frames}) must be >= n_obs_steps ({self.n_obs_steps}).",
        )
        _require(self.subsample_ratio >= 1, f"`subsample_ratio` must be >= 1, got {self.subsample_ratio}.")
        _require(self.cache_size >= 1, f"`cache_size` must be >= 1, got {self.cache_size}.")
        _require(self.ptp_num_samples >= 1, f"`ptp_num_samples` must be >= 1, got {self.ptp_num_samples}.")
        _require(
            self.ptp_num_samples == 1 or self.n_obs_steps >= 2,
            "`ptp_num_samples` > 1 scores samples by their past actions, which needs `n_obs_steps` >= 2.",
        )
        _require(self.compressor_layers >= 1, "`compressor_layers` must be >= 1.")
        _require(self.n_memory_tokens >= 1, "`n_memory_tokens` must be >= 1.")
        _require(self.state_entities >= 0, f"`state_entities` must be >= 0, got {self.state_entities}.")
        _require(
            (self.state_entities > 0) == (self.state_entity_size > 0),
            f"`state_entities` ({self.state_entities}) and `state_entity_size` ({self.state_entity_size}) go together: "
            "set both (objects x features per object) or neither.",
        )
        if self.state_entities:
            _require_divides("state_entity_heads", self.state_entity_heads, self.dim_model)
        _choice("state_entity_slots", self.state_entity_slots, ENTITY_SLOT_MODES)
        _require(
            0 <= self.state_entity_key_dropout < 1,
            f"`state_entity_key_dropout` is a probability in [0, 1), got {self.state_entity_key_dropout}.",
        )
        _require(
            (self.state_entity_key_dropout == 0 and not self.state_entity_qk_norm) or self.state_entities > 0,
            "`state_entity_key_dropout` / `state_entity_qk_norm` act on the entity attention over the objects of "
            "`observation.environment_state`: set `state_entities` / `state_entity_size`, or leave them off.",
        )
        _choice("state_entity_memory_query", self.state_entity_memory_query, ENTITY_MEMORY_QUERY_MODES)
        _require(
            self.state_entity_memory_query == "none" or (self.state_entities > 0 and self.use_episodic_memory),
            "`state_entity_memory_query` lets the episodic memory read the objects of `observation.environment_state`: "
            "it needs `state_entities` / `state_entity_size` set and `use_episodic_memory=true`.",
        )
        _require(self.condition_layers >= 0, f"`condition_layers` must be >= 0, got {self.condition_layers}.")
        if self.condition_layers > 0:
            _require_divides("condition_heads", self.condition_heads, self.dim_model)
        _choice("summary_cache_mode", self.summary_cache_mode, SUMMARY_CACHE_MODES)
        _require(
            not self.memory_carry or self.summary_cache_mode == "output",
            "`memory_carry` reads the previous pass's output from the summary caches: set "
            "`summary_cache_mode='output'` or `memory_carry=false`.",
        )
        _choice("memory_frame_choice", self.memory_frame_choice, MEMORY_FRAME_CHOICES)
        _choice("history_sampling", self.history_sampling, HISTORY_SAMPLINGS)
        _choice("on_long_episode", self.on_long_episode, LONG_EPISODE_MODES)
        _choice("memory_recall_target", self.memory_recall_target, RECALL_TARGETS)
        _choice("memory_norm", self.memory_norm, MEMORY_NORMS)
        _choice("memory_gate_first_write", self.memory_gate_first_write, GATE_FIRST_WRITES)
        _choice("memory_fusion", self.memory_fusion, MEMORY_FUSIONS)
        _require(
            not (self.memory_encoder_grad and self.frozen_encoder_path is not None),
            "`memory_encoder_grad=true` trains the encoder through the memory, but `frozen_encoder_path` freezes it: "
            "drop one of them (`memory_encoder_grad` left unset is off with a frozen encoder).",
        )
        _require(
            self.memory_fusion == "none" or self.use_episodic_memory,
            f"`memory_fusion={self.memory_fusion!r}` mixes the episodic memory into the working memory; "
            "set `memory_fusion='none'` when `use_episodic_memory=false`.",
        )
        memory_only = {
            "memory_gate": self.memory_gate,
            "memory_carry": self.memory_carry,
            "compressor_bptt_pushes": self.compressor_bptt_pushes > 0,
            "memory_recall_weight": self.memory_recall_weight > 0,
            "memory_guidance_scale": self.memory_guidance_scale != 1.0,
        }
        enabled = [name for name, on in memory_only.items() if on]
        _require(
            self.use_episodic_memory or not enabled,
            f"{', '.join(f'`{name}`' for name in enabled)} only act on the episodic memory, which "
            "`use_episodic_memory=false` turns off: drop them or set `use_episodic_memory=true`.",
        )
        _choice("noise_scheduler_type", self.noise_scheduler_type, NOISE_SCHEDULERS)
        _choice("prediction_type", self.prediction_type, ("epsilon", "sample"))
        _require(0.0 <= self.memory_dropout < 1.0, f"`memory_dropout` must be in [0, 1), got {self.memory_dropout}.")
        _require(self.memory_guidance_scale >= 0, f"`memory_guidance_scale` must be >= 0, got {self.memory_guidance_scale}.")
        _require(
            self.memory_guidance_scale == 1.0 or self.memory_dropout > 0,
            "`memory_guidance_scale` != 1 extrapolates from the memory-less prediction, which only training with "
            "`memory_dropout` > 0 teaches: use a checkpoint trained with memory dropout, or keep the scale at 1.",
        )
        _require(self.compressor_lr_scale > 0, f"`compressor_lr_scale` must be > 0, got {self.compressor_lr_scale}.")
        _require(self.compressor_bptt_pushes >= 0, f"`compressor_bptt_pushes` must be >= 0, got {self.compressor_bptt_pushes}.")
        _require(self.memory_recall_weight >= 0, f"`memory_recall_weight` must be >= 0, got {self.memory_recall_weight}.")
        _require(
            (self.observation_reconstruction_weight or 0) >= 0,
            f"`observation_reconstruction_weight` must be >= 0, got {self.observation_reconstruction_weight}.",
        )
        _require(
            not self.observation_reconstruction_weight or self.frozen_encoder_path is None,
            "`observation_reconstruction_weight` trains the encoder, but `frozen_encoder_path` freezes it: set "
            "`observation_reconstruction_weight=0` for stage 2 (give it to stage 1).",
        )
        _require(0.0 <= self.ema_decay < 1.0, f"`ema_decay` must be in [0, 1), got {self.ema_decay}.")
        _require_divides("compressor_heads", self.compressor_heads, self.dim_model)
        _require(
            self.vision_backbone.startswith("resnet"),
            f"`vision_backbone` must be a torchvision ResNet, got {self.vision_backbone!r}.",
        )
        _require(0.0 < self.crop_ratio <= 1.0, f"`crop_ratio` must be in (0, 1], got {self.crop_ratio}.")

    def _resolve_memory_recipe(self) -> None:
        """Give the options that shape the model and left unset their policy type's recipe values, so a saved
        config records the architecture that was trained, whatever a later version's recipe is. Without episodic
        memory they resolve off; the reconstruction weight waits for the features (``validate_features``) unless
        the encoder is frozen or there is no memory. (`memory_encoder_grad` changes the training only and
        resolves where it is read, ``trains_encoder_through_memory``.)"""
        recipe = self.memory_recipe if self.use_episodic_memory else PAPER_RECIPE
        if self.memory_gate is None:
            self.memory_gate = recipe.gate
        if self.compressor_bptt_pushes is None:
            self.compressor_bptt_pushes = recipe.bptt_pushes
        if self.memory_fusion is None:
            self.memory_fusion = recipe.fusion
        if self.observation_reconstruction_weight is None and (
            not self.use_episodic_memory or self.frozen_encoder_path is not None
        ):
            self.observation_reconstruction_weight = 0.0

    # --- Derived sizes ----------------------------------------------------------------------------
    @property
    def n_action_tokens(self) -> int:
        """Past actions a_{t-L+1}..a_{t-1} plus the predicted chunk a_t..a_{t+H-1}."""
        return self.n_obs_steps - 1 + self.chunk_size

    @property
    def trains_encoder_through_memory(self) -> bool:
        """``memory_encoder_grad`` resolved: whether the loss reaches the encoder through the memory frames."""
        if self.memory_encoder_grad is not None:
            return self.memory_encoder_grad
        return self.memory_recipe.encoder_grad and self.use_episodic_memory and self.frozen_encoder_path is None

    @property
    def uses_embedding_store(self) -> bool:
        """Training histories come from the frozen encoder's embedding store, not from delta windows."""
        return self.frozen_encoder_path is not None and self.use_embedding_store

    @property
    def delta_window_history(self) -> int:
        """History frames a delta-window training sample fetches (the cap, or DELTA_WINDOW_HISTORY)."""
        return self.max_history_frames if self.max_history_frames is not None else DELTA_WINDOW_HISTORY

    @property
    def max_memory_frames(self) -> int:
        """Memory slots of one delta-window training sample: the frames it can push into the compressor."""
        return self.memory_slots(self.delta_window_history)

    def memory_slots(self, history_frames: int) -> int:
        """Memory slots a sample with ``history_frames`` frames of history (current frame included) needs."""
        if not self.use_episodic_memory:
            return 0
        span = history_frames - self.n_obs_steps  # out-of-window frames a sample can see
        if self.history_sampling == "strided":
            return (span - 1) // self.subsample_ratio + 1 if span > 0 else 0
        # A span cut mid-segment touches at most ceil(span / ratio) + 1 segments.
        return math.ceil(span / self.subsample_ratio) + 1

    # --- LeRobot contract -------------------------------------------------------------------------
    @property
    def observation_delta_indices(self) -> list[int] | None:
        """Working window (1-L .. 0) plus the memory candidates; the same offsets for every obs key.

        The memory-off baseline only needs the window. VPWEM needs the (capped) history because the frames
        it pushes depend on where the sample sits in its episode.
        """
        window = list(range(1 - self.n_obs_steps, 1))
        if self.uses_embedding_store:
            return None  # the store holds every frame's embedding; the batch keeps the current frame for a check
        if not self.use_episodic_memory:
            return window
        if self.history_sampling == "dense":
            return list(range(-(self.delta_window_history - 1), 1))
        strided = [-self.n_obs_steps - j * self.subsample_ratio for j in range(self.max_memory_frames)]
        return sorted(strided) + window

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.n_action_tokens))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        if self.action_feature is None:
            raise ValueError("VPWEM needs an `action` output feature; the dataset has none.")
        low_dim = [ft for ft in (self.robot_state_feature, self.env_state_feature) if ft is not None]
        if not low_dim and not self.image_features:
            raise ValueError(
                "VPWEM needs at least one input among `observation.state`, `observation.environment_state` "
                "and `observation.image(s).*`; the dataset's input features are "
                f"{sorted(self.input_features)}."
            )
        if self.state_entities and self.env_state_feature is None:
            raise ValueError(
                f"`state_entities={self.state_entities}` splits `observation.environment_state` into object records, "
                f"and this dataset has none (its inputs: {sorted(self.input_features)}): set `--policy.state_entities=0 "
                "--policy.state_entity_size=0` (and leave `state_entity_memory_query`, `state_entity_key_dropout` and "
                "`state_entity_qk_norm` at their defaults)."
            )
        if self.observation_reconstruction_weight is None:
            self.observation_reconstruction_weight = self.memory_recipe.reconstruction_weight if low_dim else 0.0
        if self.observation_reconstruction_weight > 0 and not low_dim:
            raise ValueError(
                "`observation_reconstruction_weight` reconstructs `observation.state` / "
                "`observation.environment_state`, and this dataset has neither (its inputs: "
                f"{sorted(self.input_features)}): set `--policy.observation_reconstruction_weight=0`."
            )
        for key, ft in self.input_features.items():
            if ft.type is FeatureType.VISUAL and len(ft.shape) != 3:
                raise ValueError(f"Image feature `{key}` must be (C, H, W), got shape {ft.shape}.")
        if self.image_features:
            shapes = {key: tuple(ft.shape) for key, ft in self.image_features.items()}
            if len({shape[0] for shape in shapes.values()}) > 1:
                raise ValueError(f"All cameras must have the same number of channels: {shapes}.")
            if self.resize_shape is None and len(set(shapes.values())) > 1:
                raise ValueError(
                    f"Cameras of different shapes {shapes}: set `--policy.resize_shape=[H,W]` (every camera is "
                    "resized to it before the crop), or resize them in the dataset."
                )
            channels, height, width = next(iter(shapes.values()))
            if self.resize_shape is not None:
                height, width = self.resize_shape
            if self.crop_shape is None and self.crop_ratio < 1.0:
                self.crop_shape = (int(height * self.crop_ratio), int(width * self.crop_ratio))
            if self.crop_shape is not None and (self.crop_shape[0] > height or self.crop_shape[1] > width):
                raise ValueError(f"`crop_shape` {self.crop_shape} does not fit the {height}x{width} images.")


@PreTrainedConfig.register_subclass("vpwem")
@dataclass
class VpwemConfig(MemoryPolicyConfig):
    """DP-VPWEM: the shared memory-policy fields plus Chi's causal transformer decoder as the denoiser."""

    # CueRecall (docs/memory_sweep.md), 3000 steps: at delay 100 the write gate (first write in full), BPTT through
    # the last 20 pushes, memory fusion and observation reconstruction on top of batch-norm and the encoder
    # gradient reach >= 0.90 on 9 of 10 training seeds (gate + BPTT without the last two: 0 of 4; no run without
    # the gate above 0.32); at delay 38 on 10 of 10 (batch-norm + encoder gradient alone: 8 of 10).
    memory_recipe: ClassVar[MemoryRecipe] = MemoryRecipe(
        encoder_grad=True, gate=True, bptt_pushes=20, fusion="mlp", reconstruction_weight=1.0
    )

    denoiser_layers: int = 8
    denoiser_heads: int = 4
    denoiser_attn_dropout: float = 0.3

    def __post_init__(self):
        super().__post_init__()
        _require(self.denoiser_layers >= 1, f"`denoiser_layers` must be >= 1, got {self.denoiser_layers}.")
        _require_divides("denoiser_heads", self.denoiser_heads, self.dim_model)


def _require_divides(name: str, heads: int, dim_model: int) -> None:
    _require(dim_model % heads == 0, f"`dim_model` ({dim_model}) must be divisible by `{name}` ({heads}).")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    _require(value in allowed, f"`{name}` must be one of {allowed}, got {value!r}.")
