"""ReacherMemory-v0: gymnasium's MuJoCo Reacher-v5 with a discrete target that is only cued briefly.

The target is one of ``n_targets`` fixed points on a circle. It appears in the observation (and in
rendered pixels) only while ``t < cue_steps``; afterwards its slots read zero and its geom is made
transparent, so both state and pixel observations are non-Markovian. Nothing else in the
observation depends on the target, and the expert holds the arm still until ``go_step``, so the
only way to know where to reach is to remember the cue.

MuJoCo is imported only when an env is constructed, which keeps ``import lerobot_vpwem.envs`` cheap.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_vpwem.envs.task_args import check_cue_then_go, check_obs_type

# Reacher-v5 steps 2 MuJoCo frames of 0.01 s, i.e. dt = 0.02 s.
FPS = 50
STATE_NAMES = [
    "cos_q0",
    "cos_q1",
    "sin_q0",
    "sin_q1",
    "qvel0",
    "qvel1",
    "fingertip_x",
    "fingertip_y",
    "target_x",
    "target_y",
    "target_visible",
    "time",
]
# A fixed top-down camera over the arm's reach. Reacher-v5's default camera tracks the world's
# subtree centre of mass, which includes the target body, so its framing would leak the target.
CAMERA_CONFIG = {"distance": 0.6, "elevation": -90.0, "azimuth": 90.0, "lookat": np.zeros(3)}
# Reacher's target marker (radius 9 mm) is about one pixel at 64x64; this matches the success radius.
TARGET_MARKER_RADIUS = 0.02


def target_positions(n_targets: int, radius: float) -> np.ndarray:
    """Targets on a circle, starting at 90 deg (3 targets: 90, 210, 330 deg), shape (n_targets, 2)."""
    angles = np.pi / 2 + 2 * np.pi * np.arange(n_targets) / n_targets
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


class ReacherMemory(gym.Env):
    """Cue-masked Reacher; see the module docstring. ``reset(options={"target": k})`` fixes the target."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        n_targets: int = 3,
        target_radius: float = 0.15,
        cue_steps: int = 5,
        go_step: int = 15,
        episode_length: int = 50,
        success_threshold: float = 0.03,
        obs_type: str = "agent_pos",
        render_mode: str | None = "rgb_array",
        observation_height: int = 64,
        observation_width: int = 64,
    ):
        check_obs_type(obs_type)
        check_cue_then_go(cue_steps, go_step, episode_length, n_targets, "n_targets")
        self.n_targets = n_targets
        self.cue_steps = cue_steps
        self.go_step = go_step
        self.episode_length = episode_length
        self.success_threshold = success_threshold
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.targets = target_positions(n_targets, target_radius)
        self.state_names = list(STATE_NAMES)
        self.action_names = ["torque_q0", "torque_q1"]
        self.task = "ReacherMemory-v0"
        self.task_description = "Remember where the target was shown and reach it after the go step."

        # Headless machines have no display for GLFW; only effective if MuJoCo is not imported yet.
        os.environ.setdefault("MUJOCO_GL", "egl")
        from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv

        # The renderer is created lazily on the first render, so state mode never opens a GL context.
        self._sim = ReacherEnv(
            render_mode="rgb_array",
            width=observation_width,
            height=observation_height,
            default_camera_config=CAMERA_CONFIG,
        )
        model = self._sim.model
        self._target_geom = model.geom("target").id
        # Visual only: the target geom has no contacts and its body never moves within an episode.
        model.geom_size[self._target_geom, 0] = TARGET_MARKER_RADIUS
        self._target_alpha = float(model.geom_rgba[self._target_geom, 3])
        self.link_lengths = (float(model.body("body1").pos[0]), float(model.body("fingertip").pos[0]))

        obs_spaces = {"agent_pos": spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), np.float32)}
        if obs_type == "pixels_agent_pos":
            obs_spaces["pixels"] = spaces.Box(0, 255, (observation_height, observation_width, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

        self.t = 0
        self.target_index = 0
        self.home_qpos = np.zeros(2)

    # Privileged state, read by the scripted expert and tests.
    @property
    def target_xy(self) -> np.ndarray:
        return self.targets[self.target_index]

    @property
    def joint_pos(self) -> np.ndarray:
        return self._sim.data.qpos[:2].copy()

    @property
    def joint_vel(self) -> np.ndarray:
        return self._sim.data.qvel[:2].copy()

    @property
    def fingertip_xy(self) -> np.ndarray:
        return self._sim.data.body("fingertip").xpos[:2].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import mujoco

        super().reset(seed=seed)
        sim = self._sim
        mujoco.mj_resetData(sim.model, sim.data)
        qpos = sim.init_qpos.copy()
        qvel = sim.init_qvel.copy()
        # Same random arm pose as Reacher-v5; drawn before the target so it does not depend on it.
        qpos[:2] += self.np_random.uniform(-0.1, 0.1, size=2)
        qvel[:2] += self.np_random.uniform(-0.005, 0.005, size=2)
        # Always draw, so a forced target leaves the RNG stream (and thus later episodes) unchanged.
        drawn = int(self.np_random.integers(self.n_targets))
        self.target_index = int((options or {}).get("target", drawn))
        qpos[2:] = self.target_xy
        qvel[2:] = 0.0
        sim.set_state(qpos, qvel)
        self.home_qpos = qpos[:2].copy()
        self.t = 0
        self._set_target_visible(True)
        return self._obs(), {"is_success": False}

    def step(self, action):
        self._sim.do_simulation(np.asarray(action, dtype=np.float64).reshape(2), self._sim.frame_skip)
        self.t += 1
        if self.t >= self.cue_steps:
            self._set_target_visible(False)
        # The env ends the episode itself: the last step is a true terminal state where success is decided.
        terminated = self.t >= self.episode_length
        distance = float(np.linalg.norm(self.fingertip_xy - self.target_xy))
        success = bool(terminated and distance < self.success_threshold)
        return self._obs(), float(success), terminated, False, {"is_success": success}

    def _set_target_visible(self, visible: bool) -> None:
        self._sim.model.geom_rgba[self._target_geom, 3] = self._target_alpha if visible else 0.0

    def _obs(self) -> dict[str, np.ndarray]:
        q = self._sim.data.qpos[:2]
        visible = self.t < self.cue_steps
        target = self.target_xy if visible else np.zeros(2)
        state = np.concatenate(
            [
                np.cos(q),
                np.sin(q),
                self._sim.data.qvel[:2],
                self.fingertip_xy,
                target,
                [float(visible)],
                [self.t / self.episode_length],
            ]
        ).astype(np.float32)
        obs = {"agent_pos": state}
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = np.ascontiguousarray(self._sim.render())
        return obs

    def render(self):
        if self.render_mode == "rgb_array":
            return np.ascontiguousarray(self._sim.render())
        return None

    def close(self):
        self._sim.close()
