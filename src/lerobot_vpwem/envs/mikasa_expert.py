"""Scripted privileged expert for MIKASA ``RememberColor*-VLA`` (it reads the cued colour from the env).

During the cue and empty phases it commands zero motion (gripper closed), so its own movement, and
hence every observation up to the moment the cubes reappear, leaks nothing about the cued colour.
Afterwards it drives the TCP to a point ``HOVER`` above the cued cube's centre with a clipped
proportional controller, approaching from above: while the horizontal distance exceeds ``NEAR_XY`` the
goal height is kept at least ``CLEARANCE`` above the cube so the closed fingers do not sweep other cubes.
The gripper stays closed (-1) throughout.

It reads only the privileged properties of :class:`lerobot_vpwem.envs.mikasa.MikasaRememberColor`, so
this module does not import ManiSkill.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

HOVER = 0.03  # goal: TCP 3 cm above the cube centre (the cube's half size is 2 cm)
CLEARANCE = 0.08  # minimum height above the cube while still far away horizontally
NEAR_XY = 0.04
GAIN_DISTANCE = 0.1  # full-scale action (1.0) at 10 cm of error; pd_ee_delta_pos clips to [-1, 1]
GRIPPER_CLOSED = -1.0


def approach_action(tcp: np.ndarray, cube: np.ndarray) -> np.ndarray:
    """Clipped proportional action moving ``tcp`` to above ``cube`` from above; gripper closed."""
    goal = np.asarray(cube, dtype=np.float64) + np.array([0.0, 0.0, HOVER])
    if np.linalg.norm(goal[:2] - tcp[:2]) > NEAR_XY:
        goal[2] = max(goal[2], cube[2] + CLEARANCE)
    delta = np.clip((goal - tcp) / GAIN_DISTANCE, -1.0, 1.0)
    return np.append(delta, GRIPPER_CLOSED).astype(np.float32)


def hold_action() -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, GRIPPER_CLOSED], dtype=np.float32)


def mikasa_expert(env: gym.Env) -> np.ndarray:
    """Clean expert action for the current step of a (possibly wrapped) ``MikasaRememberColor`` env."""
    e = env.unwrapped
    if e.t < e.manipulation_start:
        return hold_action()
    return approach_action(e.tcp_position, e.target_position)


def wrong_cube_expert(env: gym.Env, offset: int = 1) -> np.ndarray:
    """The same controller aimed at cube ``(target + offset) % n``: a policy that remembered wrongly."""
    e = env.unwrapped
    if e.t < e.manipulation_start:
        return hold_action()
    wrong = (e.target_index + offset) % e.n_colours
    return approach_action(e.tcp_position, e.home_positions()[wrong])
