"""The simulated robot / expert teleoperator plugins and the README's record -> train -> rollout -> replay."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.robots.utils import make_robot_from_config
from lerobot.teleoperators.utils import make_teleoperator_from_config
from lerobot_robot_vpwem_sim import VpwemSim, VpwemSimConfig
from lerobot_teleoperator_vpwem_expert import VpwemExpert, VpwemExpertConfig

from lerobot_vpwem.deploy import sim_task
from lerobot_vpwem.deploy.sim_task import SimTask, read_episode_log
from lerobot_vpwem.envs import CueRecallEnv
from lerobot_vpwem.envs.cue_recall import CueRecall, cue_recall_expert

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import deploy  # noqa: E402

FPS = 10
PERIOD = 1 / FPS


class FakeClock:
    """A control loop's clock: ``tick()`` advances it by one control period (or ``dt``)."""

    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def tick(self, dt: float = PERIOD) -> None:
        self.now += dt


def drive(task: SimTask, clock: FakeClock, ticks: int, action_of=None, dt: float = PERIOD, gap: float = 0.0):
    """One control-loop episode: observe, act (the expert's action by default), wait for the next tick."""
    for _ in range(ticks):
        task.observe()
        task.act(action_of(task) if action_of else cue_recall_expert(task.env))
        clock.tick(dt)
    clock.tick(gap)


def connected(tmp_path: Path | None = None, **env_kwargs) -> tuple[SimTask, FakeClock]:
    clock = FakeClock()
    log = tmp_path / "episodes.jsonl" if tmp_path else None
    task = SimTask(CueRecallEnv(**env_kwargs), seed=7, log_path=log, clock=clock)
    task.connect()
    return task, clock


@pytest.fixture(autouse=True)
def _disconnect_everything():
    yield
    for task in list(sim_task._CONNECTED.values()):
        task.disconnect()


# --- the wall-clock episode windows ----------------------------------------------------------------------


def test_an_on_time_loop_gets_one_env_episode_per_window_each_with_its_own_seed(tmp_path):
    task, clock = connected(tmp_path)
    for _ in range(3):
        drive(task, clock, ticks=20, gap=0.05)  # 20 ticks of 0.1 s, then the loop saves the episode
    task.disconnect()
    episodes = read_episode_log(tmp_path / "episodes.jsonl")
    assert [e["seed"] for e in episodes] == [7, 8, 9]
    assert [(e["ticks"], e["held_ticks"], e["cut"], e["success"]) for e in episodes] == [(20, 0, False, True)] * 3
    assert all(len(e["states"]) == len(e["actions"]) == len(e["latency_s"]) == 20 for e in episodes)
    # Each episode starts from its seed's reset: the cue of the first state is that seed's target.
    for e in episodes:
        env = CueRecall()
        obs, _ = env.reset(seed=e["seed"])
        np.testing.assert_array_equal(e["states"][0], obs["agent_pos"])


def test_a_slow_loop_gets_its_episode_logged_as_cut_and_the_next_one_starts_aligned(tmp_path):
    task, clock = connected(tmp_path)
    drive(task, clock, ticks=10, dt=0.2)  # 0.2 s per tick: the 2 s window closes after 10 of 20 ticks
    drive(task, clock, ticks=20)
    task.disconnect()
    first, second = read_episode_log(tmp_path / "episodes.jsonl")
    assert (first["ticks"], first["cut"], first["success"]) == (10, True, False)
    assert (second["seed"], second["ticks"], second["cut"], second["success"]) == (8, 20, False, True)


def test_ticks_after_the_env_terminated_are_held_until_the_window_closes(tmp_path):
    task, clock = connected(tmp_path, episode_length=10, go_step=5)
    task.episode_time_s = 1.5  # a longer --dataset.episode_time_s than the task's 1 s
    drive(task, clock, ticks=14)
    final_state, _ = task.observe()  # still inside the window
    task.disconnect()
    (episode,) = read_episode_log(tmp_path / "episodes.jsonl")
    assert (episode["ticks"], episode["held_ticks"], episode["success"], episode["cut"]) == (10, 4, True, False)
    assert final_state[-1] == 1.0  # time stays at the terminal state


def test_a_loop_faster_than_the_task_fps_is_refused_with_the_flag_to_set():
    task, clock = connected()
    with pytest.raises(RuntimeError, match=r"--fps=10 to lerobot-rollout, --dataset.fps=10"):
        drive(task, clock, ticks=5, dt=1 / 30)


def test_a_window_shorter_than_the_task_is_refused():
    with pytest.raises(ValueError, match="at least 2"):
        SimTask(CueRecallEnv(), episode_time_s=1.0)


# --- the robot and teleoperator plugins ------------------------------------------------------------------


def test_lerobot_builds_the_robot_and_teleoperator_from_their_configs():
    robot = make_robot_from_config(VpwemSimConfig(env=CueRecallEnv(pointer_dims=2)))
    teleop = make_teleoperator_from_config(VpwemExpertConfig())
    assert isinstance(robot, VpwemSim) and isinstance(teleop, VpwemExpert)
    # Scalars end in ".pos" (lerobot-rollout keeps no other scalar); no camera in state mode.
    assert list(robot.observation_features) == [
        "cue_0.pos", "cue_1.pos", "cue_2.pos", "pointer_x.pos", "pointer_y.pos", "time.pos"
    ]
    assert list(robot.action_features) == ["pointer_x.pos", "pointer_y.pos"]
    pixels = VpwemSim(VpwemSimConfig(env=CueRecallEnv(obs_type="pixels_agent_pos")))
    assert pixels.observation_features["front"] == (32, 32, 3)


def test_the_expert_teleoperator_drives_the_connected_robot_to_success(tmp_path):
    clock = FakeClock()
    robot = VpwemSim(VpwemSimConfig(env=CueRecallEnv(pointer_dims=2), seed=3, log_path=tmp_path / "log.jsonl"))
    robot.task.clock = clock
    teleop = VpwemExpert(VpwemExpertConfig())
    teleop.connect()  # before the robot, as lerobot-record does
    robot.connect()
    assert teleop.action_features == robot.action_features
    for _ in range(2):
        for _ in range(20):
            obs = robot.get_observation()
            sent = robot.send_action(teleop.get_action())
            assert set(sent) == set(robot.action_features) and "time.pos" in obs
            clock.tick()
        clock.tick(0.05)  # the loop saves the episode
    robot.disconnect()
    assert [(e["seed"], e["success"]) for e in read_episode_log(tmp_path / "log.jsonl")] == [(3, True), (4, True)]


def test_the_teleoperator_without_a_connected_robot_says_what_to_do():
    teleop = VpwemExpert(VpwemExpertConfig())
    teleop.connect()
    with pytest.raises(RuntimeError, match="0 simulated robots are connected"):
        teleop.get_action()


def test_a_missing_action_key_is_named():
    robot = VpwemSim(VpwemSimConfig())
    robot.connect()
    robot.get_observation()
    with pytest.raises(ValueError, match="pointer_x.pos"):
        robot.send_action({"wrong.pos": 0.0})


# --- CueRecall with a 2-D pointer ------------------------------------------------------------------------


def test_cue_recall_in_the_plane_keeps_its_targets_apart_and_its_expert_succeeds():
    env = CueRecall(pointer_dims=2)
    assert env.targets.shape == (3, 2)
    np.testing.assert_allclose(np.linalg.norm(env.targets, axis=1), 0.75)
    gaps = [np.linalg.norm(env.targets[i] - env.targets[j]) for i in range(3) for j in range(i)]
    assert min(gaps) > 2 * env.success_threshold
    for seed in range(6):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, done, _, info = env.step(cue_recall_expert(env))
        assert info["is_success"]
    with pytest.raises(ValueError, match="expects 2 action"):
        env.step(np.zeros(1))


# --- the README's commands through LeRobot's CLIs --------------------------------------------------------


def test_the_readme_section_has_the_four_commands_on_the_simulated_robot():
    commands = deploy.readme_commands()
    assert list(commands) == list(deploy.STEPS)
    for name in ("lerobot-record", "lerobot-rollout", "lerobot-replay"):
        assert "--robot.type=vpwem_sim" in commands[name]
    assert "--teleop.type=vpwem_expert" in commands["lerobot-record"]
    assert "--policy.type=vpwem" in commands["lerobot-train"]


@pytest.mark.slow
def test_record_train_rollout_replay_through_lerobots_clis(tmp_path):
    """The README's commands with fewer episodes and steps: every dataset episode is exactly one env episode
    (record and rollout), and a replay reproduces the recorded states and outcome."""
    result = deploy.run("smoke", tmp_path, tmp_path / "logs")
    # The expert succeeds in every episode the loop let it finish (a loaded machine can run the 10 fps loop slower,
    # and such an episode is logged as cut, not as the expert's failure).
    assert result["record"]["episodes"] == 3 and result["record"]["failed_uncut_episodes"] == 0
    assert result["record"]["expert_success"] == (3 - result["record"]["cut_episodes"]) / 3
    assert result["record"]["dataset_vs_robot_max_abs_diff"] == 0.0
    assert result["rollout"]["episodes"] == 2
    assert result["rollout"]["dataset_vs_robot_max_abs_diff"] == 0.0
    assert result["replay"]["reproduced_states_max_abs_diff"] == 0.0 and result["replay"]["same_outcome"]
