"""What the policy takes in, checked at the door: training batches, inference frames, the training dataset.

Bad input fails here with a message that names the fix instead of giving a silent wrong result. A training
batch becomes a :class:`TrainingBatch` in one call at the top of ``forward``; everything after it reads
that, never the raw dict.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from lerobot.utils.constants import ACTION
from torch import Tensor


@dataclass(frozen=True)
class TrainingBatch:
    """One training batch, validated.

    ``observations``: key -> (B, T, *feature_shape) histories of ``observation_delta_indices`` frames, or, when
    the histories come from the embedding store, the current frames (B, *feature_shape) that LeRobot still
    delivers (possibly none of them).
    """

    observations: dict[str, Tensor]
    action: Tensor  # (B, T_a, A): L-1 past and chunk_size future actions
    action_is_pad: Tensor | None  # (B, T_a) bool, True past the episode end / before its start
    frame_index: Tensor | None  # (B,) long: episode frame index of the current frame (delta-window memory only)
    history_is_pad: Tensor | None  # (B, T) bool: history slots before the episode start (delta-window memory only)
    index: Tensor | None  # (B,) long: global dataset frame index of the current frame (LeRobot keeps it)
    histories: bool = True  # False: `observations` are the current frames (embedding store)

    def current_frame(self, key: str) -> Tensor | None:
        """(B, *feature_shape) the current frame's ``key``; None when the batch does not hold it."""
        value = self.observations.get(key)
        return value[:, -1] if value is not None and self.histories else value


def check_dataset_meta(dataset_meta) -> None:
    if dataset_meta is not None and getattr(dataset_meta, "total_episodes", 1) == 0:
        raise ValueError(
            "The dataset has no episodes; record or collect at least one (e.g. `lerobot-vpwem-collect`) "
            "and call `finalize()` before training."
        )


def prepare_training_batch(batch: dict, config, keys: list[str], check_finite: bool) -> TrainingBatch:
    """Validate a LeRobot training batch and put it in the policy's terms. ``keys`` are the encoder's input
    keys; ``check_finite`` scans every float input for NaN / Inf (the policy does it on its first batch)."""
    batch = _restore_unit_axis(batch, [*keys, ACTION], config)
    action = _training_action(batch, config)
    index = batch["index"].long() if "index" in batch else None
    if config.uses_embedding_store:  # histories come from the store by `index`; frames, if any, are current ones
        if index is None:
            raise ValueError(
                "Training with the embedding store needs each sample's global frame `index` (LeRobotDataset items "
                "carry it); keep it in the batch."
            )
        observations, frame_index, history_is_pad = {k: batch[k] for k in keys if k in batch}, None, None
    else:
        observations, frame_index, history_is_pad = _training_histories(batch, config, keys), None, None
        if config.use_episodic_memory:  # where each sample sits in its episode decides what it pushes
            history_is_pad = _history_padding(batch)
            frame_index = _current_frame_index(batch, config, history_is_pad)
    if check_finite:
        for key, value in {**observations, ACTION: action}.items():
            _check_finite(key, value)
    action_is_pad = batch["action_is_pad"].bool() if "action_is_pad" in batch else None
    return TrainingBatch(
        observations, action, action_is_pad, frame_index, history_is_pad, index, not config.uses_embedding_store
    )


def prepare_frame_batch(batch: dict, config, keys: list[str]) -> dict[str, Tensor]:
    """One frame per row, as lerobot-eval / lerobot-rollout pass it: key -> (B, *feature_shape)."""
    frame = {}
    for key in keys:
        if key not in batch:
            raise _missing_key_error(key, keys, batch)
        value, shape = batch[key], tuple(config.input_features[key].shape)
        if value.dim() == len(shape) + 2 and tuple(value.shape[2:]) == shape:
            raise ValueError(
                f"`{key}` has a time axis {tuple(value.shape)}; select_action takes one frame per call "
                f"(B, {', '.join(map(str, shape))}) and keeps the history itself."
            )
        if value.dim() != len(shape) + 1 or tuple(value.shape[1:]) != shape:
            raise ValueError(
                f"`{key}` has shape {tuple(value.shape)}, expected (B, {', '.join(map(str, shape))}) as in the "
                "training dataset's features."
            )
        _check_finite(key, value)  # one frame: cheap, and a NaN reaching a robot is worth a check per step
        frame[key] = value
    return frame


def _training_histories(batch: dict, config, keys: list[str]) -> dict[str, Tensor]:
    history_len = len(config.observation_delta_indices or ())
    histories = {}
    for key in keys:
        if key not in batch:
            raise _missing_key_error(key, keys, batch)
        value, shape = batch[key], tuple(config.input_features[key].shape)
        if value.dim() != len(shape) + 2 or tuple(value.shape[1:]) != (history_len, *shape):
            raise ValueError(
                f"`{key}` has shape {tuple(value.shape)}, expected (B, {history_len}, {', '.join(map(str, shape))}): "
                "a history of `observation_delta_indices` frames with the dataset's feature shape. Train through "
                "lerobot-train (it sets the delta timestamps from the policy config), and check that the feature "
                "shapes in the dataset match the config's input_features."
            )
        histories[key] = value
    return histories


def _training_action(batch: dict, config) -> Tensor:
    if ACTION not in batch:
        raise ValueError("The training batch has no `action`; the dataset must record actions.")
    action, action_dim = batch[ACTION], config.action_feature.shape[0]
    expected = (config.n_action_tokens, action_dim)
    if action.dim() != 3 or tuple(action.shape[1:]) != expected:
        raise ValueError(
            f"`action` has shape {tuple(action.shape)}, expected (B, {expected[0]}, {expected[1]}) "
            f"(n_obs_steps - 1 past + chunk_size future actions of dim {action_dim})."
        )
    return action


def _history_padding(batch: dict) -> Tensor:
    """(B, T) bool: True where a history slot lies before the episode start (a first-frame copy)."""
    for key, value in batch.items():
        if key.startswith("observation.") and key.endswith("_is_pad"):
            return value.bool()
    raise ValueError(
        "The batch has no `observation.*_is_pad` flags, so episode starts are unknown. Load data with "
        "LeRobotDataset and delta_timestamps from the policy config (lerobot-train does this)."
    )


def _current_frame_index(batch: dict, config, is_pad: Tensor) -> Tensor:
    """(B,) episode frame index of each sample's current frame.

    From ``timestamp * fps`` when the fps is known (lerobot-train passes ``dataset_meta``); else, for dense
    histories, from the number of padded slots, which only works while the history reaches the episode start.
    Either way it is checked against the padding flags.
    """
    offsets = torch.tensor(config.observation_delta_indices, device=is_pad.device)
    if "timestamp" in batch and config.dataset_fps:
        current = torch.round(batch["timestamp"].float() * config.dataset_fps).long()
    elif config.history_sampling == "dense" and not bool((~is_pad[:, 0]).any()):
        current = -offsets[0] - is_pad.sum(dim=1)
    else:
        raise ValueError(
            "Cannot tell where the samples sit in their episodes. Build the policy with `dataset_meta` "
            "(lerobot-train does) and keep `timestamp` in the batch, or use history_sampling='dense' with "
            "`max_history_frames` above the longest episode."
        )
    if not torch.equal(current[:, None] + offsets[None, :] < 0, is_pad):
        raise ValueError(
            "The samples' `*_is_pad` flags disagree with their frame index (`timestamp * fps`); the dataset's "
            "timestamps must equal frame_index / fps."
        )
    return current


def _missing_key_error(key: str, expected: list[str], present) -> ValueError:
    present = sorted(k for k in present if k.startswith("observation.") and not k.endswith("_is_pad"))
    hint = " (a camera the policy was trained with)" if "image" in key else ""
    return ValueError(
        f"Missing input `{key}`{hint}. The policy expects {expected}; the batch has {present}. "
        "Provide it, or map your keys onto these names (e.g. `--rename_map` / a RenameObservationsProcessorStep)."
    )


def _check_finite(key: str, value: Tensor) -> None:
    if value.is_floating_point() and not bool(value.isfinite().all()):
        raise ValueError(f"`{key}` contains NaN or Inf values; clean the data or the sensor stream before the policy.")


def _restore_unit_axis(batch: dict, keys: list[str], config) -> dict:
    """LeRobotDataset returns features of shape (1,) without their last axis; put it back."""
    features = {**config.input_features, **config.output_features}
    restored = dict(batch)
    for key in keys:
        if key in batch and tuple(features[key].shape) == (1,) and batch[key].dim() == 2:
            restored[key] = batch[key].unsqueeze(-1)
    return restored
