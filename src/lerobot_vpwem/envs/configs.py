"""LeRobot ``EnvConfig`` types for the bundled memory tasks
(``--env.type=cue_recall|reacher_memory|mikasa|long_square``).

LeRobot builds the env as ``gym.make(f"gym_{type}/{task}", **gym_kwargs)``, so every task knob is a
config field forwarded through ``gym_kwargs``; ``features`` are derived from the knobs in
``__post_init__`` so they always match what the env emits.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_IMAGES, OBS_STATE

from lerobot_vpwem.envs import cue_recall, long_square, mikasa, reacher_memory
from lerobot_vpwem.envs.task_args import check_obs_type


def _features_map() -> dict[str, str]:
    return {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}


def _features(
    state_dim: int,
    action_dim: int,
    obs_type: str,
    height: int,
    width: int,
    env_state_dim: int | None = None,
    cameras: tuple[str, ...] = ("pixels",),
) -> dict[str, PolicyFeature]:
    """Env-side features; VISUAL shapes are HWC as LeRobot expects from envs. State mode adds
    ``environment_state`` when the task has one; pixel mode adds one VISUAL feature per camera key."""
    features = {
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
    }
    if obs_type == "pixels_agent_pos":
        features.update({key: PolicyFeature(type=FeatureType.VISUAL, shape=(height, width, 3)) for key in cameras})
    elif env_state_dim is not None:
        features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(env_state_dim,))
    return features


class _TaskKnobsEnv(EnvConfig):
    """Forwards every task knob (each field a subclass adds to ``EnvConfig``) to the gym env's constructor."""

    @property
    def gym_kwargs(self) -> dict:
        inherited = {f.name for f in fields(EnvConfig)}
        knobs = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in inherited}
        return {**knobs, "max_episode_steps": self.episode_length}


@EnvConfig.register_subclass("cue_recall")
@dataclass
class CueRecallEnv(_TaskKnobsEnv):
    task: str | None = "CueRecall-v0"
    fps: int = cue_recall.FPS
    episode_length: int = 20
    n_choices: int = 3
    cue_steps: int = 2
    go_step: int = 12
    success_threshold: float = 0.25
    obs_type: str = "agent_pos"
    render_mode: str = "rgb_array"
    observation_height: int = 32
    observation_width: int = 32
    pointer_dims: int = 1  # 2: a pointer in the plane (two actions; lerobot-rollout 0.6 cannot drive one)
    features_map: dict[str, str] = field(default_factory=_features_map)

    def __post_init__(self):
        self.features = _features(
            len(cue_recall.state_names(self.n_choices, self.pointer_dims)), self.pointer_dims, self.obs_type,
            self.observation_height, self.observation_width,
        )


@EnvConfig.register_subclass("reacher_memory")
@dataclass
class ReacherMemoryEnv(_TaskKnobsEnv):
    task: str | None = "ReacherMemory-v0"
    fps: int = reacher_memory.FPS
    episode_length: int = 50
    n_targets: int = 3
    target_radius: float = 0.15
    cue_steps: int = 5
    go_step: int = 15
    success_threshold: float = 0.03
    obs_type: str = "agent_pos"
    render_mode: str = "rgb_array"
    observation_height: int = 64
    observation_width: int = 64
    features_map: dict[str, str] = field(default_factory=_features_map)

    def __post_init__(self):
        self.features = _features(
            len(reacher_memory.STATE_NAMES), 2, self.obs_type, self.observation_height, self.observation_width
        )


def _mikasa_features_map() -> dict[str, str]:
    return {**_features_map(), "environment_state": OBS_ENV_STATE}


@EnvConfig.register_subclass("mikasa")
@dataclass
class MikasaEnv(_TaskKnobsEnv):
    """MIKASA-Robo ``RememberColor*-VLA-v0`` on ManiSkill3 (CPU physics); see ``envs/mikasa.py``.

    ``cue_steps`` / ``empty_steps`` fix the phase lengths (default: the task's random ranges);
    ``episode_length`` defaults to the task's (25 or 600), or to cue + gap + 20 with custom phases.
    ``agent_pos`` mode gives proprio (``observation.state``) and the non-privileged cube features
    (``observation.environment_state``); ``pixels_agent_pos`` gives the base camera and proprio.
    Needs ``scripts/install_mikasa.sh`` (mani-skill, mikasa-robo-suite and a Vulkan driver).
    """

    task: str | None = "RememberColor3-VLA-v0"
    fps: int = mikasa.FPS
    episode_length: int | None = None
    cue_steps: int | None = None
    empty_steps: int | None = None
    obs_type: str = "agent_pos"
    render_mode: str = "rgb_array"
    observation_height: int = 128
    observation_width: int = 128
    cue_visible: bool = False  # the Markovian upper bound: the cued colour (one-hot) in every observation
    cube_frame: str = "world"  # "tcp": cube positions relative to the TCP (cube - TCP) in environment_state
    features_map: dict[str, str] = field(default_factory=_mikasa_features_map)

    def __post_init__(self):
        check_obs_type(self.obs_type)
        mikasa.check_cue_visible(self.cue_visible, self.obs_type)
        mikasa.check_cube_frame(self.cube_frame, self.obs_type)
        n_colours, _ = mikasa.parse_task(self.task)  # refuses the broken RL RememberColor*-v0
        _, _, self.episode_length = mikasa.resolve_phases(
            self.task, self.cue_steps, self.empty_steps, self.episode_length
        )
        self.features = _features(
            len(mikasa.PROPRIO_NAMES),
            len(mikasa.ACTION_NAMES),
            self.obs_type,
            self.observation_height,
            self.observation_width,
            env_state_dim=len(mikasa.env_state_names(n_colours, self.cue_visible, self.cube_frame)),
        )

    @property
    def gym_kwargs(self) -> dict:
        return {"task": self.task, **super().gym_kwargs}


# The env's {"pixels": {camera: image}} observation, flattened as LeRobot's features name it.
_LONG_SQUARE_PIXEL_KEYS = tuple(f"pixels/{long_square.camera_key(c)}" for c in long_square.CAMERAS)


def _long_square_features_map() -> dict[str, str]:
    cameras = {key: f"{OBS_IMAGES}.{key.removeprefix('pixels/')}" for key in _LONG_SQUARE_PIXEL_KEYS}
    return {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE, **cameras}


@EnvConfig.register_subclass("long_square")
@dataclass
class LongSquareEnv(_TaskKnobsEnv):
    """Long-horizon Square on robosuite 1.5.1 (Panda, NutAssemblySquare); see ``envs/long_square.py``.

    ``agent_pos`` mode gives proprio (``observation.state``) and the nut's pose and its pose relative to the
    gripper (``observation.environment_state``, 18); ``pixels_agent_pos`` gives the ``agentview`` and ``eye_in_hand``
    cameras (``observation.images.<camera>``) and proprio. ``action_mode``: ``delta`` (the controller's input, 7)
    or ``absolute`` (the end-effector pose to reach, 10). Needs ``pip install -e ".[robosuite]"``.
    """

    task: str | None = "LongHorizonSquare-v0"
    fps: int = long_square.FPS
    episode_length: int = long_square.EPISODE_LENGTH
    obs_type: str = "agent_pos"
    render_mode: str = "rgb_array"
    observation_height: int = 84
    observation_width: int = 84
    # "delta": the OSC controller's input (7); "absolute": the end-effector pose to reach (10), see envs/long_square.py
    action_mode: str = "delta"
    features_map: dict[str, str] = field(default_factory=_long_square_features_map)

    def __post_init__(self):
        check_obs_type(self.obs_type)
        self.features = _features(
            len(long_square.PROPRIO_NAMES),
            len(long_square.action_names(self.action_mode)),
            self.obs_type,
            self.observation_height,
            self.observation_width,
            env_state_dim=len(long_square.ENV_STATE_NAMES),
            cameras=_LONG_SQUARE_PIXEL_KEYS,
        )
