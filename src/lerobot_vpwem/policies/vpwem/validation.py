"""Input checks: bad batches fail with a message that names the fix instead of giving silent wrong results."""

from __future__ import annotations

from lerobot.utils.constants import ACTION
from torch import Tensor


def check_dataset_meta(dataset_meta) -> None:
    if dataset_meta is not None and getattr(dataset_meta, "total_episodes", 1) == 0:
        raise ValueError(
            "The dataset has no episodes; record or collect at least one (e.g. `lerobot-vpwem-collect`) "
            "and call `finalize()` before training."
        )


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


def check_frame_batch(batch: dict, config, keys: list[str]) -> dict[str, Tensor]:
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
        _check_finite(key, value)
        frame[key] = value
    return frame


def _restore_unit_axis(batch: dict, keys: list[str], config) -> dict:
    """LeRobotDataset returns features of shape (1,) without their last axis; put it back."""
    features = {**config.input_features, **config.output_features}
    restored = dict(batch)
    for key in keys:
        if key in batch and tuple(features[key].shape) == (1,) and batch[key].dim() == 2:
            restored[key] = batch[key].unsqueeze(-1)
    return restored


def check_training_batch(batch: dict, config, keys: list[str]) -> dict:
    """Histories key -> (B, T, *feature_shape) with T = len(observation_delta_indices); action (B, T_a, A).

    Returns the batch with unit feature axes restored.
    """
    batch = _restore_unit_axis(batch, [*keys, ACTION], config)
    if config.uses_embedding_store:  # histories come from the store by `index`; frames, if any, are current ones
        if "index" not in batch:
            raise ValueError(
                "Training with the embedding store needs each sample's global frame `index` (LeRobotDataset items "
                "carry it); keep it in the batch."
            )
        keys = []
    history_len = len(config.observation_delta_indices or ())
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
        _check_finite(key, value)
    if ACTION not in batch:
        raise ValueError("The training batch has no `action`; the dataset must record actions.")
    action, action_dim = batch[ACTION], config.action_feature.shape[0]
    expected = (config.n_action_tokens, action_dim)
    if action.dim() != 3 or tuple(action.shape[1:]) != expected:
        raise ValueError(
            f"`action` has shape {tuple(action.shape)}, expected (B, {expected[0]}, {expected[1]}) "
            f"(n_obs_steps - 1 past + chunk_size future actions of dim {action_dim})."
        )
    _check_finite(ACTION, action)
    return batch


def history_padding(batch: dict) -> Tensor:
    """(B, T) bool: True where a history slot lies before the episode start (a first-frame copy)."""
    for key, value in batch.items():
        if key.startswith("observation.") and key.endswith("_is_pad"):
            return value.bool()
    raise ValueError(
        "The batch has no `observation.*_is_pad` flags, so episode starts are unknown. Load data with "
        "LeRobotDataset and delta_timestamps from the policy config (lerobot-train does this)."
    )
