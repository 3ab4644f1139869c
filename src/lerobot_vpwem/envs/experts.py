"""Scripted experts by env type, and relative action noise for more diverse demonstrations.

Noise is scaled by the magnitude of the clean action: plain Gaussian noise keeps an
arm from ever coming to rest on its goal, whereas relative noise vanishes as the expert settles.
An expert returns a motion command; an env whose policy action is something else (Long-Horizon Square's
``action_mode="absolute"`` poses) declares the command's ``expert_action_space`` and converts the noisy
command with ``action_from_expert``, so the noise stays relative to the motion, not to a position.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from lerobot_vpwem.envs.cue_recall import cue_recall_expert
from lerobot_vpwem.envs.long_square_expert import long_square_expert
from lerobot_vpwem.envs.mikasa_expert import mikasa_expert
from lerobot_vpwem.envs.reacher_expert import reacher_memory_expert

Expert = Callable[[gym.Env], np.ndarray]

EXPERTS: dict[str, Expert] = {
    "cue_recall": cue_recall_expert,
    "reacher_memory": reacher_memory_expert,
    "mikasa": mikasa_expert,
    "long_square": long_square_expert,
}
# CueRecall is judged on a single final position, so it is collected clean by default.
DEFAULT_NOISE: dict[str, float] = {"cue_recall": 0.0, "reacher_memory": 0.1, "mikasa": 0.1, "long_square": 0.1}


class NoisyExpert:
    """Wrap a clean expert: ``a + noise * |a| * N(0, 1)``, clipped to the command's space, then (where the env
    converts commands) the env's action. ``env.unwrapped`` declares both: a wrapper that changed the action
    space would be bypassed."""

    def __init__(self, expert: Expert, noise: float, seed: int | None = None):
        self.expert = expert
        self.noise = noise
        self.rng = np.random.default_rng(seed)

    def __call__(self, env: gym.Env) -> np.ndarray:
        command = self.expert(env)
        noisy = command + self.noise * np.abs(command) * self.rng.standard_normal(command.shape)
        task = env.unwrapped
        space = getattr(task, "expert_action_space", env.action_space)
        noisy = np.clip(noisy, space.low, space.high)
        if hasattr(task, "action_from_expert"):
            noisy = task.action_from_expert(noisy)
        return noisy.astype(np.float32)
