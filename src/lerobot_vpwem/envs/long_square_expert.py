"""Scripted privileged expert for LongHorizonSquare: waypoints closed on the nut's pose, tracked by OSC.

Two pick-and-place moves with a trip home in between. Each move: hover over the nut's handle with the
fingers across it, descend, close, lift above the peg tops while turning the handle toward the robot
(the Panda cannot reach the far pegs with the handle pointing away), carry until the nut's centre is
over the peg, lower while still correcting the nut's x/y, open, retreat upward. The phase and its step
count live in ``env.expert_state`` (the env clears it at reset); every waypoint is recomputed from the
current poses, so the relative action noise of ``NoisyExpert`` is corrected on the next step.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from lerobot_vpwem.envs.long_square import (
    FIRST_PEG,
    HOME,
    NUT_CLEAR_Z,
    PEG_TOP_Z,
    PEGS_XY,
    POSITION_SCALE,
    ROTATION_SCALE,
)

# OSC lags its goal by ~1 cm near the table's far edge; a gain above 1 commands past the waypoint to close it.
POSITION_GAIN = 2.0
CARRY_Z = NUT_CLEAR_Z + 0.04  # end-effector height while carrying (nut bottom ~3 cm above the peg tops)
RETREAT_Z = CARRY_Z + 0.05
HOVER = 0.08  # above the handle before descending
# The handle site is 5.4 cm from the nut's centre, 1 cm beyond the ring: about a finger pad's half width.
GRASP_OUTWARD = 0.01
GRASP_HEIGHT = 0.005  # fingertips this far above the handle's centre keep clear of the table
GRASP_STEPS = 8
RELEASE_STEPS = 10
PLACE_XY_TOLERANCE = 0.002  # nut centre over the peg before lowering (the round peg leaves 2.75 mm)
MAX_PHASE_STEPS = 80  # a phase that takes longer is retried from ON_TIMEOUT's phase (None: the next one)
ON_TIMEOUT = {"hover": "hover", "descend": "hover", "lift": "hover", "carry": "hover", "lower": "carry",
              "release": None, "retreat": None}
HOLDING = ("lift", "carry", "lower")  # phases with the nut in the gripper
DROPPED = 0.03  # handle farther than this from the fingertips while holding: the grasp failed
MOVE = ("hover", "descend", "grasp", "lift", "carry", "lower", "release", "retreat")
# The whole script: (phase, move index: 0 = to the first peg, 1 = to the target peg; None for home).
SCRIPT = [(p, 0) for p in MOVE] + [("home", None)] + [(p, 1) for p in MOVE] + [("hold", None)]
# Wrist (joint 7) angle change per unit of end-effector yaw for the downward-pointing Panda gripper.
WRIST_PER_YAW = -1.0


@dataclass
class ExpertState:
    index: int = 0  # position in SCRIPT
    steps: int = 0  # steps spent in this phase
    grasp_yaw: float = 0.0  # end-effector yaw chosen when the hover phase starts
    anchor: np.ndarray | None = None  # end-effector position held while the gripper closes / opens


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    return (angle + period / 2) % period - period / 2


def _yaw(rotation: np.ndarray) -> float:
    """Heading of the end-effector's x axis (the fingers close along it)."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def _down_rotation(yaw: float) -> np.ndarray:
    """Gripper pointing straight down, x axis at ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def _rotation_action(current: np.ndarray, goal: np.ndarray, gain: float = 2.0) -> np.ndarray:
    """Axis-angle (world frame) from ``current`` to ``goal``, as OSC delta actions."""
    delta = goal @ current.T
    angle = np.arccos(np.clip((np.trace(delta) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0], delta[1, 0] - delta[0, 1]])
    axis /= max(np.linalg.norm(axis), 1e-9)
    return np.clip(gain * angle * axis / ROTATION_SCALE, -1.0, 1.0)


def _handle_yaw(e) -> float:
    offset = e.handle_position - e.nut_position
    return float(np.arctan2(offset[1], offset[0]))


def _grasp_point(e) -> np.ndarray:
    """On the handle, GRASP_OUTWARD beyond its site, so the finger pads clear the nut's ring."""
    yaw = _handle_yaw(e)
    return e.handle_position + GRASP_OUTWARD * np.array([np.cos(yaw), np.sin(yaw), 0.0])


def _grasp_yaw(e) -> float:
    """Fingers across the handle; of the two equivalent headings, the one keeping the wrist nearer 0."""
    eef_yaw = _yaw(e.eef_rotation)
    wrist = e.arm_joint_positions[-1]
    base = _handle_yaw(e) + np.pi / 2
    candidates = [eef_yaw + _wrap(base - eef_yaw + k * np.pi) for k in (-1, 0, 1)]
    return min(candidates, key=lambda yaw: abs(wrist + WRIST_PER_YAW * (yaw - eef_yaw)))


def long_square_expert(env: gym.Env) -> np.ndarray:
    """Clean expert command (the OSC delta input, in either ``action_mode``) for the current step of a
    (possibly wrapped) ``LongHorizonSquare`` env."""
    e = env.unwrapped
    if e.expert_state is None:
        e.expert_state = ExpertState(grasp_yaw=_grasp_yaw(e))
    state = e.expert_state
    while True:
        phase, move = SCRIPT[state.index]
        if phase in HOLDING and np.linalg.norm(_grasp_point(e) - e.eef_position) > DROPPED:
            _enter(e, state, SCRIPT.index(("hover", move)))  # the nut slipped: grasp it again
            continue
        target, yaw, gripper, done = _phase_goal(e, state, phase, move)
        if not done or phase == "hold":
            break
        _enter(e, state, state.index + 1)
    if state.steps >= MAX_PHASE_STEPS and phase in ON_TIMEOUT:
        retry = ON_TIMEOUT[phase]
        _enter(e, state, state.index + 1 if retry is None else SCRIPT.index((retry, move)))
        phase = SCRIPT[state.index][0]
        target, yaw, gripper, _ = _phase_goal(e, state, phase, move)
    state.steps += 1

    eef = e.eef_position
    speed = 0.5 if phase == "lower" else 1.0
    action = np.zeros(7)
    action[:3] = np.clip(POSITION_GAIN * (target - eef) / POSITION_SCALE, -speed, speed)
    action[3:6] = _rotation_action(e.eef_rotation, _down_rotation(yaw))
    action[6] = gripper
    return action.astype(np.float32)


def _enter(e, state: ExpertState, index: int) -> None:
    state.index, state.steps = index, 0
    state.anchor = e.eef_position
    if SCRIPT[index][0] == "hover":
        state.grasp_yaw = _grasp_yaw(e)


def _phase_goal(e, state: ExpertState, phase: str, move: int | None) -> tuple[np.ndarray, float, float, bool]:
    """(end-effector target, yaw, gripper command, phase finished) for the current step."""
    eef, nut = e.eef_position, e.nut_position
    handle = _grasp_point(e)
    eef_yaw = _yaw(e.eef_rotation)
    peg = PEGS_XY[FIRST_PEG if move == 0 else e.target_peg]
    # Turn the handle toward the robot (heading pi) while the nut is held, at most 0.3 rad per step.
    turn = eef_yaw + float(np.clip(_wrap(np.pi - _handle_yaw(e)), -0.3, 0.3))
    over_peg = np.r_[eef[:2] + peg - nut[:2], CARRY_Z]
    open_, close = -1.0, 1.0
    if phase == "hover":
        target = handle + [0.0, 0.0, HOVER]
        aligned = abs(_wrap(state.grasp_yaw - eef_yaw)) < 0.05
        return target, state.grasp_yaw, open_, bool(np.linalg.norm(target - eef) < 0.01 and aligned)
    if phase == "descend":
        target = handle + [0.0, 0.0, GRASP_HEIGHT]
        error = target - eef
        return target, state.grasp_yaw, open_, bool(np.linalg.norm(error[:2]) < 0.007 and abs(error[2]) < 0.015)
    if phase == "grasp":
        return state.anchor, state.grasp_yaw, close, state.steps >= GRASP_STEPS
    if phase == "lift":
        return np.r_[eef[:2], CARRY_Z], turn, close, bool(eef[2] > CARRY_Z - 0.01)
    if phase == "carry":
        centred = np.linalg.norm(peg - nut[:2]) < PLACE_XY_TOLERANCE and np.cos(_handle_yaw(e)) < -0.99
        return over_peg, turn, close, bool(centred)
    if phase == "lower":
        # Near the peg top, hold the height until the nut's centre is over the peg (else it jams there).
        near_top = nut[2] < PEG_TOP_Z + 0.03
        off_centre = np.linalg.norm(peg - nut[:2]) > PLACE_XY_TOLERANCE
        target = np.r_[over_peg[:2], eef[2] - (0.0 if near_top and off_centre else 0.02)]
        return target, turn, close, bool(e.peg_under_nut() is not None)
    if phase == "release":
        return state.anchor, eef_yaw, open_, state.steps >= RELEASE_STEPS
    if phase == "retreat":
        return np.r_[eef[:2], RETREAT_Z], eef_yaw, open_, bool(eef[2] > RETREAT_Z - 0.01)
    if phase == "home":
        return HOME, eef_yaw, open_, e.stage_name != "home"  # keeps its heading: no wrist limit
    return eef, eef_yaw, open_, False  # hold
