"""Argument checks shared by the bundled memory tasks, so each env fails the same clear way."""

from __future__ import annotations

OBS_TYPES = ("agent_pos", "pixels_agent_pos")


def check_obs_type(obs_type: str) -> None:
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")


def check_cue_then_go(cue_steps: int, go_step: int, episode_length: int, n_options: int, options_name: str) -> None:
    """The cue must end before the go step, which must come before the episode end; >= 2 options to recall."""
    if not 0 < cue_steps <= go_step < episode_length:
        raise ValueError("need 0 < cue_steps <= go_step < episode_length")
    if n_options < 2:
        raise ValueError(f"{options_name} must be >= 2")
