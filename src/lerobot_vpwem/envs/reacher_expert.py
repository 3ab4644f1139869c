"""Scripted privileged expert for ReacherMemory: joint PD to a fixed pose, then to an analytic IK solution.

Before ``go_step`` the expert servos the arm to its own initial pose, so its motion (and hence every
observation up to ``go_step``) is a function of the arm's initial state alone and leaks nothing about
the target. From ``go_step`` on it servos to the 2-link IK solution for the privileged target.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

# Reacher's joints see ~200 * ctrl of torque against ~1 unit of armature inertia and unit damping;
# these gains give a slightly under-damped response that settles well within the 35-step reach phase.
KP = 1.0
KD = 0.1


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def two_link_ik(target_xy: np.ndarray, link_lengths: tuple[float, float], near: np.ndarray) -> np.ndarray:
    """Joint angles placing the fingertip at ``target_xy``: the elbow solution closest to ``near``.

    The shoulder angle is unwrapped to lie within pi of ``near[0]`` (the shoulder joint is unlimited),
    so the PD controller takes the short way round.
    """
    l1, l2 = link_lengths
    x, y = float(target_xy[0]), float(target_xy[1])
    cos_elbow = np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
    best, best_cost = None, np.inf
    for elbow in (np.arccos(cos_elbow), -np.arccos(cos_elbow)):
        shoulder = np.arctan2(y, x) - np.arctan2(l2 * np.sin(elbow), l1 + l2 * np.cos(elbow))
        q = np.array([near[0] + _wrap(shoulder - near[0]), elbow])
        cost = np.abs(q - near).sum()
        if cost < best_cost:
            best, best_cost = q, cost
    return best


def joint_pd(q: np.ndarray, qd: np.ndarray, q_goal: np.ndarray) -> np.ndarray:
    """PD torque command, clipped to Reacher's [-1, 1] action bounds."""
    return np.clip(KP * (q_goal - q) - KD * qd, -1.0, 1.0).astype(np.float32)


def reacher_memory_expert(env: gym.Env) -> np.ndarray:
    """Clean expert action for the current step of a (possibly wrapped) ``ReacherMemory`` env."""
    e = env.unwrapped
    if e.t < e.go_step:
        goal = e.home_qpos
    else:
        # IK relative to the fixed home pose, so the chosen elbow branch never flips mid-reach.
        goal = two_link_ik(e.target_xy, e.link_lengths, near=e.home_qpos)
    return joint_pd(e.joint_pos, e.joint_vel, goal)
