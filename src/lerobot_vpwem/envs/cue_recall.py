"""CueRecall-v0: a pure-numpy memory task small enough for unit and learning tests.

A pointer in [-1, 1] (``pointer_dims`` = 1: a line; 2: a plane) must end the episode on one of ``n_choices``
targets. The target is shown
(as a one-hot cue, and as a coloured square in pixel mode) only while ``t < cue_steps``; the
expert keeps the pointer at 0 until ``go_step``, so nothing observed between the cue and the
go step reveals the target. A policy without memory of the cue is therefore at chance.
"""

from __future__ import annotations

import colorsys

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_vpwem.envs.task_args import check_cue_then_go, check_obs_type

FPS = 10


POINTER_AXES = ("x", "y")


def target_positions(n_choices: int, pointer_dims: int = 1) -> np.ndarray:
    """(n_choices, pointer_dims) targets far enough apart for a 0.25 success radius: evenly spaced in
    [-0.75, 0.75] on a line, or on a circle of radius 0.75 in the plane."""
    if pointer_dims == 1:
        return np.linspace(-0.75, 0.75, n_choices)[:, None]
    angles = np.pi / 2 + 2 * np.pi * np.arange(n_choices) / n_choices
    return 0.75 * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def pointer_names(pointer_dims: int = 1) -> list[str]:
    """Names of the pointer coordinates (the actions, and their entries in ``agent_pos``)."""
    return [f"pointer_{axis}" for axis in POINTER_AXES[:pointer_dims]]


def state_names(n_choices: int, pointer_dims: int = 1) -> list[str]:
    """Names of the ``agent_pos`` entries, in order (also used as dataset feature names)."""
    return [f"cue_{k}" for k in range(n_choices)] + pointer_names(pointer_dims) + ["time"]


def _cue_colours(n_choices: int) -> np.ndarray:
    """One saturated hue per target so the pixel cue is as distinguishable as the one-hot."""
    hues = [colorsys.hsv_to_rgb(k / n_choices, 1.0, 1.0) for k in range(n_choices)]
    return (np.array(hues) * 255).astype(np.uint8)


class CueRecall(gym.Env):
    """Pointer-recall task; see the module docstring. ``reset(options={"target": k})`` fixes the target."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        n_choices: int = 3,
        cue_steps: int = 2,
        go_step: int = 12,
        episode_length: int = 20,
        success_threshold: float = 0.25,
        obs_type: str = "agent_pos",
        render_mode: str | None = "rgb_array",
        observation_height: int = 32,
        observation_width: int = 32,
        pointer_dims: int = 1,
    ):
        check_obs_type(obs_type)
        check_cue_then_go(cue_steps, go_step, episode_length, n_choices, "n_choices")
        if pointer_dims not in (1, 2):
            raise ValueError(f"pointer_dims must be 1 or 2, got {pointer_dims}")
        self.pointer_dims = pointer_dims
        self.n_choices = n_choices
        self.cue_steps = cue_steps
        self.go_step = go_step
        self.episode_length = episode_length
        self.success_threshold = success_threshold
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.height = observation_height
        self.width = observation_width

        self.targets = target_positions(n_choices, pointer_dims)  # (n_choices, pointer_dims)
        self.state_names = state_names(n_choices, pointer_dims)
        self.action_names = pointer_names(pointer_dims)
        self.task = "CueRecall-v0"
        self.task_description = "Remember the cued target and move the pointer to it after the go step."
        self._colours = _cue_colours(n_choices)

        obs_spaces = {"agent_pos": spaces.Box(-1.0, 1.0, (len(self.state_names),), np.float32)}
        if obs_type == "pixels_agent_pos":
            obs_spaces["pixels"] = spaces.Box(0, 255, (self.height, self.width, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (pointer_dims,), np.float32)

        self.t = 0
        self.pointer = np.zeros(pointer_dims)
        self.target_index = 0

    @property
    def x(self) -> float:
        """The pointer's first coordinate (its position, with one pointer dimension)."""
        return float(self.pointer[0])

    @property
    def target(self) -> np.ndarray:
        """Privileged target position (pointer_dims,) (for the scripted expert and tests only)."""
        return self.targets[self.target_index]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # Always draw, so a forced target leaves the RNG stream (and thus later episodes) unchanged.
        drawn = int(self.np_random.integers(self.n_choices))
        self.target_index = int((options or {}).get("target", drawn))
        self.t = 0
        self.pointer = np.zeros(self.pointer_dims)
        return self._obs(), {"is_success": False}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.pointer_dims,):
            raise ValueError(f"CueRecall expects {self.pointer_dims} action value(s), got shape {action.shape}")
        self.pointer = np.clip(action, -1.0, 1.0)
        self.t += 1
        # The env ends the episode itself: the last step is a true terminal state where success is decided.
        terminated = self.t >= self.episode_length
        success = bool(terminated and np.linalg.norm(self.pointer - self.target) < self.success_threshold)
        return self._obs(), float(success), terminated, False, {"is_success": success}

    def _cue_visible(self) -> bool:
        return self.t < self.cue_steps

    def _obs(self) -> dict[str, np.ndarray]:
        state = np.zeros(len(self.state_names), dtype=np.float32)
        if self._cue_visible():
            state[self.target_index] = 1.0
        state[self.n_choices : self.n_choices + self.pointer_dims] = self.pointer
        state[-1] = self.t / self.episode_length
        obs = {"agent_pos": state}
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = self._draw()
        return obs

    def _draw(self) -> np.ndarray:
        """Cue square in the top half (cue phase only) and the pointer in the bottom half: a bar (one pointer
        dimension) or a dot (two)."""
        h, w = self.height, self.width
        frame = np.full((h, w, 3), 32, dtype=np.uint8)
        if self._cue_visible():
            frame[h // 8 : h // 2 - h // 8, w // 3 : w - w // 3] = self._colours[self.target_index]
        col = int(round((self.x + 1.0) / 2.0 * (w - 1)))
        if self.pointer_dims == 1:
            frame[h // 2 + h // 8 :, max(col - 1, 0) : col + 2] = 255
        else:
            row = h // 2 + int(round((1.0 - self.pointer[1]) / 2.0 * (h // 2 - 1)))
            frame[max(row - 1, h // 2) : row + 2, max(col - 1, 0) : col + 2] = 255
        return frame

    def render(self):
        if self.render_mode == "rgb_array":
            return self._draw()
        return None


def cue_recall_expert(env: gym.Env) -> np.ndarray:
    """Privileged expert: pointer at 0 until ``go_step`` (so it leaks nothing), then on the target."""
    e = env.unwrapped
    return (e.target if e.t >= e.go_step else np.zeros(e.pointer_dims)).astype(np.float32)
