"""LongHorizonSquare-v0: robosuite ``NutAssemblySquare`` (Panda) as a long-horizon memory task.

The square nut starts at a random place on the left or right half of the table (``y`` in
[0.04, 0.2] or [-0.2, -0.04], ``x`` in [-0.1, 0.1], handle turned toward the robot +- 45 deg). The robot
must, in this order:

1. put the nut on the **first peg** (robosuite's square peg ``peg1``, at y = +0.1, every episode);
2. come back to the **home pose** and rest there (end-effector within ``HOME_RADIUS`` of ``HOME``,
   every arm joint slower than ``HOME_STILL``);
3. take the nut off the first peg (its centre above the peg tops);
4. put it on the **target peg**: the peg farther from where the nut *started* (``peg1`` when the nut
   started on the right half, y < 0; the round ``peg2`` at y = -0.1 when it started on the left).

Success (``info["is_success"]``, the episode then terminates) is step 4 reached after 1-3 in order; the
reward is the fraction of the four steps done (``progress``: 0.25 once the nut is on the first peg, ...).
The nut coming to rest on a peg other than the one the current step asks for ends the episode as a
failure. Once the nut sits on the first peg, nothing in the observation depends on where it started,
so from step 2 on only a policy that remembers the first frames can choose the peg (a memory-less one
guesses: 1/2); ``tests/test_long_square.py`` checks that with a probe.

Why this rule: the published long-history Square reward asks for the first peg twice and never uses
the "farther peg" it computes, so its last step is Markovian; the paper's prose (the farther peg from
the initial location) is what makes the task need memory, and a fixed first peg keeps the first
placement from revealing the answer. Taking the nut off the first peg is part of both outcomes, so
the two answers differ only in where the nut goes, not in whether the robot moves.

Observation (``obs_type``): ``agent_pos`` = proprio (joint positions 7, joint velocities 7,
end-effector position 3 and rotation 6 (two columns of its matrix: no quaternion sign flips), gripper
fingers 2) and ``environment_state`` = the nut's position 3 and rotation 6, the handle's offset from the
end-effector 3 and the nut's rotation in the end-effector's frame 6; ``pixels_agent_pos`` gives
``pixels`` = {``agentview``, ``eye_in_hand``} RGB images and the same ``agent_pos``.

Actions (``action_mode``) drive robosuite's default Panda controller (OSC pose, delta input) at 20 Hz:

* ``delta``: the controller's own input, 3 position deltas and 3 axis-angle rotation deltas (world frame,
  each scaled from [-1, 1] to 5 cm / 0.5 rad) and the gripper (-1 open, 1 close);
* ``absolute``: the end-effector pose to move to, position 3 (world, m) and rotation 6 (two columns of its
  matrix), and the gripper. Each step turns it into the delta command from the current pose (a move beyond the
  controller's input range, 5 cm / 0.5 rad per axis and step, is shortened, keeping its direction). A chunk of absolute targets executed open loop does not add up the
  errors of its earlier steps, which a chunk of deltas does (Diffusion Policy's position-control finding).

The scripted expert speaks the delta command (``expert_action_space``); ``action_from_expert`` turns its
(noisy) command into this env's action, so both modes record the same motions.

robosuite (``pip install -e ".[robosuite]"``) is imported only when an env is constructed.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_vpwem.envs.task_args import check_obs_type

FPS = 20  # robosuite control_freq
# OSC pose delta input: an action of 1 moves the goal 5 cm / turns it 0.5 rad (robosuite's output_max).
POSITION_SCALE = 0.05
ROTATION_SCALE = 0.5
ACTION_MODES = ("delta", "absolute")
EPISODE_LENGTH = 500  # the published long-history Square horizon; the expert needs ~300-400 steps
# Peg centres (x, y) from robosuite's pegs_arena.xml: peg1 (square) and peg2 (round).
PEGS_XY = np.array([[0.23, 0.1], [0.23, -0.1]])
FIRST_PEG = 0
PEG_TOP_Z = 0.95  # peg centre z 0.85 + half height 0.1
NUT_CLEAR_Z = PEG_TOP_Z + 0.015  # nut centre above this: it is off every peg (its half height is 0.01)
# A table 0.6 m deep instead of 0.8 puts the robot's base 0.1 m nearer the pegs (robosuite places it at
# the table's edge): with the stock table the Panda cannot reach the nut's handle once it sits on the peg.
TABLE_FULL_SIZE = (0.6, 0.8, 0.05)
HOME = np.array([-0.1, 0.0, 1.1])
HOME_RADIUS = 0.05
# Joint speeds (rad/s) below which the arm rests at home. Resting there (not only passing by) also
# makes the arm's state at home independent of the way it came, so it cannot leak where the nut started.
HOME_STILL = 0.05
# Initial nut pose. x: the published range [-0.2, 0] shifted with the robot's base (0.1 m nearer), so the
# nut is as far from the robot as in the stock scene; |y| >= 0.04 keeps the farther peg unambiguous.
NUT_X_RANGE = (-0.1, 0.1)
NUT_Y_RANGE = (0.04, 0.2)
NUT_TABLE_Z = 0.83
NUT_YAW_SPREAD = np.pi / 4  # handle direction pi +- this (toward the robot)
JOINT_NOISE = 0.02  # robosuite's default initialisation noise on the arm joints, drawn from our RNG
SETTLE_STEPS = 5  # control steps with the gripper open after reset, so the nut rests on the table
CAMERAS = ("agentview", "robot0_eye_in_hand")

PROPRIO_NAMES = (
    [f"joint_pos_{i}" for i in range(7)]
    + [f"joint_vel_{i}" for i in range(7)]
    + ["eef_x", "eef_y", "eef_z"]
    + [f"eef_rot_{i}" for i in range(6)]
    + ["gripper_0", "gripper_1"]
)
# The nut's pose, then where it is relative to the gripper (robosuite's own object observation has a
# nut-to-eef pose too, there the nut's centre in the gripper frame): the handle minus the end-effector
# (world frame) and the nut's rotation in the end-effector's frame. Both are functions of poses already
# observed, but products of rotations and offsets that a small policy otherwise has to learn before it can
# grasp a 1 cm handle.
ENV_STATE_NAMES = (
    ["nut_x", "nut_y", "nut_z"]
    + [f"nut_rot_{i}" for i in range(6)]
    + ["handle_to_eef_x", "handle_to_eef_y", "handle_to_eef_z"]
    + [f"nut_rot_in_eef_{i}" for i in range(6)]
)
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]  # the delta command (also the expert's)
ABSOLUTE_ACTION_NAMES = ["x", "y", "z"] + [f"rot_{i}" for i in range(6)] + ["gripper"]
# Bounds of an absolute action: positions well outside the Panda's reach, rotation columns and the gripper.
ABSOLUTE_POSITION_BOUND = 2.0

# The task's steps in order (``LongHorizonSquare.stage`` indexes them; "done" is success).
STAGES = ("first_peg", "home", "lift", "target_peg", "done")


def camera_key(camera: str) -> str:
    """Observation / feature name of a robosuite camera: ``robot0_eye_in_hand`` -> ``eye_in_hand``."""
    return camera.removeprefix("robot0_")


def rotation_6d(matrix: np.ndarray) -> np.ndarray:
    """The first two columns of a rotation matrix, (3, 3) -> (6,): continuous, unlike quaternions."""
    return matrix[:, :2].T.reshape(6)


def rotation_from_6d(columns: np.ndarray, degenerate: np.ndarray | None = None) -> np.ndarray:
    """The rotation whose first two columns are nearest two (noisy) columns, (6,) -> (3, 3): Gram-Schmidt,
    third = cross. Columns that span no plane (a zero or two parallel ones) give ``degenerate`` (required then)."""
    first, second = columns[:3], columns[3:]
    first_norm = np.linalg.norm(first)
    if first_norm >= 1e-12:
        first = first / first_norm
        second = second - first @ second * first
    second_norm = np.linalg.norm(second)
    if first_norm < 1e-12 or second_norm < 1e-6:
        if degenerate is None:
            raise ValueError(f"rotation columns {columns} span no plane")
        return degenerate
    second = second / second_norm
    return np.stack([first, second, np.cross(first, second)], axis=1)


def _shortened(command: np.ndarray) -> np.ndarray:
    """A 3-vector command scaled into [-1, 1] as a whole: a long move keeps its direction (clipping each axis
    would bend it)."""
    return command / max(1.0, float(np.abs(command).max()))


def action_names(action_mode: str) -> list[str]:
    check_action_mode(action_mode)
    return list(ACTION_NAMES if action_mode == "delta" else ABSOLUTE_ACTION_NAMES)


def check_action_mode(action_mode: str) -> None:
    if action_mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")


def target_peg_for(nut_start_xy: np.ndarray) -> int:
    """The peg farther from where the nut started."""
    distances = np.linalg.norm(PEGS_XY - np.asarray(nut_start_xy)[:2], axis=1)
    return int(np.argmax(distances))


class LongHorizonSquare(gym.Env):
    """See the module docstring. ``reset(options={"side": +1 or -1})`` fixes the half the nut starts on."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        episode_length: int = EPISODE_LENGTH,
        obs_type: str = "agent_pos",
        render_mode: str | None = "rgb_array",
        observation_height: int = 84,
        observation_width: int = 84,
        action_mode: str = "delta",
    ):
        check_obs_type(obs_type)
        self.action_mode = action_mode
        if episode_length < 1:
            raise ValueError("episode_length must be >= 1")
        self.episode_length = episode_length
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.observation_height = observation_height
        self.observation_width = observation_width
        self.state_names = list(PROPRIO_NAMES)
        self.env_state_names = list(ENV_STATE_NAMES)
        self.action_names = action_names(action_mode)
        self.task = "LongHorizonSquare-v0"
        self.task_description = (
            "Put the square nut on the square peg, go home, then move it to the peg farther from where it started."
        )

        # Headless machines have no display; only effective if MuJoCo is not imported yet.
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            import robosuite
        except ImportError as error:
            raise ImportError(
                "--env.type=long_square needs robosuite: pip install -e '.[robosuite]' (robosuite 1.5.1, MuJoCo < 3.9)"
            ) from error

        pixels = obs_type == "pixels_agent_pos"
        self._sim_env = robosuite.make(
            "NutAssemblySquare",
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=pixels,
            use_camera_obs=pixels,
            camera_names=list(CAMERAS),
            camera_heights=observation_height,
            camera_widths=observation_width,
            control_freq=FPS,
            horizon=10**9,  # the episode length is ours
            ignore_done=True,
            hard_reset=False,
            table_full_size=TABLE_FULL_SIZE,  # reuse the compiled model: reset in ms instead of ~1.5 s
            initialization_noise=None,  # robosuite draws it from the global NumPy RNG; ours is seeded
        )
        model = self._sim_env.sim.model
        self._handle_site = model.site_name2id("SquareNut_handle_site")
        self._arm_qpos = list(self._sim_env.robots[0]._ref_joint_pos_indexes)
        self._arm_qvel = list(self._sim_env.robots[0]._ref_joint_vel_indexes)
        self._gripper_qpos = list(self._sim_env.robots[0]._ref_gripper_joint_pos_indexes["right"])
        self._eef_site = self._sim_env.robots[0].eef_site_id["right"]

        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (len(PROPRIO_NAMES),), np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (len(ENV_STATE_NAMES),), np.float32),
        }
        if pixels:
            del obs_spaces["environment_state"]
            image = spaces.Box(0, 255, (observation_height, observation_width, 3), np.uint8)
            obs_spaces["pixels"] = spaces.Dict({camera_key(c): image for c in CAMERAS})
        self.observation_space = spaces.Dict(obs_spaces)
        self.expert_action_space = spaces.Box(-1.0, 1.0, (len(ACTION_NAMES),), np.float32)
        if action_mode == "delta":
            self.action_space = self.expert_action_space
        else:
            high = np.r_[np.full(3, ABSOLUTE_POSITION_BOUND), np.ones(7)].astype(np.float32)
            self.action_space = spaces.Box(-high, high, dtype=np.float32)

        self.t = 0
        self.stage = 0
        self.nut_start_xy = np.zeros(2)
        self.target_peg = FIRST_PEG
        self.expert_state = None  # scratch space of the scripted expert, cleared at every reset
        self._renderer = None
        self._render_option = None

    # Privileged state, read by the scripted expert and tests.
    @property
    def sim(self):
        return self._sim_env.sim

    @property
    def nut_position(self) -> np.ndarray:
        return self.sim.data.body_xpos[self._sim_env.obj_body_id["SquareNut"]].copy()

    @property
    def nut_rotation(self) -> np.ndarray:
        return self.sim.data.body_xmat[self._sim_env.obj_body_id["SquareNut"]].reshape(3, 3).copy()

    @property
    def handle_position(self) -> np.ndarray:
        return self.sim.data.site_xpos[self._handle_site].copy()

    @property
    def eef_position(self) -> np.ndarray:
        return self.sim.data.site_xpos[self._eef_site].copy()

    @property
    def eef_rotation(self) -> np.ndarray:
        return self.sim.data.site_xmat[self._eef_site].reshape(3, 3).copy()

    @property
    def arm_joint_positions(self) -> np.ndarray:
        return self.sim.data.qpos[self._arm_qpos].copy()

    @property
    def stage_name(self) -> str:
        return STAGES[self.stage]

    @property
    def progress(self) -> float:
        """The reward: the fraction of the four steps done so far (1.0 exactly at success), so LeRobot's
        ``max_rewards`` per episode tells how far a failing policy got."""
        return self.stage / (len(STAGES) - 1)

    def resting_at_home(self) -> bool:
        """End-effector within HOME_RADIUS of HOME and every arm joint still."""
        return bool(
            np.linalg.norm(self.eef_position - HOME) < HOME_RADIUS
            and np.abs(self.sim.data.qvel[self._arm_qvel]).max() < HOME_STILL
        )

    def peg_under_nut(self) -> int | None:
        """The peg the nut rests on (robosuite's ``on_peg``: centre within 3 cm in x and y, low), or None."""
        nut = self.nut_position
        for peg in range(len(PEGS_XY)):
            if self._sim_env.on_peg(nut, peg):
                return peg
        return None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        sim_env = self._sim_env
        sim_env.reset()
        rng = self.np_random
        # Always draw every value, so forcing the side leaves the RNG stream (and later episodes) unchanged.
        drawn_side = 1 if rng.random() < 0.5 else -1
        side = int((options or {}).get("side", drawn_side))
        if side not in (1, -1):
            raise ValueError(f"options['side'] must be +1 (left, y > 0) or -1 (right), got {side}")
        x = rng.uniform(*NUT_X_RANGE)
        y = side * rng.uniform(*NUT_Y_RANGE)
        yaw = np.pi + rng.uniform(-NUT_YAW_SPREAD, NUT_YAW_SPREAD)
        joint_noise = rng.normal(0.0, JOINT_NOISE, size=len(self._arm_qpos))

        sim = self.sim
        sim.data.qpos[self._arm_qpos] += joint_noise
        half = yaw / 2
        sim.data.set_joint_qpos("SquareNut_joint0", np.array([x, y, NUT_TABLE_Z, np.cos(half), 0, 0, np.sin(half)]))
        sim.forward()
        # Delta OSC goals are relative to the current pose, so the moved joints need no controller reset.
        for _ in range(SETTLE_STEPS):
            raw = sim_env.step(self._open_hold_action())[0]
        self.nut_start_xy = np.array([x, y])
        self.target_peg = target_peg_for(self.nut_start_xy)
        self.t = 0
        self.stage = 0
        self.expert_state = None
        return self._obs(raw), {"is_success": False}

    def _open_hold_action(self) -> np.ndarray:
        action = np.zeros(len(ACTION_NAMES))
        action[-1] = -1.0
        return action

    def action_from_expert(self, command: np.ndarray) -> np.ndarray:
        """The expert's delta command (7,) as this env's action: itself, or (absolute) the pose it moves to."""
        if self.action_mode == "delta":
            return command
        from scipy.spatial.transform import Rotation  # a robosuite dependency, not a base one

        position = self.eef_position + POSITION_SCALE * command[:3]
        rotation = Rotation.from_rotvec(ROTATION_SCALE * command[3:6]).as_matrix() @ self.eef_rotation
        return np.r_[position, rotation_6d(rotation), command[6]].astype(np.float32)

    def _delta_command(self, action: np.ndarray) -> np.ndarray:
        """An absolute action (10,) as the controller's delta command (7,) from the current pose; rotation
        columns that span no plane keep the current rotation."""
        from scipy.spatial.transform import Rotation

        current = self.eef_rotation
        rotation = rotation_from_6d(action[3:9], degenerate=current) @ current.T
        return np.r_[
            _shortened((action[:3] - self.eef_position) / POSITION_SCALE),
            _shortened(Rotation.from_matrix(rotation).as_rotvec() / ROTATION_SCALE),
            action[9],
        ]

    def step(self, action):
        space = self.action_space
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(space.shape), space.low, space.high)
        if self.action_mode == "absolute":
            action = self._delta_command(action)
        raw = self._sim_env.step(action)[0]
        self.t += 1
        failed = self._advance_stage()
        success = self.stage_name == "done"
        terminated = success or failed
        truncated = not terminated and self.t >= self.episode_length
        info = {"is_success": success, "stage": self.stage_name}
        return self._obs(raw), self.progress, terminated, truncated, info

    def _advance_stage(self) -> bool:
        """Move through ``STAGES`` as the conditions are met; True when the nut rests on a wrong peg."""
        peg = self.peg_under_nut()
        stage = self.stage_name
        if stage == "first_peg" and peg == FIRST_PEG:
            self.stage += 1
        elif stage == "home" and self.resting_at_home() and peg == FIRST_PEG:
            self.stage += 1
        elif stage == "lift" and self.nut_position[2] > NUT_CLEAR_Z:
            self.stage += 1
        elif stage == "target_peg" and peg == self.target_peg:
            self.stage += 1
            return False
        wanted = {"first_peg": FIRST_PEG, "home": FIRST_PEG, "lift": FIRST_PEG, "target_peg": self.target_peg}
        return peg is not None and peg != wanted.get(self.stage_name, peg)

    def _obs(self, raw: dict) -> dict:
        data = self.sim.data
        proprio = np.concatenate(
            [
                data.qpos[self._arm_qpos],
                data.qvel[self._arm_qvel],
                self.eef_position,
                rotation_6d(self.eef_rotation),
                data.qpos[self._gripper_qpos],
            ]
        ).astype(np.float32)
        obs = {"agent_pos": proprio}
        if self.obs_type == "pixels_agent_pos":
            # robosuite renders OpenGL-style (bottom row first).
            obs["pixels"] = {camera_key(c): np.ascontiguousarray(raw[f"{c}_image"][::-1]) for c in CAMERAS}
        else:
            nut_rotation = self.nut_rotation
            obs["environment_state"] = np.concatenate(
                [
                    self.nut_position,
                    rotation_6d(nut_rotation),
                    self.handle_position - self.eef_position,
                    rotation_6d(self.eef_rotation.T @ nut_rotation),
                ]
            ).astype(np.float32)
        return obs

    def render(self):
        """The agentview camera (for LeRobot's eval videos, rendered every step of the first batch), from a
        MuJoCo renderer made on first use, without reflections, shadows and skybox (cheaper on llvmpipe)."""
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.sim.model._model, self.observation_height, self.observation_width)
            # Scene flags persist across update_scene calls: set once.
            for flag in (mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_SKYBOX):
                self._renderer.scene.flags[flag] = 0
            self._render_option = mujoco.MjvOption()
            self._render_option.geomgroup[0] = 0  # collision geoms: robosuite shows only the visual ones
        self._renderer.update_scene(self.sim.data._data, camera=CAMERAS[0], scene_option=self._render_option)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._sim_env.close()
