"""DP-VPWEM policy: diffusion action chunks conditioned on working memory and a compressed episodic memory.

Training (``forward``) gets each sample's history either from LeRobot's delta windows (end to end) or, with a
frozen stage-1 encoder, from the embedding store by the frames' global ``index`` (two-stage); either way it
picks the memory frames the compressor would have been pushed by then (``history.py``) and runs the
recurrence with gradient only through its last pass. Inference (``select_action``) keeps the same caches
per batch row and pushes the same frames at the same episode indices, one frame at a time.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn
from torch.profiler import record_function  # labels for benchmarks/profile_step.py; no cost when not profiling

from lerobot_vpwem.data.episodes import EpisodeBounds
from lerobot_vpwem.nn.compressor import CompressorState, ContextualMemoryCompressor
from lerobot_vpwem.nn.denoiser import CausalTransformerDenoiser, MemoryConditionedDenoiser
from lerobot_vpwem.nn.ema import ExponentialMovingAverage
from lerobot_vpwem.nn.encoder import ObservationEncoder
from lerobot_vpwem.nn.entity_state import MemoryQueriedObjectRead
from lerobot_vpwem.nn.recall import MemoryRecallHead
from lerobot_vpwem.nn.reconstruction import ObservationReconstructionHead
from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.vpwem.control_rate import ControlRateCheck
from lerobot_vpwem.policies.vpwem.embedding_store import (
    EmbeddingStore,
    default_store_dir,
    load_or_build_store,
    store_key,
)
from lerobot_vpwem.policies.vpwem.history import MemoryFrames, dense_memory_frames, strided_memory_frames
from lerobot_vpwem.policies.vpwem.two_stage import load_frozen_encoder, load_stage1_normalizer
from lerobot_vpwem.policies.vpwem.batch import (
    TrainingBatch,
    check_dataset_meta,
    prepare_frame_batch,
    prepare_training_batch,
)


class VpwemModel(nn.Module):
    """The trainable networks (everything the EMA averages): encoder, compressor, denoiser."""

    def __init__(self, config: VpwemConfig):
        super().__init__()
        self.encoder = ObservationEncoder(config)
        self.encoder_frozen = config.frozen_encoder_path is not None
        if self.encoder_frozen:  # eval from the start: the embedding store may be built before any .train()
            self.encoder.requires_grad_(False).eval()
        self.compressor = (
            ContextualMemoryCompressor(
                dim=config.dim_model,
                n_layers=config.compressor_layers,
                n_tokens=config.n_memory_tokens,
                cache_size=config.cache_size,
                heads=config.compressor_heads,
                dropout=config.compressor_dropout,
                cache_mode=config.summary_cache_mode,
                carry=config.memory_carry,
                gate_timescale=max(config.max_memory_frames, 2) if config.memory_gate else None,
                full_first_write=config.memory_gate and config.memory_gate_first_write == "full",
            )
            if config.use_episodic_memory
            else None
        )
        self.recall_head = (
            MemoryRecallHead(config.dim_model, config.n_memory_tokens, residual=config.memory_recall_target == "residual")
            if config.memory_recall_weight > 0 and config.use_episodic_memory
            else None
        )
        low_dim = sum(config.input_features[key].shape[0] for key in self.encoder.low_dim_keys)
        self.reconstruction_head = (
            ObservationReconstructionHead(config.dim_model, low_dim) if config.observation_reconstruction_weight > 0 else None
        )
        # Identity for memory_norm="none", so such checkpoints hold no extra weights.
        self.memory_norm = (
            nn.BatchNorm1d(config.dim_model) if config.memory_norm == "batch" and config.use_episodic_memory else nn.Identity()
        )
        mode, dim = config.state_entity_memory_query, config.dim_model
        self.object_read = (
            MemoryQueriedObjectRead(
                dim, config.n_memory_tokens, config.state_entity_heads, config.state_entity_key_dropout,
                config.state_entity_qk_norm,
            )
            if mode == "second_read"
            else None
        )
        self.memory_to_query = nn.Linear(config.n_memory_tokens * dim, dim) if mode == "encoder" else None
        self.denoiser = self.make_denoiser(config)

    @property
    def memory_queries_objects(self) -> bool:
        """Whether the episodic memory chooses which objects of the newest frame are read."""
        return self.object_read is not None or self.memory_to_query is not None

    def condition(self, working: Tensor, episodic: Tensor | None, newest: dict[str, Tensor] | None) -> Tensor:
        """The denoiser's condition tokens (B, M + L, D) from working (B, L, D) and the episodic memory as the
        denoiser reads it (B, M, D). With ``state_entity_memory_query`` the newest working token is first rebuilt
        with the memory choosing what the entity encoder reads from ``newest``, the newest frame's encoder inputs
        (key -> (B, ...), normalised)."""
        if self.memory_queries_objects:
            newest_token = self.memory_conditioned_frame(working[:, -1], episodic, self._require_newest(newest))
            working = torch.cat([working[:, :-1], newest_token[:, None]], dim=1)
        return self.denoiser.encode_condition(working, episodic)

    def memory_conditioned_frame(self, frame: Tensor, episodic: Tensor, newest: dict[str, Tensor]) -> Tensor:
        """(B, D) the newest frame's token when the memory (B, M, D) picks its objects; frame (B, D) is its
        memory-free embedding."""
        if self.object_read is not None:  # "second_read"
            return frame + self.object_read(self.encoder.entity_state, newest[OBS_ENV_STATE], frame, episodic)
        return self.encoder(newest, entity_query_bias=self.memory_to_query(episodic.flatten(1)))

    def memory_read_weights(self, frame: Tensor, episodic: Tensor, newest: dict[str, Tensor]) -> Tensor:
        """(B, heads, E) how the memory-queried read weighs the newest frame's objects (for probes)."""
        newest = self._require_newest(newest)
        if self.object_read is not None:
            return self.object_read.attention_weights(self.encoder.entity_state, newest[OBS_ENV_STATE], frame, episodic)
        bias = self.memory_to_query(episodic.flatten(1))
        return self.encoder.entity_state.attention_weights(newest.get(OBS_STATE), newest[OBS_ENV_STATE], bias)

    def _require_newest(self, newest: dict[str, Tensor] | None) -> dict[str, Tensor]:
        missing = [key for key in self.encoder.input_keys if newest is None or key not in newest]
        if missing:
            raise ValueError(
                f"state_entity_memory_query re-reads the current frame, whose {missing} this batch lacks (with the "
                "embedding store the batch holds only what LeRobot delivers): keep those keys in the batch."
            )
        return newest

    def normalize_memory(self, episodic: Tensor | None) -> Tensor | None:
        """(B, M, D) episodic memory as the denoiser reads it (``memory_norm``)."""
        if episodic is None or isinstance(self.memory_norm, nn.Identity):
            return episodic
        if self.memory_norm.training and episodic.shape[0] * episodic.shape[1] < 2:
            raise ValueError(
                "memory_norm='batch' normalises the memory over the batch, which needs batch_size x n_memory_tokens "
                ">= 2 in training: raise --batch_size or --policy.n_memory_tokens, or set --policy.memory_norm=none."
            )
        return self.memory_norm(episodic.flatten(0, 1)).view_as(episodic)

    @staticmethod
    def denoiser_layout(config: VpwemConfig) -> dict:
        """What every denoiser shares: action size, action / working / episodic token counts, width, and the
        condition encoder's size."""
        return dict(
            action_dim=config.action_feature.shape[0],
            n_action_tokens=config.n_action_tokens,
            n_obs_tokens=config.n_obs_steps,
            n_memory_tokens=config.n_memory_tokens if config.use_episodic_memory else 0,
            dim=config.dim_model,
            condition_layers=config.condition_layers,
            condition_heads=config.condition_heads,
            memory_fusion=config.memory_fusion,
            frame_conditioned_actions=config.frame_conditioned_actions,
        )

    def train(self, mode: bool = True) -> VpwemModel:
        """A frozen encoder stays in eval mode (centre crop, fixed statistics) while the rest trains."""
        super().train(mode)
        if self.encoder_frozen:
            self.encoder.eval()
        return self

    def make_denoiser(self, config: VpwemConfig) -> MemoryConditionedDenoiser:
        """The noise predictor; the one part a policy variant swaps (e.g. MaIL's Mamba in ``mail_vpwem``)."""
        return CausalTransformerDenoiser(
            **self.denoiser_layout(config),
            n_layers=config.denoiser_layers,
            heads=config.denoiser_heads,
            dropout=config.denoiser_dropout,
            attn_dropout=config.denoiser_attn_dropout,
        )


@dataclass(frozen=True)
class EncodedHistory:
    """What a training batch's histories give the losses."""

    working: Tensor  # (B, L, D) working memory
    episodic: Tensor | None  # (B, M, D) episodic memory; None without episodic memory
    info: dict  # scalars to log
    recall: Tensor | None  # (B,) auxiliary recall error (memory_recall_weight > 0)
    reconstruction: Tensor | None = None  # (B,) observation reconstruction error (observation_reconstruction_weight > 0)


@dataclass(frozen=True)
class DenoiserInputs:
    """A training batch's inputs to the denoiser, as :meth:`VpwemPolicy.denoiser_inputs` gives them."""

    working: Tensor  # (B, L, D) working memory
    episodic: Tensor | None  # (B, M, D) episodic memory as the denoiser reads it (after memory_norm)
    newest: dict[str, Tensor]  # key -> (B, ...) the current frame's encoder inputs, normalised (those the batch has)
    condition: Tensor  # (B, M + L, D) condition tokens
    info: dict  # scalars to log


@dataclass(frozen=True)
class InferenceMemory:
    """Everything ``select_action`` remembers about the running episodes, one row per env.

    With ``history_sampling="strided"`` a training sample at frame t pushes frames t-L, t-L-r, ...: its newest
    push is always the frame that just left the window. Inference keeps one compressor state per phase
    (``phases`` = r) to match it at every frame: the frame leaving the window goes into the state of its phase
    (frame mod r), and the memory read is that state's, so inference computes exactly the memory that training
    does at every frame (one push per frame, r states; with ``"dense"`` one state pushed every r-th frame)."""

    step: Tensor  # (B,) episode frame index of the newest observed frame
    window: Tensor  # (B, L, D) working memory, oldest first
    compressor_state: CompressorState | None  # (B * phases) rows, row b * phases + p; None without episodic memory
    phases: int = 1
    newest: dict[str, Tensor] | None = None  # key -> (B, ...) the newest frame's inputs (state_entity_memory_query)

    @property
    def episodic(self) -> Tensor | None:
        """(B, M, D) the raw episodic memory after the newest frame: the state of the phase pushed last."""
        if self.compressor_state is None:
            return None
        return self.compressor_state.memory[phase_rows(self.step - self.window.shape[1], self.phases)]


def phase_rows(out_frame: Tensor, phases: int) -> Tensor:
    """(B,) the compressor-state row of each env row's phase for the frame ``out_frame`` (B,) leaving the window:
    row b * phases + out_frame mod phases (before any frame has left, phase 0: every state is still empty)."""
    return torch.arange(out_frame.shape[0], device=out_frame.device) * phases + out_frame.clamp(min=0) % phases


def make_noise_scheduler(config: VpwemConfig) -> DDPMScheduler | DDIMScheduler:
    scheduler_cls = DDPMScheduler if config.noise_scheduler_type == "DDPM" else DDIMScheduler
    return scheduler_cls(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=config.beta_start,
        beta_end=config.beta_end,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        clip_sample_range=config.clip_sample_range,
        prediction_type=config.prediction_type,
    )


class VpwemPolicy(PreTrainedPolicy):
    config_class = VpwemConfig
    name = "vpwem"
    model_class: type[VpwemModel] = VpwemModel  # subclasses swap the networks, keep the rest

    def __init__(self, config: VpwemConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        check_dataset_meta(dataset_meta)
        self.config = config
        self.model = self.model_class(config)
        self._dataset_meta = dataset_meta
        self._store: EmbeddingStore | None = None
        self._store_checked = False
        self._scanned = False  # the first training batch is scanned for NaN / Inf
        if dataset_meta is not None:  # training: a stage-1 encoder, the dataset's frame rate and longest episode
            config.dataset_fps = dataset_meta.fps
            config.longest_training_episode = EpisodeBounds.from_meta(dataset_meta).longest_episode
            if config.frozen_encoder_path is not None and config.pretrained_path is None:
                load_frozen_encoder(self.model.encoder, config.frozen_encoder_path)
            _warn_if_history_is_cut(config)
        self.ema = ExponentialMovingAverage(self.model, config.ema_decay, config.ema_warmup) if config.use_ema else None
        self.noise_scheduler = make_noise_scheduler(config)
        # Warns once when a paced control loop runs at another rate than the training data (control_rate.py).
        self.control_rate = ControlRateCheck(config.dataset_fps)
        self.reset()

    # --- LeRobot hooks ---------------------------------------------------------------------------------
    def trainable_parameters(self) -> list[nn.Parameter]:
        """What the optimiser updates: every online weight but a frozen encoder's (the EMA copy is not trained)."""
        return [p for p in self.model.parameters() if p.requires_grad]

    def get_optim_params(self) -> list[dict]:
        """AdamW parameter groups: the compressor at ``compressor_lr_scale`` times the lr, the rest at the lr; a
        frozen encoder's parameters are in neither."""
        compressor = self.model.compressor
        compressor_ids = {id(p) for p in compressor.parameters()} if compressor is not None else set()
        trainable = self.trainable_parameters()
        groups = [{"params": [p for p in trainable if id(p) not in compressor_ids]}]
        if compressor_ids:
            lr = self.config.optimizer_lr * self.config.compressor_lr_scale
            groups.append({"params": [p for p in trainable if id(p) in compressor_ids], "lr": lr})
        return groups

    # --- hub ------------------------------------------------------------------------------------------
    def inference_state_dict(self) -> dict[str, Tensor]:
        """What inference needs: the EMA weights under the online weights' names (``model.*``), without the
        online copy that only training uses (an upload is then half a local checkpoint)."""
        weights = {f"model.{name}": value for name, value in self.inference_model.state_dict().items()}
        if self.ema is not None:
            weights["ema.num_updates"] = self.ema.num_updates
        return weights

    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        """LeRobot's upload (config, weights, train config, model card) with the inference weights only; local
        checkpoints keep both copies for ``--resume``."""
        if peft_model is None and state_dict is None:
            state_dict = self.inference_state_dict()
        return super().push_model_to_hub(cfg, peft_model=peft_model, state_dict=state_dict, dataset_meta=dataset_meta)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Always strict. LeRobot loads weights non-strictly, so a config.json written before a memory option
        existed (it then takes today's default, e.g. `memory_fusion`, through `memory_recipe`) would build
        modules that the file has no weights for and run them at their random initialisation."""
        try:
            return super()._load_as_safetensor(model, model_file, map_location, strict=True)
        except RuntimeError as error:
            raise ValueError(
                f"{model_file} does not hold the weights of the model its config.json builds, so the checkpoint was "
                "trained with other architecture options than the config now gives (a config.json written before an "
                "option existed takes today's default). Set the memory options to the values it was trained with, "
                "e.g. `--policy.memory_fusion=none --policy.memory_gate=false "
                f"--policy.observation_reconstruction_weight=0 --policy.state_entity_memory_query=none`. {error}"
            ) from error

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Also loads an upload of :meth:`inference_state_dict`, whose ``model.*`` weights are the EMA ones."""
        if self.ema is not None and not any(key.startswith("ema.model.") for key in state_dict):
            ema = {f"ema.{key}": value for key, value in state_dict.items() if key.startswith("model.")}
            state_dict = {**state_dict, **ema}
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """LeRobot's card plus the memory hyperparameters a user needs to deploy the policy right."""
        card = super().generate_model_card(dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta)
        card.text += "\n" + memory_card_section(self.config)
        return card

    def update(self) -> None:
        """Called by lerobot-train after every optimiser step."""
        if self.ema is not None:
            self.ema.update(self.model)

    def reset(self) -> None:
        self.control_rate.reset()
        self._memory: InferenceMemory | None = None
        self._warned_long_episode = False
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._executed: Tensor | None = None  # (B, L-1, A) last actions returned, oldest first (PTP scoring)

    @property
    def memory_state(self) -> InferenceMemory | None:
        """What the policy remembers about the running episodes (None before the first observed frame)."""
        return self._memory

    @property
    def episodic_memory(self) -> Tensor | None:
        """(B, M, D) episodic memory of the running episodes after the latest observed frame, as the denoiser
        reads it; None before the first frame or without episodic memory. For probes (``benchmarks/``)."""
        if self._memory is None or self._memory.compressor_state is None:
            return None
        return self.inference_model.normalize_memory(self._memory.episodic)

    @property
    def executed_actions(self) -> Tensor | None:
        """(B, L-1, A) the last actions select_action returned, oldest first (PTP scores samples against them)."""
        return self._executed

    @property
    def queued_actions(self) -> int:
        """Actions of the current chunk that select_action has not returned yet."""
        return len(self._action_queue)

    @property
    def inference_model(self) -> VpwemModel:
        """The EMA weights when EMA is on: what select_action and evaluation use."""
        return self.ema.model if self.ema is not None else self.model

    # --- training -------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        # NaN / Inf are scanned for on the first batch only: a full scan of every history costs a pass over it.
        data = prepare_training_batch(batch, self.config, self.model.encoder.input_keys, check_finite=not self._scanned)
        self._scanned = True
        history = self._encode_history(data)
        per_sample, total = self._denoising_loss(data, history)
        info = history.info
        info["loss"] = per_sample.mean().item()
        auxiliary = (
            ("recall_loss", self.config.memory_recall_weight, history.recall),  # 0 for samples that pushed nothing
            ("reconstruction_loss", self.config.observation_reconstruction_weight, history.reconstruction),
        )
        for name, weight, error in auxiliary:  # error (B,) or None when that loss is off
            if error is not None:
                info[name] = error.mean().item()
                per_sample = per_sample + weight * error
                total = total + weight * error.mean()
        if reduction == "none":
            return per_sample, info
        return total, info

    def diffusion_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """(B,) diffusion loss of each sample of a LeRobot training batch, without the auxiliary losses (and,
        in eval mode, without memory dropout): the part of the loss that reading the memory can lower."""
        data = prepare_training_batch(batch, self.config, self.model.encoder.input_keys, check_finite=True)
        return self._denoising_loss(data, self._encode_history(data))[0]

    def _denoising_loss(self, data: TrainingBatch, history: EncodedHistory) -> tuple[Tensor, Tensor]:
        """Padding-masked diffusion loss per sample (B,) and over the batch (a scalar)."""
        episodic = self._drop_memory(self.model.normalize_memory(history.episodic))
        condition = self.model.condition(history.working, episodic, self._newest_frame(data))
        loss = self._diffusion_loss(data.action, condition)  # (B, T_a, A)
        weight = self._loss_weight(data, loss)
        per_sample = (loss * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp(min=1)
        total = (loss * weight).sum() / weight.sum().clamp(min=1)
        return per_sample, total

    def encode_history(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None, dict]:
        """Working memory (B, L, D) and episodic memory (B, M, D) (None when off) of a LeRobot training batch."""
        data = prepare_training_batch(batch, self.config, self.model.encoder.input_keys, check_finite=True)
        history = self._encode_history(data)
        return history.working, history.episodic, history.info

    def denoiser_inputs(self, batch: dict[str, Tensor]) -> DenoiserInputs:
        """What the denoiser is given for a LeRobot training batch, without memory dropout (for probes)."""
        data = prepare_training_batch(batch, self.config, self.model.encoder.input_keys, check_finite=True)
        history = self._encode_history(data)
        episodic = self.model.normalize_memory(history.episodic)
        newest = self._newest_frame(data)
        condition = self.model.condition(history.working, episodic, newest)
        return DenoiserInputs(history.working, episodic, newest, condition, history.info)

    def _newest_frame(self, data: TrainingBatch) -> dict[str, Tensor]:
        """The current frame's encoder inputs (key -> (B, ...)) that the batch holds."""
        frames = {key: data.current_frame(key) for key in self.model.encoder.input_keys}
        return {key: value for key, value in frames.items() if value is not None}

    def _compress(self, working: Tensor, memory_frames: Tensor, frames: MemoryFrames) -> EncodedHistory:
        """The histories with the episodic memory after a sample's pushes (B, K, D), and the recall error when
        that loss is on."""
        episodic = self.model.compressor(memory_frames, frames.timesteps, frames.valid, self.config.compressor_bptt_pushes)
        head = self.model.recall_head
        recall = head.loss(episodic, memory_frames, frames.timesteps, frames.valid) if head is not None else None
        info = {"memory_frames": frames.valid.sum(1).float().mean().item()}
        return EncodedHistory(working=working, episodic=episodic, info=info, recall=recall)

    def _encode_history(self, data: TrainingBatch) -> EncodedHistory:
        if self.config.uses_embedding_store:
            return self._history_from_store(data)
        config, encoder = self.config, self.model.encoder
        history = data.observations  # key -> (B, T, ...)
        batch_size = data.action.shape[0]
        n_obs = config.n_obs_steps
        with record_function("vpwem.encode_window"):
            working = encoder(_flatten_time({key: value[:, -n_obs:] for key, value in history.items()}))
            working = working.view(batch_size, n_obs, -1)
        if self.model.compressor is None:
            return EncodedHistory(working, None, {}, None, self._reconstruction_error(history, working))

        frames = self._memory_schedule(data.frame_index, config.delta_window_history)
        # The paper encodes memory frames without gradient; memory_encoder_grad lets the loss reach the slots that
        # the compressor back-propagates into (the older ones would get a zero gradient at full encoder cost).
        n_slots = frames.valid.shape[1]
        grad_from = (
            self.model.compressor.first_slot_with_gradient(n_slots, config.compressor_bptt_pushes)
            if config.trains_encoder_through_memory
            else n_slots
        )
        with record_function("vpwem.encode_memory_frames"):
            memory_frames = self._encode_memory_frames(history, frames.positions, frames.valid, grad_from)
        reconstruction = self._reconstruction_error(history, working, memory_frames, frames, grad_from)
        return replace(self._compress(working, memory_frames, frames), reconstruction=reconstruction)

    def _reconstruction_error(
        self,
        history: dict[str, Tensor],
        working: Tensor,
        memory_frames: Tensor | None = None,
        frames: MemoryFrames | None = None,
        grad_from: int = 0,
    ) -> Tensor | None:
        """(B,) mean error of the linear read-back of each frame's low-dim inputs over a sample's window frames
        (working (B, L, D)) and the memory slots >= ``grad_from`` of ``memory_frames`` (B, K, D), those encoded with
        gradient; None when the loss is off. ``history`` holds the fetched frames, normalised, oldest first."""
        head = self.model.reconstruction_head
        if head is None:
            return None
        inputs = torch.cat([history[key] for key in self.model.encoder.low_dim_keys], dim=-1)  # (B, T, d)
        total = head.errors(working, inputs[:, -working.shape[1] :]).sum(1)  # (B,)
        count = torch.full_like(total, working.shape[1])
        if memory_frames is not None:  # no slot with gradient: K' = 0 adds nothing
            rows = torch.arange(inputs.shape[0], device=inputs.device)[:, None]
            targets = inputs[rows, frames.positions[:, grad_from:]]  # (B, K', d)
            valid = frames.valid[:, grad_from:].to(total.dtype)
            total = total + (head.errors(memory_frames[:, grad_from:], targets) * valid).sum(1)
            count = count + valid.sum(1)
        return total / count

    def _memory_schedule(self, current: Tensor, history_frames: int) -> MemoryFrames:
        """The frames each sample (episode frame index ``current`` (B,)) has pushed, within ``history_frames``
        frames of history; ``positions`` index a delta-window history of that length."""
        config = self.config
        n_slots = config.memory_slots(history_frames)
        if config.history_sampling == "strided":
            return strided_memory_frames(current, n_slots, config.n_obs_steps, config.subsample_ratio)
        return dense_memory_frames(
            current, n_slots, config.n_obs_steps, config.subsample_ratio, history_frames, config.memory_frame_choice
        )

    # --- two-stage training: histories from the embedding store ----------------------------------------
    def embedding_store(self) -> EmbeddingStore:
        """The frozen encoder's embedding store of the training dataset, built on first use (a method, not a
        property: nn.Module would turn an AttributeError raised while building it into a missing attribute)."""
        if self._store is None:
            self._store = self._load_store()
        return self._store

    def _load_store(self) -> EmbeddingStore:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.processor import TransitionKey, create_transition

        meta, config = self._dataset_meta, self.config
        if meta is None:
            raise ValueError(
                "Training with the embedding store needs the dataset: build the policy with `dataset_meta` "
                "(lerobot-train does), or set `--policy.use_embedding_store=false`."
            )
        encoder, keys = self.model.encoder, self.model.encoder.input_keys
        normalizer = load_stage1_normalizer(config.frozen_encoder_path)
        geometry = {"keys": keys, "crop_shape": config.crop_shape, "resize_shape": config.resize_shape}
        key = store_key(meta, encoder, {k: normalizer.stats[k] for k in keys if k in normalizer.stats}, geometry)
        device = next(encoder.parameters()).device

        def normalize(raw: dict[str, Tensor]) -> dict[str, Tensor]:
            return normalizer(create_transition(observation=raw))[TransitionKey.OBSERVATION]

        def encode(observation: dict[str, Tensor]) -> Tensor:  # the frozen encoder is always in eval mode
            return encoder({k: v.to(device) for k, v in observation.items()})

        dataset = LeRobotDataset(meta.repo_id, root=meta.root)
        root = Path(config.embedding_store_dir) if config.embedding_store_dir else default_store_dir()
        return load_or_build_store(dataset, encode, normalize, keys, config.dim_model, key, root)

    def _history_from_store(self, data: TrainingBatch) -> EncodedHistory:
        """Working and episodic memory gathered from the store: no frame is decoded or encoded here."""
        config, store = self.config, self.embedding_store()
        index = data.index  # (B,) global frame index of each sample's current frame
        self._check_store_against_batch(store, data.observations, index)
        rows, _ = store.bounds.query(index.cpu(), torch.arange(1 - config.n_obs_steps, 1))
        working = store.gather(rows.to(index.device))  # (B, L, D), first-frame padding at episode starts
        if self.model.compressor is None:
            return EncodedHistory(working, None, {}, None)
        current = store.bounds.frame_index(index.cpu()).to(index.device)  # (B,)
        history = config.max_history_frames or int(current.max()) + 1  # whole episodes unless capped
        frames = self._memory_schedule(current, history)
        memory_rows = (index - current)[:, None] + frames.timesteps  # (B, K) global indices
        memory_frames = store.gather(memory_rows) * frames.valid[..., None]  # (B, K, D)
        return self._compress(working, memory_frames, frames)

    def _check_store_against_batch(self, store: EmbeddingStore, frames: dict[str, Tensor], index: Tensor) -> None:
        """Once per run: the store must give the encoder's embedding of the batch's current frames (catches a
        store built under another normalisation than this run's preprocessor)."""
        keys = self.model.encoder.input_keys
        if self._store_checked or not all(key in frames for key in keys):
            return
        self._store_checked = True
        with torch.no_grad():
            fresh = self.model.encoder({key: frames[key] for key in keys})  # (B, D)
        stored = store.gather(index)
        error = float((fresh - stored).abs().max())
        if error > 1e-3 * max(1.0, float(stored.abs().max())):
            raise ValueError(
                f"The embedding store {store.directory} disagrees with the frozen encoder on this batch (max abs "
                f"difference {error:.3g}): the run's observation normalisation differs from the stage-1 one the store "
                "was built with. Train stage 2 on the dataset stage 1 used, with its preprocessing flags."
            )

    def _encode_memory_frames(
        self, history: dict[str, Tensor], positions: Tensor, valid: Tensor, grad_from: int
    ) -> Tensor:
        """Encode only the frames that are pushed; slots >= ``grad_from`` keep the encoder's graph, older ones are
        encoded without it. positions / valid (B, K). Returns (B, K, D), zeros in invalid slots."""
        out = torch.zeros(*valid.shape, self.config.dim_model, device=valid.device)
        for start, stop, grad in ((0, grad_from, False), (grad_from, valid.shape[1], True)):
            rows, slots = valid[:, start:stop].nonzero(as_tuple=True)
            if rows.numel() == 0:
                continue
            slots = slots + start
            picked = {key: value[rows, positions[rows, slots]] for key, value in history.items()}  # (n, ...)
            with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
                out[rows, slots] = self.model.encoder(picked).to(out.dtype)
        return out

    def _drop_memory(self, episodic: Tensor | None) -> Tensor | None:
        """Whole-set episodic-memory dropout: a dropped sample's M memory tokens are all zero."""
        if episodic is None or not self.training or self.config.memory_dropout == 0:
            return episodic
        keep = torch.rand(episodic.shape[0], device=episodic.device) >= self.config.memory_dropout
        return episodic * keep[:, None, None].to(episodic.dtype)

    def _diffusion_loss(self, actions: Tensor, condition: Tensor) -> Tensor:
        """Per-element loss (B, T_a, A) of denoising ``actions`` (B, T_a, A) at random diffusion steps, given the
        condition tokens (B, M + L, D)."""
        noise = torch.randn_like(actions)
        steps = torch.randint(0, self.config.num_train_timesteps, (actions.shape[0],), device=actions.device)
        noisy = self.noise_scheduler.add_noise(actions, noise, steps)
        with record_function("vpwem.denoiser"):
            prediction = self.model.denoiser(noisy, steps, condition)
        target = noise if self.config.prediction_type == "epsilon" else actions
        return F.mse_loss(prediction, target, reduction="none")

    def _loss_weight(self, data: TrainingBatch, loss: Tensor) -> Tensor:
        """(B, T_a, A): 0 for padded action tokens (past the episode end, or before its start), if masked."""
        if self.config.do_mask_loss_for_padding and data.action_is_pad is not None:
            return (~data.action_is_pad).unsqueeze(-1).expand_as(loss).to(loss.dtype)
        return torch.ones_like(loss)

    # --- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action per env row (B, A). Every call observes one new frame; a chunk is denoised when the
        queue of executed actions runs dry."""
        with self.control_rate.frame():
            if self._action_queue:
                self.observe(batch)
            else:
                chunk = self.predict_action_chunk(batch)  # (B, n_action_steps, A)
                self._action_queue.extend(chunk.transpose(0, 1))
            action = self._action_queue.popleft()
            self._remember_executed(action)
            return action

    def _remember_executed(self, action: Tensor) -> None:
        n_past = self.config.n_obs_steps - 1
        if n_past == 0:
            return
        if self._executed is None:
            self._executed = action.new_zeros(action.shape[0], n_past, action.shape[1])
        self._executed = torch.cat([self._executed[:, 1:], action[:, None]], dim=1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The three steps of a decision: encode the new frame and update the caches, compress, denoise.
        Returns the next ``n_action_steps`` actions (B, n_action_steps, A)."""
        with self.control_rate.frame():
            self.observe(batch)
            n_samples = self.config.ptp_num_samples
            actions = self._denoise(n_samples)  # (B * n, T_a, A)
            if n_samples > 1:
                actions = select_by_past_actions(
                    actions.unflatten(0, (-1, n_samples)), self._executed, self._memory.step, self.config.n_obs_steps - 1
                )
            first = self.config.n_obs_steps - 1
            return actions[:, first : first + self.config.n_action_steps]

    @torch.no_grad()
    def observe(self, batch: dict[str, Tensor]) -> None:
        """Advance the memory by one observed frame per row without predicting: encode it, slide the working
        window and push the frame leaving it when its segment is due. select_action and predict_action_chunk
        call it once per call."""
        model = self.inference_model
        frame = prepare_frame_batch(batch, self.config, model.encoder.input_keys)
        embedding = model.encoder(frame)  # (B, D)
        newest = frame if model.memory_queries_objects else None
        batch_size, n_obs = embedding.shape[0], self.config.n_obs_steps
        memory = self._memory
        if memory is not None and self._past_the_longest_training_episode(memory.step + 1):
            memory = self._memory = None  # on_long_episode="reset": this frame starts a new episode memory
        phases = self.config.subsample_ratio if self.config.history_sampling == "strided" else 1
        if memory is None:  # first frame of the episodes: pad the window with it, as training pads
            state = model.compressor.empty_state(batch_size * phases) if model.compressor is not None else None
            self._memory = InferenceMemory(
                step=torch.zeros(batch_size, dtype=torch.long, device=embedding.device),
                window=embedding[:, None].expand(-1, n_obs, -1).clone(),
                compressor_state=state,
                phases=phases,
                newest=newest,
            )
            return
        if memory.window.shape[0] != batch_size:
            raise ValueError(
                f"Batch size changed from {memory.window.shape[0]} to {batch_size} mid-episode; call policy.reset() "
                "before starting new episodes."
            )
        leaving = memory.window[:, 0]  # frame (step - L); a first-frame copy while that is < 0
        step = memory.step + 1
        out_frame = step - n_obs  # episode index of the frame leaving the window now
        state = memory.compressor_state
        if state is not None:
            # frames between two pushes of one state: r with a single state, 1 with one state per phase
            period = self.config.subsample_ratio // phases
            push = (out_frame >= 0) & (out_frame % period == 0)  # (B,)
            if bool(push.any()):
                index = phase_rows(out_frame, phases)  # each env row pushes into its phase's state only
                pushed = model.compressor.push(state.rows(index), leaving, out_frame, push)
                state = state.with_rows(index, pushed)
        window = torch.cat([memory.window[:, 1:], embedding[:, None]], dim=1)
        self._memory = InferenceMemory(step=step, window=window, compressor_state=state, phases=phases, newest=newest)

    def _past_the_longest_training_episode(self, step: Tensor) -> bool:
        """step (B,): the new frame's episode index per row (read back only while ``on_long_episode`` still has
        something to do). True when the memory must restart (``on_long_episode="reset"``)."""
        longest = self.config.longest_training_episode
        if longest is None or self._warned_long_episode:
            return False
        newest = int(step.max())
        if newest < longest:
            return False
        what = (
            f"VPWEM has observed {newest + 1} frames since reset(), more than the longest training episode "
            f"({longest} frames): its episode time stamps are now beyond anything seen in training."
        )
        mode = self.config.on_long_episode
        if mode == "reset":
            logging.info("%s The memory restarts from this frame (on_long_episode=reset).", what)
            return True
        fix = (
            "Call policy.reset() at every episode boundary (lerobot-eval and lerobot-rollout's episodic strategy "
            "do), or for continuous rollouts pass --policy.on_long_episode=reset."
        )
        if mode == "error":
            raise RuntimeError(f"{what} {fix}")
        self._warned_long_episode = True
        logging.warning("%s %s", what, fix)
        return False

    def _denoise(self, n_samples: int = 1) -> Tensor:
        """Reverse diffusion for every row of the current memory, ``n_samples`` chunks per row (row-major)."""
        model, memory = self.inference_model, self._memory
        episodic = self.episodic_memory
        condition = model.condition(memory.window, episodic, memory.newest).repeat_interleave(n_samples, dim=0)
        batch_size = condition.shape[0]
        guidance = self.config.memory_guidance_scale
        if guidance != 1.0:  # rows [with memory; without], the latter zeroed as memory dropout zeroes it
            without = model.condition(memory.window, torch.zeros_like(episodic), memory.newest)
            condition = torch.cat([condition, without.repeat_interleave(n_samples, dim=0)])  # (2 B n, M + L, D)
        sample = torch.randn(
            batch_size, self.config.n_action_tokens, self.config.action_feature.shape[0],
            device=condition.device, dtype=condition.dtype,
        )
        self.noise_scheduler.set_timesteps(self.config.num_inference_steps or self.config.num_train_timesteps)
        for step in self.noise_scheduler.timesteps:
            steps = torch.full((condition.shape[0],), int(step), device=condition.device, dtype=torch.long)
            if guidance == 1.0:
                prediction = model.denoiser(sample, steps, condition)
            else:
                with_memory, without_memory = model.denoiser(sample.repeat(2, 1, 1), steps, condition).chunk(2)
                prediction = without_memory + guidance * (with_memory - without_memory)
            sample = self.noise_scheduler.step(prediction, step, sample).prev_sample
        return sample


MEMORY_QUERY_CARD = {
    "none": "",
    "second_read": ", read again by the episodic memory",
    "encoder": ", the episodic memory in the newest frame's query",
}


def memory_card_section(config: VpwemConfig) -> str:
    """Markdown for the model card: the memory's structure and the time base it was trained on."""
    c = config
    history = "whole episodes" if c.max_history_frames is None else f"{c.max_history_frames} frames"
    rows = [
        ("working memory L (`n_obs_steps`)", c.n_obs_steps),
        ("episodic memory", f"M = {c.n_memory_tokens} tokens, N = {c.compressor_layers} blocks, S = {c.cache_size} cache slots"
         if c.use_episodic_memory else "off (memory-less baseline)"),
        ("subsample ratio r (one memory frame per r frames)", c.subsample_ratio),
        ("summary cache", c.summary_cache_mode + (", memory carried between passes" if c.memory_carry else "")),
        ("memory write gate (`memory_gate`)", f"on, first write {'in full' if c.memory_gate_first_write == 'full' else 'blended'}"
         if c.memory_gate and c.use_episodic_memory else "off"),
        ("memory normalisation (`memory_norm`)", c.memory_norm if c.use_episodic_memory else "-"),
        ("encoder trained through the memory", "yes" if c.trains_encoder_through_memory else "no"),
        ("memory fusion into the working memory (`memory_fusion`)", c.memory_fusion),
        ("each action token also gets its frame's condition token (`frame_conditioned_actions`)",
         "yes" if c.frame_conditioned_actions else "no"),
        ("environment state read as objects (`state_entities` x `state_entity_size`)",
         f"{c.state_entities} x {c.state_entity_size}, slot embedding in the attention's "
         f"{'keys and values' if c.state_entity_slots == 'keys_values' else 'keys'}"
         f"{MEMORY_QUERY_CARD[c.state_entity_memory_query]}"
         f"{f', key dropout {c.state_entity_key_dropout:g}' if c.state_entity_key_dropout else ''}"
         f"{', QK-norm' if c.state_entity_qk_norm else ''}" if c.state_entities else "no"),
        ("backpropagation through the last K memory pushes (`compressor_bptt_pushes`)", c.compressor_bptt_pushes or "off"),
        ("auxiliary losses", _auxiliary_losses(c)),
        ("training history", history),
        ("training dataset fps", c.dataset_fps),
        ("longest training episode (frames)", c.longest_training_episode),
        ("actions per decision", f"{c.n_action_steps} of a {c.chunk_size}-step chunk"),
        ("diffusion", f"{c.noise_scheduler_type}, {c.num_train_timesteps} train / {c.num_inference_steps or c.num_train_timesteps} inference steps"),
    ]
    table = "\n".join(f"| {name} | {value} |" for name, value in rows)
    return (
        "## Memory (VPWEM)\n\nThis policy keeps a memory of the episode: call `policy.reset()` at every episode start "
        "and run it at the training dataset's frame rate (the push schedule counts frames).\n\n"
        f"| setting | value |\n|---|---|\n{table}\n"
    )


def _auxiliary_losses(config: VpwemConfig) -> str:
    """The training losses beside the diffusion loss, with their weights, for the model card."""
    losses = [
        f"memory recall ({config.memory_recall_target}) x {config.memory_recall_weight:g}" if config.memory_recall_weight else "",
        f"observation reconstruction x {config.observation_reconstruction_weight:g}"
        if config.observation_reconstruction_weight else "",
    ]
    return ", ".join(loss for loss in losses if loss) or "none"


def select_by_past_actions(samples: Tensor, executed: Tensor | None, step: Tensor, n_past: int) -> Tensor:
    """PTP's test-time selection. samples (B, n, T_a, A) -> (B, T_a, A): per row, the sample whose predicted
    past actions are closest (MSE over the past steps that exist, ``step`` (B,) being the current episode frame)
    to ``executed`` (B, n_past, A), the actions actually returned. Without executed actions: sample 0."""
    if executed is None or executed.shape[0] != samples.shape[0]:
        return samples[:, 0]
    past_step = step[:, None] - n_past + torch.arange(n_past, device=samples.device)  # (B, L-1)
    valid = (past_step >= 0).to(samples.dtype)[:, None, :, None]  # (B, 1, L-1, 1)
    error = ((samples[:, :, :n_past] - executed[:, None]) ** 2 * valid).sum(dim=(2, 3))  # (B, n)
    best = error.argmin(dim=1)  # ties (no valid past) pick sample 0
    return samples[torch.arange(samples.shape[0], device=samples.device), best]


def _warn_if_history_is_cut(config: VpwemConfig) -> None:
    """One warning when training histories are shorter than the dataset's longest episode."""
    if not config.use_episodic_memory:
        return
    longest = config.longest_training_episode
    history = config.max_history_frames if config.uses_embedding_store else config.delta_window_history
    if history is None or history >= longest:
        return
    how = (
        "--policy.max_history_frames caps it"
        if config.max_history_frames is not None
        else "stock lerobot-train fetches end-to-end histories through delta windows sized before it sees the dataset"
    )
    logging.warning(
        "VPWEM trains on the last %d frames of history but the dataset's longest episode has %d frames (%s): "
        "older frames never reach the episodic memory in training. For whole episodes train in two stages "
        "(--policy.frozen_encoder_path), use lerobot-vpwem-train, or set --policy.max_history_frames=%d.",
        history, longest, how, longest,
    )


def _flatten_time(observation: dict[str, Tensor]) -> dict[str, Tensor]:
    """(B, T, ...) -> (B*T, ...) for every key."""
    return {key: value.flatten(0, 1) for key, value in observation.items()}
