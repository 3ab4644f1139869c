"""A bundled memory task driven tick by tick by LeRobot's real-time control loops.

``lerobot-record``, ``lerobot-rollout`` and ``lerobot-replay`` time their episodes by the wall clock
(``--dataset.episode_time_s`` at ``--fps``) and give a robot no call at an episode's start or end. A
simulated robot therefore has to find the episode boundaries itself, and it uses the same clock: an env
episode is a *window* of ``episode_time_s`` seconds starting at the observation that preceded its first
action, and a new env episode (reset with seed ``seed + index``) starts at the first observation after the
window closed. The loops never start a tick past their window, so with ``--dataset.episode_time_s`` equal to
this window every dataset episode is exactly one env episode, whatever the loop's speed:

- the loop keeps up: ``episode_length`` ticks, the env terminates on the last one;
- the env terminated early in the window (a longer ``--dataset.episode_time_s``): the terminal state is held
  and further actions are ignored, as a finished task on a real robot;
- the window closed before the env terminated (the loop ran slower than ``fps``): the episode is logged as
  cut (not a success), with the measured latency, and the next one starts aligned.

A loop that runs faster than ``fps`` (e.g. ``--fps`` / ``--dataset.fps`` left at LeRobot's default of 30)
would fit more ticks into a window than the task has: the first few ticks detect it and raise an error
that names the flag. Each finished episode is logged (and appended as JSON to ``log_path``): seed, success,
ticks, and per tick the observed state, the action and the observation-to-action latency.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_vpwem.envs import CueRecallEnv, LongSquareEnv, MikasaEnv, ReacherMemoryEnv

# Scalar robot features must end in ".pos" or ".vel": lerobot-rollout keeps no other scalar.
SCALAR_SUFFIX = ".pos"
CAMERA = "front"
# Ticks measured before a too-fast control loop is refused, and the shortest tick interval accepted.
RATE_CHECK_TICKS = 3
FASTEST_TICK = 0.75

_CONNECTED: dict[str, SimTask] = {}


class SimTaskEnv(draccus.ChoiceRegistry):
    """The ``--robot.env.type`` choices: the bundled tasks (their ``EnvConfig`` classes, same fields as
    ``--env.<field>``). A registry of its own because LeRobot's ``EnvConfig`` registry includes
    ``gym_manipulator``, whose ``robot`` field would nest a robot config inside the robot config."""


for _env in (CueRecallEnv, ReacherMemoryEnv, MikasaEnv, LongSquareEnv):
    SimTaskEnv.register_subclass(EnvConfig.get_choice_name(_env), _env)


@dataclass
class EpisodeRecord:
    """One finished env episode as it is logged."""

    index: int
    seed: int
    success: bool
    ticks: int  # actions that stepped the env
    held_ticks: int  # actions after the env terminated (ignored)
    cut: bool  # the window closed before the env terminated
    states: list[list[float]] = field(default_factory=list)  # the observed state each action answered
    actions: list[list[float]] = field(default_factory=list)
    latency_s: list[float] = field(default_factory=list)  # observation -> action, per tick

    def summary(self) -> str:
        outcome = "cut (the loop ran slower than fps)" if self.cut else ("success" if self.success else "failure")
        lat = np.asarray(self.latency_s) * 1e3 if self.latency_s else np.zeros(1)
        return (
            f"sim episode {self.index} (seed {self.seed}): {outcome}, {self.ticks} ticks"
            f"{f' + {self.held_ticks} held' if self.held_ticks else ''}, observation->action latency "
            f"median {np.median(lat):.1f} ms, max {lat.max():.1f} ms"
        )


class SimTask:
    """One gym env of a bundled memory task (any ``--env.type`` this package registers) behind a robot."""

    def __init__(self, env: EnvConfig, seed: int = 0, episode_time_s: float | None = None,
                 log_path: Path | None = None, name: str = "default", clock: Callable[[], float] = time.perf_counter):
        cameras = [key for key in env.features if key.startswith("pixels/")]
        if cameras:
            raise ValueError(
                f"the simulated robot has one camera, --robot.env.type={env.type} in this mode has {len(cameras)} "
                f"({', '.join(cameras)}): use --robot.env.obs_type=agent_pos"
            )
        self.env_config = env
        self.fps = float(env.fps)
        self.episode_length = int(env.episode_length)
        self.episode_time_s = episode_time_s if episode_time_s is not None else self.episode_length / self.fps
        if self.episode_time_s * self.fps < self.episode_length - 1e-6:
            raise ValueError(
                f"episode_time_s={self.episode_time_s} holds fewer than the task's {self.episode_length} ticks at "
                f"{self.fps:g} fps; use at least {self.episode_length / self.fps:g}"
            )
        self.seed = seed
        self.log_path = Path(log_path) if log_path is not None else None
        self.name = name
        self.clock = clock  # the control loops' clock (they time episodes with time.perf_counter)
        # Built here, not at connect(): LeRobot reads a robot's features before it connects it.
        self.env = gym.make(env.gym_id, disable_env_checker=True, **env.gym_kwargs)
        # The names of the state entries / actions as robot features (LeRobot stacks the scalars in this order).
        self.state_keys = [f"{n}{SCALAR_SUFFIX}" for n in self.state_names]
        self.action_keys = [f"{n}{SCALAR_SUFFIX}" for n in self.action_names]
        self._connected = False
        self.episodes: list[EpisodeRecord] = []
        self._current: EpisodeRecord | None = None
        self._obs: dict[str, np.ndarray] | None = None
        self._done = False
        self._window_start: float | None = None  # set at the episode's first action
        self._last_obs_time = 0.0
        self._last_state: np.ndarray | None = None
        self._obs_times: list[float] = []

    # -- lifecycle ----------------------------------------------------------------------------------------
    def connect(self) -> None:
        if self.name in _CONNECTED:
            raise RuntimeError(f"a simulated task named {self.name!r} is already connected; give each robot its own --robot.id")
        cfg = self.env_config
        _CONNECTED[self.name] = self
        self._connected = True
        logging.info(
            "Simulated %s task at %g fps: run the control loop with --fps=%g / --dataset.fps=%g, "
            "--dataset.episode_time_s=%g and --dataset.reset_time_s=0",
            cfg.type, self.fps, self.fps, self.fps, self.episode_time_s,
        )

    def disconnect(self) -> None:
        if self._current is not None and (self._current.ticks or self._current.held_ticks):
            self._finish_episode(cut=not self._done)
        self._current = None
        self.env.close()
        self._connected = False
        _CONNECTED.pop(self.name, None)

    @property
    def is_connected(self) -> bool:
        return self._connected

    # -- names and features --------------------------------------------------------------------------------
    @property
    def state_names(self) -> list[str]:
        e = self._unwrapped
        return list(e.state_names) + list(getattr(e, "env_state_names", []) if self._has_env_state else [])

    @property
    def action_names(self) -> list[str]:
        return list(self._unwrapped.action_names)

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        pixels = self.env_config.features.get("pixels")
        return tuple(pixels.shape) if pixels is not None else None

    @property
    def _has_env_state(self) -> bool:
        return "environment_state" in self.env_config.features

    @property
    def _unwrapped(self) -> gym.Env:
        return self.env.unwrapped

    @property
    def episode_index(self) -> int:
        """Index of the current (or next) env episode."""
        return len(self.episodes)

    @property
    def episode_seed(self) -> int:
        """The env seed of the current (or next) episode."""
        return self.seed + self.episode_index

    # -- the control tick ----------------------------------------------------------------------------------
    def observe(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(state (len(state_names),), image (H, W, 3) or None) now; starts the next env episode when the
        previous window has closed."""
        if not self._connected:
            raise RuntimeError("the simulated task is not connected; call connect() first")
        now = self.clock()
        if self._current is None:
            self._start_episode()
        elif self._window_start is not None and now - self._window_start >= self.episode_time_s:
            self._finish_episode(cut=not self._done)
            self._start_episode()
        self._last_obs_time = now
        obs = self._obs
        state = obs["agent_pos"]
        if self._has_env_state:
            state = np.concatenate([state, obs["environment_state"]])
        self._last_state = state
        return state, obs.get("pixels")

    def act(self, action: np.ndarray) -> None:
        """Step the env with the action that answers the last observation (ignored once it terminated)."""
        now = self.clock()
        episode = self._current
        if episode is None:
            raise RuntimeError("send_action before get_observation: the simulated task has no episode yet")
        if self._window_start is None:
            self._window_start = self._last_obs_time
        self._check_tick_rate()
        episode.latency_s.append(now - self._last_obs_time)
        if self._done:
            episode.held_ticks += 1
            return
        obs, _, terminated, truncated, info = self.env.step(action)
        episode.ticks += 1
        episode.states.append([float(v) for v in self._last_state])
        episode.actions.append([float(a) for a in np.asarray(action).reshape(-1)])
        self._obs = obs
        if terminated or truncated:
            self._done = True
            episode.success = bool(info.get("is_success", False))

    def _check_tick_rate(self) -> None:
        """Refuse a loop faster than the task's fps: more ticks than the task has would share one window."""
        self._obs_times.append(self._last_obs_time)
        if len(self._obs_times) != RATE_CHECK_TICKS + 1:
            return
        interval = float(np.median(np.diff(self._obs_times)))
        if interval < FASTEST_TICK / self.fps:
            raise RuntimeError(
                f"the control loop ticks every {interval * 1e3:.1f} ms ({1 / interval:.1f} Hz) but the simulated "
                f"{self.env_config.type} task runs at {self.fps:g} fps (its memory schedule counts frames): pass "
                f"--fps={self.fps:g} to lerobot-rollout, --dataset.fps={self.fps:g} to lerobot-record"
            )

    def _start_episode(self) -> None:
        seed = self.episode_seed
        self._obs, _ = self.env.reset(seed=seed)
        self._current = EpisodeRecord(index=self.episode_index, seed=seed, success=False, ticks=0, held_ticks=0, cut=False)
        self._done = False
        self._window_start = None
        self._obs_times = []

    def _finish_episode(self, cut: bool) -> None:
        episode = self._current
        episode.cut = cut
        self.episodes.append(episode)
        (logging.warning if cut else logging.info)(episode.summary())
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            with self.log_path.open("a") as f:
                f.write(json.dumps(asdict(episode)) + "\n")


def connected_task(name: str | None = None) -> SimTask:
    """The connected simulated task a teleoperator drives (the only one, or the one named ``name``)."""
    if name is not None:
        if name not in _CONNECTED:
            raise RuntimeError(f"no simulated robot with id {name!r} is connected (connected: {sorted(_CONNECTED)})")
        return _CONNECTED[name]
    if len(_CONNECTED) != 1:
        raise RuntimeError(
            f"{len(_CONNECTED)} simulated robots are connected ({sorted(_CONNECTED)}); the expert teleoperator needs "
            "exactly one, or --teleop.id equal to the robot's --robot.id"
        )
    return next(iter(_CONNECTED.values()))


def read_episode_log(path: Path) -> list[dict]:
    """Every episode logged to ``path`` (one JSON object per line)."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
