"""MIKASA-Robo ``RememberColor*-VLA-v0`` (ManiSkill3) as a LeRobot env with a NON-privileged observation.

A cube of the cued colour is shown at the centre of the table for the cue phase, then nothing is
shown for the empty phase, then all ``n`` cubes reappear at shuffled positions and the Panda arm must
come to rest touching the cube of the cued colour. Tasks (``task=``):

* ``RememberColor{3,5,9}-VLA-v0``: cue 1-5 steps, gap 1-5 steps, 25 steps per episode.
* ``RememberColor{3,5,9}-Long-VLA-v0``: cue 10-100 steps (100 for 5 and 9 colours), gap 50-450, 600 steps.
* ``cue_steps`` / ``empty_steps`` fix either phase length (e.g. cue 3, gap 30/100/300): we subclass the
  task's class with ``CUE_PHASE_STEPS`` / ``EMPTY_PHASE_STEPS`` set and register it with ManiSkill's
  ``register_env``. The episode then lasts ``cue + gap + MANIPULATION_STEPS`` unless ``episode_length``
  is given.

One deviation from stock MIKASA: the cubes reappear upright. MIKASA restores only their positions,
and while hidden the cued cube (parked at (0, 0, 1000)) collides with and rotates hidden cubes whose
layout position is near the centre, so the cubes' orientation and later settling (~5e-5 m) would
depend on the answer.

The RL-layout ``RememberColor*-v0`` tasks are refused: on CPU physics their cubes never come back after
the empty phase (they are restored to their hidden pose at z = 1000 and stay there).

Observation (``obs_type``):

* ``agent_pos``: ``agent_pos`` = proprio (qpos 9, qvel 9, TCP pose 7) and ``environment_state`` = for
  each cube in colour-index order ``position * visible`` (3) and ``visible`` (1), where visible means
  "not parked at z = 1000", so hidden cubes read as zero. During the cue only the cued cube is visible
  (at the centre), during the gap none, afterwards all: after the cue no observation depends on the
  answer. MIKASA's own ``state`` mode appends ``oracle_info`` (the answer) and is never used here.
  ``cube_frame="tcp"`` gives each cube's position relative to the TCP (cube - TCP) instead of in the world
  frame: the delta-position action toward the chosen cube is then that cube's record, scaled, with no
  subtraction of the proprio's TCP position left for the policy to learn.
  ``cue_visible=True`` (the Markovian upper bound of a memory benchmark) appends the cued colour as a
  one-hot (``cue_k``) to every observation.
* ``pixels_agent_pos``: ``pixels`` = RGB of the base camera (HWC uint8) and the same proprio ``agent_pos``.

``info["is_success"]`` uses a strict rule (MIKASA's own, below, also counts an arm that rested on the cued
cube once and then moved on to another): at the last step the arm rests
(MIKASA's ``is_robot_static(0.2)``) within ``GOAL_THRESH`` (5 cm) of the cued cube, and it never rested
within that distance of another cube before. ``info["mikasa_success"]`` is MIKASA's own rule: the arm
rested on the cued cube at some step. Episodes end (``terminated``) at the last step.

Determinism: ``reset(seed=s)`` fixes the episode (layout, answer, phase lengths, arm noise) and the
physics bit for bit, whatever ran before (the scene is rebuilt at every reset); unseeded resets continue
the env's own seeded stream.

ManiSkill (``import mani_skill`` takes ~5 s) is imported only when an env is constructed.
"""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_vpwem.envs.task_args import check_obs_type

# ManiSkill's Panda tasks control at 20 Hz (sim at 100 Hz).
FPS = 20
# Steps after the cubes reappear for custom phase lengths; the expert rests on its cube within ~12.
MANIPULATION_STEPS = 20
GOAL_THRESH = 0.05  # RememberColorVLABaseEnv.GOAL_THRESH
STATIC_THRESH = 0.2  # RememberColorVLABaseEnv.evaluate: agent.is_static(0.2)
HIDDEN_Z = 10.0  # hidden cubes are parked at z = 1000
ROBOT_UIDS = "panda"  # base camera only; panda_wristcam would add a (slow) wrist camera
CONTROL_MODE = "pd_ee_delta_pos"
SIM_BACKEND = "physx_cpu"

_VLA_TASK = re.compile(r"^RememberColor(3|5|9)(-Long)?-VLA-v0$")
_RL_TASK = re.compile(r"^RememberColor(\d+)-v0$")
# (cue phase, empty phase, episode length) of the stock tasks, from remember_color_vla.py.
_STOCK_PHASES = {
    (3, False): ((1, 5), (1, 5), 25),
    (5, False): ((1, 5), (1, 5), 25),
    (9, False): ((1, 5), (1, 5), 25),
    (3, True): ((10, 100), (50, 450), 600),
    (5, True): ((100, 100), (50, 450), 600),
    (9, True): ((100, 100), (50, 450), 600),
}
TASKS = tuple(f"RememberColor{n}{'-Long' if long else ''}-VLA-v0" for (n, long) in _STOCK_PHASES)

PROPRIO_NAMES = (
    [f"qpos_{i}" for i in range(9)]
    + [f"qvel_{i}" for i in range(9)]
    + ["tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz"]
)
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]


def parse_task(task: str) -> tuple[int, bool]:
    """``(n_colours, long)`` of a supported task name; a clear error for the broken RL variant."""
    match = _VLA_TASK.match(task or "")
    if match:
        return int(match.group(1)), match.group(2) is not None
    rl = _RL_TASK.match(task or "")
    if rl:
        raise ValueError(
            f"{task!r} (MIKASA's RL layout) is broken on CPU physics: after the empty phase its cubes are "
            f"'restored' to their hidden pose and never come back. Use 'RememberColor{rl.group(1)}-VLA-v0' "
            "(or its -Long- variant, or cue_steps/empty_steps for custom delays) instead."
        )
    raise ValueError(f"unsupported MIKASA task {task!r}; expected one of {TASKS}")


CUBE_FEATURES = ("x", "y", "z", "visible")  # one cube's record in ``environment_state``
# The frame of the cube positions in ``environment_state`` -> the names of one cube's record.
CUBE_FRAMES = {"world": CUBE_FEATURES, "tcp": ("dx_tcp", "dy_tcp", "dz_tcp", "visible")}


def env_state_names(n_colours: int, cue_visible: bool = False, cube_frame: str = "world") -> list[str]:
    cubes = [f"cube{k}_{f}" for k in range(n_colours) for f in CUBE_FRAMES[cube_frame]]
    return cubes + ([f"cue_{k}" for k in range(n_colours)] if cue_visible else [])


def check_cube_frame(cube_frame: str, obs_type: str) -> None:
    if cube_frame not in CUBE_FRAMES:
        raise ValueError(f"cube_frame={cube_frame!r}: choose one of {sorted(CUBE_FRAMES)}")
    if cube_frame != "world" and obs_type != "agent_pos":
        raise ValueError(f"cube_frame={cube_frame!r} sets the state's cube features: use obs_type='agent_pos'")


def check_cue_visible(cue_visible: bool, obs_type: str) -> None:
    if cue_visible and obs_type != "agent_pos":
        raise ValueError("cue_visible (the Markovian upper bound) adds state features: use obs_type='agent_pos'")


def resolve_phases(
    task: str, cue_steps: int | None = None, empty_steps: int | None = None, episode_length: int | None = None
) -> tuple[tuple[int, int], tuple[int, int], int]:
    """Cue range, empty range and episode length for a task and optional fixed phase lengths."""
    n, long = parse_task(task)
    cue, empty, length = _STOCK_PHASES[(n, long)]
    if cue_steps is not None:
        cue = (int(cue_steps), int(cue_steps))
    if empty_steps is not None:
        empty = (int(empty_steps), int(empty_steps))
    if cue[0] < 1 or empty[0] < 1:
        raise ValueError("cue_steps and empty_steps must be >= 1")
    if episode_length is None:
        custom = cue_steps is not None or empty_steps is not None
        episode_length = cue[1] + empty[1] + MANIPULATION_STEPS if custom else length
    if episode_length <= cue[1] + empty[1]:
        raise ValueError(f"episode_length {episode_length} leaves no step after cue {cue} + gap {empty}")
    return cue, empty, int(episode_length)


def _maniskill_env_id(task: str, cue: tuple[int, int], empty: tuple[int, int], episode_length: int) -> str:
    """Register (once) a subclass of the task's class with these phases, and return its ManiSkill id.

    The subclass also accepts ``reset(options={"target": k})`` to fix the cued colour (for tests): it is
    applied after the parent has drawn everything, so the layout and the RNG stream do not change. And it
    makes the cubes reappear upright (see ``evaluate``), the one change to MIKASA's dynamics.
    """
    import mikasa_robo_suite.vla.memory_envs.remember_color_vla  # noqa: F401  (registers the stock tasks)
    import torch
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    uid = f"VPWEM-{task.removesuffix('-VLA-v0')}-Cue{cue[0]}to{cue[1]}-Gap{empty[0]}to{empty[1]}-T{episode_length}-v0"
    if uid not in REGISTERED_ENVS:
        base = REGISTERED_ENVS[task].cls

        def _initialize_episode(self, env_idx, options):
            base._initialize_episode(self, env_idx, options)
            target = (options or {}).get("target")
            if target is not None:
                if not 0 <= int(target) < self.COLORS:
                    raise ValueError(f"target must be in [0, {self.COLORS}), got {target}")
                self.true_color_indices[:] = int(target)
                self.oracle_info = self.true_color_indices

        def evaluate(self):
            info = base.evaluate(self)
            # MIKASA restores only the cubes' positions when they reappear. While hidden, the cued cube is
            # parked at (0, 0, 1000), where it collides with (and rotates) any hidden cube whose layout
            # position is near the centre; which cubes get rotated thus depends on the answer. Restore the
            # upright orientation they were placed with too, so the post-cue state does not.
            appeared = self.elapsed_steps.to(torch.int64) == self.cue_steps_per_env + self.empty_steps_per_env
            if bool(appeared.any()):
                for cube in self.cubes.values():
                    pose = cube.pose.raw_pose.clone()
                    pose[appeared, 3:] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=pose.dtype)
                    cube.pose = pose
            return info

        cls = type(
            uid.replace("-", "_"),
            (base,),
            {
                "CUE_PHASE_STEPS": list(cue),
                "EMPTY_PHASE_STEPS": list(empty),
                "_initialize_episode": _initialize_episode,
                "evaluate": evaluate,
                "__module__": __name__,
            },
        )
        register_env(uid, max_episode_steps=episode_length)(cls)
    return uid


class MikasaRememberColor(gym.Env):
    """LeRobot-facing wrapper around one ManiSkill ``RememberColor*-VLA`` env; see the module docstring.

    ``reset(options={"target": k})`` fixes the cued colour. Privileged state for the expert and tests is
    exposed as properties (``target_index``, ``target_position``, ``tcp_position``, ...).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str = "RememberColor3-VLA-v0",
        obs_type: str = "agent_pos",
        cue_steps: int | None = None,
        empty_steps: int | None = None,
        episode_length: int | None = None,
        render_mode: str | None = "rgb_array",
        observation_height: int = 128,
        observation_width: int = 128,
        cue_visible: bool = False,
        cube_frame: str = "world",
    ):
        check_obs_type(obs_type)
        check_cue_visible(cue_visible, obs_type)
        check_cube_frame(cube_frame, obs_type)
        self.n_colours, _ = parse_task(task)
        self.cue_visible = cue_visible
        self.cube_frame = cube_frame
        self.cue_range, self.empty_range, self.episode_length = resolve_phases(
            task, cue_steps, empty_steps, episode_length
        )
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.task = task
        self.state_names = list(PROPRIO_NAMES)
        self.env_state_names = env_state_names(self.n_colours, cue_visible, cube_frame)
        self.action_names = list(ACTION_NAMES)

        from lerobot_vpwem.envs.vulkan import configure_vulkan

        configure_vulkan()  # before SAPIEN creates its render system
        import mani_skill.envs  # noqa: F401
        import torch

        self._torch = torch
        ms_id = _maniskill_env_id(task, self.cue_range, self.empty_range, self.episode_length)
        kwargs = {}
        if obs_type == "pixels_agent_pos":
            kwargs["sensor_configs"] = {"width": observation_width, "height": observation_height}
        self._env = gym.make(
            ms_id,
            num_envs=1,
            sim_backend=SIM_BACKEND,
            render_backend="gpu" if torch.cuda.is_available() else "cpu",
            obs_mode="rgb" if obs_type == "pixels_agent_pos" else "none",
            reward_mode="none",
            # Rebuild the PhysX scene at every reset (+0.2 s): PhysX keeps contact state across
            # ManiSkill's in-place resets, so without this an episode's contacts (and everything after
            # them) depend on the episodes run before it; with it an episode is a function of its seed.
            reconfiguration_freq=1,
            robot_uids=ROBOT_UIDS,
            control_mode=CONTROL_MODE,
            render_mode="rgb_array" if render_mode == "rgb_array" else None,
            human_render_camera_configs={"width": 256, "height": 256, "shader_pack": "minimal"},
            **kwargs,
        )
        # gymnasium 1.x wrappers do not forward attributes: always go through the unwrapped env.
        self._ms = self._env.unwrapped
        self.task_description = self._ms.LANGUAGE_INSTRUCTION

        obs_spaces = {"agent_pos": spaces.Box(-np.inf, np.inf, (len(PROPRIO_NAMES),), np.float32)}
        if obs_type == "agent_pos":
            obs_spaces["environment_state"] = spaces.Box(
                -np.inf, np.inf, (len(self.env_state_names),), np.float32
            )
        else:
            obs_spaces["pixels"] = spaces.Box(0, 255, (observation_height, observation_width, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (len(ACTION_NAMES),), np.float32)

        self.t = 0
        self._rested_on_other = False
        self._rested_on_target = False

    # --- privileged state (scripted expert and tests only; never part of the observation) -------------
    @property
    def maniskill(self):
        """The unwrapped MIKASA / ManiSkill env (its phase counters, poses and answer)."""
        return self._ms

    @property
    def target_index(self) -> int:
        return int(self._ms.true_color_indices[0])

    def home_positions(self) -> np.ndarray:
        """Where the cubes reappear (MIKASA's ``initial_poses``), (n_colours, 3), colour-index order."""
        poses = self._ms.initial_poses
        return np.stack([poses[k][0].cpu().numpy() for k in range(self.n_colours)]).astype(np.float64)

    @property
    def target_position(self) -> np.ndarray:
        return self.home_positions()[self.target_index]

    @property
    def manipulation_start(self) -> int:
        """First step at which all cubes are back: cue + empty phase of this episode."""
        return int(self._ms.cue_steps_per_env[0] + self._ms.empty_steps_per_env[0])

    @property
    def tcp_position(self) -> np.ndarray:
        return self._ms.agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)

    def cube_positions(self) -> np.ndarray:
        """Current cube centres, (n_colours, 3), in colour-index order (hidden cubes at z = 1000)."""
        return np.stack([self._ms.cubes[k].pose.p[0].cpu().numpy() for k in range(self.n_colours)])

    # --- gym API ---------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # Seed ManiSkill from our stream so unseeded resets after a seeded one are reproducible too.
        ms_seed = int(self.np_random.integers(2**31 - 1))
        ms_options = {"target": int(options["target"])} if options and "target" in options else None
        ms_obs, _ = self._env.reset(seed=ms_seed, options=ms_options)
        self.t = 0
        self._rested_on_other = False
        self._rested_on_target = False
        return self._obs(ms_obs), {"is_success": False, "mikasa_success": False}

    def step(self, action):
        torch = self._torch
        action = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(1, -1))
        ms_obs, _, _, _, ms_info = self._env.step(action)
        self.t += 1
        static = bool(ms_info["is_robot_static"][0])
        distances = np.linalg.norm(self.cube_positions() - self.tcp_position, axis=1)
        on_target = static and distances[self.target_index] <= GOAL_THRESH
        on_other = static and bool(np.any(np.delete(distances, self.target_index) <= GOAL_THRESH))
        self._rested_on_target |= bool(ms_info["success"][0])
        terminated = self.t >= self.episode_length
        success = bool(terminated and on_target and not (self._rested_on_other or on_other))
        self._rested_on_other |= on_other
        info = {
            "is_success": success,
            "mikasa_success": self._rested_on_target,
            "rested_on_other": self._rested_on_other,
            "at_rest": static,
        }
        return self._obs(ms_obs), float(success), terminated, False, info

    def _obs(self, ms_obs) -> dict[str, np.ndarray]:
        agent = self._ms.agent
        proprio = np.concatenate(
            [
                agent.robot.get_qpos()[0].cpu().numpy(),
                agent.robot.get_qvel()[0].cpu().numpy(),
                agent.tcp.pose.raw_pose[0].cpu().numpy(),
            ]
        ).astype(np.float32)
        obs = {"agent_pos": proprio}
        if self.obs_type == "agent_pos":
            cubes = self.cube_positions()  # (n_colours, 3), world frame
            visible = (cubes[:, 2] < HIDDEN_Z).astype(np.float32)[:, None]
            if self.cube_frame == "tcp":
                cubes = cubes - self.tcp_position
            state = [np.concatenate([cubes * visible, visible], axis=1).reshape(-1)]
            if self.cue_visible:  # the upper bound: the cued colour, one-hot, at every step
                state.append(np.eye(self.n_colours)[self.target_index])
            obs["environment_state"] = np.concatenate(state).astype(np.float32)
        else:
            rgb = ms_obs["sensor_data"]["base_camera"]["rgb"][0]
            obs["pixels"] = np.ascontiguousarray(rgb.cpu().numpy().astype(np.uint8))
        return obs

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return np.ascontiguousarray(self._env.render()[0].cpu().numpy().astype(np.uint8))

    def close(self):
        self._env.close()
