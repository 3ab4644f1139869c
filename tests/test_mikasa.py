"""Tests for the MIKASA-Robo env plugin (``--env.type=mikasa``): spaces, determinism, no answer leak,
strict success, the scripted expert, dataset collection, LeRobot wiring and the train/eval CLI.

Skipped as a whole only when ManiSkill / MIKASA are not installed or SAPIEN finds no Vulkan device;
``scripts/install_mikasa.sh`` provides both. Dependency-free checks live in ``test_mikasa_config.py``.
"""


import pytest
from helpers import mikasa_skip_reason

_SKIP = mikasa_skip_reason()
if _SKIP:
    pytest.skip(_SKIP, allow_module_level=True)

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from helpers import check_vector_env_rollout, rollout

from lerobot_vpwem.envs import MikasaEnv
from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.envs.experts import DEFAULT_NOISE, NoisyExpert
from lerobot_vpwem.envs.mikasa import (
    PROPRIO_NAMES,
    MikasaRememberColor,
    env_state_names,
)
from lerobot_vpwem.envs.mikasa_expert import (
    approach_action,
    hold_action,
    mikasa_expert,
    wrong_cube_expert,
)

HOLD = hold_action()


@pytest.fixture(scope="module")
def env():
    env = MikasaRememberColor()
    yield env
    env.close()


def blind_random_policy(seed):
    """Holds still until the cubes are back, then random actions from a fixed stream: target-independent."""
    rng = np.random.default_rng(seed)

    def policy(e):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        return HOLD if e.unwrapped.t < e.unwrapped.manipulation_start else action

    return policy


def visible_flags(obs, n=3):
    return obs["environment_state"].reshape(n, 4)[:, 3]


# --- spaces and shapes --------------------------------------------------------------------------------


def test_reset_and_step_shapes(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"agent_pos", "environment_state"} == set(env.observation_space.spaces)
    assert obs["agent_pos"].dtype == np.float32 and obs["agent_pos"].shape == (len(PROPRIO_NAMES),) == (25,)
    assert obs["environment_state"].dtype == np.float32 and obs["environment_state"].shape == (12,)
    assert env.env_state_names == env_state_names(3) and len(env.state_names) == 25
    assert env.action_space.shape == (4,) and env.action_names == ["dx", "dy", "dz", "gripper"]
    assert info == {"is_success": False, "mikasa_success": False}
    assert env.metadata["render_fps"] == 20 and env.episode_length == 25
    assert isinstance(env.task_description, str) and env.task == "RememberColor3-VLA-v0"
    # During the cue only the cued cube is visible, at the centre of the table.
    cubes = obs["environment_state"].reshape(3, 4)
    np.testing.assert_array_equal(cubes[:, 3], np.eye(3)[env.target_index])
    np.testing.assert_allclose(cubes[env.target_index, :3], [0, 0, 0.02], atol=1e-3)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert not terminated and not truncated and info["is_success"] is False and reward == 0.0
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_phases_and_episode_end(env):
    observations, infos = rollout(env, mikasa_expert, seed=3)
    assert len(observations) == env.episode_length + 1
    cue_end = int(env.maniskill.cue_steps_per_env[0])
    start = env.manipulation_start
    assert 1 <= cue_end < start <= 10
    for t, obs in enumerate(observations):
        flags = visible_flags(obs)
        expected = np.eye(3)[env.target_index] if t < cue_end else np.zeros(3) if t < start else np.ones(3)
        np.testing.assert_array_equal(flags, expected, err_msg=f"t={t}")
        if flags.sum() == 0:
            assert not obs["environment_state"].any()  # hidden cubes read as zero
    # The expert holds still while nothing is to be done, so it leaks no motion either.
    np.testing.assert_allclose(observations[0]["agent_pos"][:7], observations[start - 1]["agent_pos"][:7], atol=1e-5)


def test_pixels_observation_hides_answer_after_cue():
    env = MikasaRememberColor(obs_type="pixels_agent_pos", observation_height=32, observation_width=32)
    try:
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"agent_pos", "pixels"}
        assert obs["pixels"].dtype == np.uint8 and obs["pixels"].shape == (32, 32, 3) and obs["pixels"].std() > 0
        assert env.observation_space.contains(obs)
        runs = [rollout(env, blind_random_policy(0), seed=0, options={"target": k})[0][:12] for k in range(2)]
        cue_end = int(env.maniskill.cue_steps_per_env[0])
        assert not np.array_equal(runs[0][0]["pixels"], runs[1][0]["pixels"])  # the cue is drawn
        for t in range(cue_end, 12):
            np.testing.assert_array_equal(runs[0][t]["pixels"], runs[1][t]["pixels"], err_msg=f"t={t}")
    finally:
        env.close()


# --- determinism ----------------------------------------------------------------------------------------


def test_same_seed_same_episode(env):
    other = MikasaRememberColor()
    try:
        other.reset(seed=123)  # a previous episode must not influence a seeded reset
        for policy in (lambda: NoisyExpert(mikasa_expert, 0.2, seed=1), lambda: blind_random_policy(1)):
            obs_a, _ = rollout(env, policy(), seed=7)
            obs_b, _ = rollout(other, policy(), seed=7)
            for a, b in zip(obs_a, obs_b, strict=True):
                for key in a:
                    np.testing.assert_array_equal(a[key], b[key])
    finally:
        other.close()
    targets, layouts = set(), set()
    for seed in range(12):
        env.reset(seed=seed)
        targets.add(env.target_index)
        layouts.add(tuple(np.round(env.home_positions()[:, 1], 3)))
    assert len(targets) == 3 and len(layouts) > 6  # the seed varies the answer and the layout


# --- no information about the answer after the cue ------------------------------------------------------


def test_post_cue_observations_do_not_depend_on_the_answer(env):
    """Same seed (same layout, arm noise, phases) with each forced answer and the same target-independent
    actions: every observation from the end of the cue on must be bit-identical. Then no function of the
    post-cue observations (a memoryless policy's window, a classifier) can do better than chance."""
    for seed in range(5):
        runs = [rollout(env, blind_random_policy(seed), seed, options={"target": k})[0] for k in range(3)]
        assert env.target_index == 2
        cue_end = int(env.maniskill.cue_steps_per_env[0])
        for t in range(len(runs[0])):
            for run in runs[1:]:
                for key in ("agent_pos", "environment_state"):
                    same = np.array_equal(run[t][key], runs[0][t][key])
                    if t >= cue_end:
                        assert same, f"seed {seed}: {key} depends on the answer at t={t}"
                    elif key == "environment_state":
                        assert not same  # the cue itself is visible


def test_cue_visible_shows_the_cued_colour_at_every_step():
    env = MikasaRememberColor(cue_visible=True)
    for target in (0, 2):
        observations, _ = rollout(env, blind_random_policy(0), seed=3, options={"target": target})
        for obs in observations:
            np.testing.assert_array_equal(obs["environment_state"][-3:], np.eye(3)[target])
    assert env.env_state_names[-3:] == ["cue_0", "cue_1", "cue_2"]
    env.close()


def test_tcp_cube_frame_gives_each_visible_cube_relative_to_the_tcp():
    world, tcp = MikasaRememberColor(), MikasaRememberColor(cube_frame="tcp")
    (world_obs, _), (tcp_obs, _) = (rollout(e, blind_random_policy(0), seed=5) for e in (world, tcp))
    assert len(world_obs) == len(tcp_obs) == world.episode_length + 1
    for a, b in zip(world_obs, tcp_obs, strict=True):  # the same episode, bit for bit: only the frame differs
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
        cubes_world, cubes_tcp = a["environment_state"].reshape(3, 4), b["environment_state"].reshape(3, 4)
        visible = cubes_world[:, 3:]
        np.testing.assert_array_equal(cubes_tcp[:, 3:], visible)
        # agent_pos[18:21] is the TCP position; hidden cubes stay zero in both frames
        np.testing.assert_allclose(cubes_tcp[:, :3], (cubes_world[:, :3] - a["agent_pos"][18:21]) * visible, atol=1e-6)
    assert tcp.env_state_names == env_state_names(3, cube_frame="tcp")
    world.close()
    tcp.close()


def test_privileged_oracle_never_reaches_the_observation(env):
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent_pos", "environment_state"}  # no oracle_info / goal_pose keys
    assert env.maniskill.obs_mode == "none"  # MIKASA's state mode (which appends oracle_info) is not computed


# --- success detection and the expert ------------------------------------------------------------------


def test_expert_succeeds_and_wrong_cube_fails(env):
    _, infos = rollout(env, mikasa_expert, seed=0)
    assert [info["is_success"] for info in infos] == [False] * env.episode_length + [True]
    assert infos[-1]["mikasa_success"] and not infos[-1]["rested_on_other"] and infos[-1]["at_rest"]
    # infos[0] is the reset; infos[t + 1] follows step t: held still, then moving toward its cube
    assert infos[env.manipulation_start]["at_rest"] and not infos[env.manipulation_start + 1]["at_rest"]
    for offset in (1, 2):
        _, infos = rollout(env, lambda e: wrong_cube_expert(e, offset), seed=0)
        assert not any(info["is_success"] for info in infos)
        assert not infos[-1]["mikasa_success"] and infos[-1]["rested_on_other"]


def test_strict_rule_rejects_visiting_a_wrong_cube_first():
    """MIKASA's own rule counts any step resting on the cued cube; the strict rule also requires never
    having rested on another cube, so 'try every cube in turn' does not count."""
    env = MikasaRememberColor(cue_steps=1, empty_steps=1, episode_length=50)
    try:

        def wrong_then_right(e):
            if e.t < e.manipulation_start + 22:
                return wrong_cube_expert(e)
            return approach_action(e.tcp_position, e.target_position)

        _, infos = rollout(env, wrong_then_right, seed=0)
        assert infos[-1]["mikasa_success"] and infos[-1]["rested_on_other"]
        assert not infos[-1]["is_success"]
        _, infos = rollout(env, mikasa_expert, seed=0)
        assert infos[-1]["is_success"] and infos[-1]["mikasa_success"]
    finally:
        env.close()


def test_expert_success_rate(env):
    noise = DEFAULT_NOISE["mikasa"]  # what collection uses; the clean expert is checked above
    results = []
    for seed in range(20):
        infos = rollout(env, NoisyExpert(mikasa_expert, noise, seed=seed), seed)[1]
        results.append((infos[-1]["is_success"], infos[-1]["mikasa_success"]))
    strict, mikasa = np.mean(results, axis=0)
    print(f"MIKASA RememberColor3-VLA-v0 expert (noise {noise}): strict {strict:.3f}, MIKASA rule {mikasa:.3f} (20 seeds)")
    assert strict >= 0.98


def test_expert_success_rate_with_a_long_gap():
    env = MikasaRememberColor(cue_steps=3, empty_steps=30)
    try:
        assert env.episode_length == 53
        noise = DEFAULT_NOISE["mikasa"]
        successes = [
            rollout(env, NoisyExpert(mikasa_expert, noise, seed=s), seed=s)[1][-1]["is_success"] for s in range(10)
        ]
        print(f"MIKASA cue 3 / gap 30 expert (noise {noise}): strict {np.mean(successes):.3f} over 10 seeds")
        assert np.mean(successes) >= 0.98
    finally:
        env.close()


# --- dataset collection ---------------------------------------------------------------------------------


def test_collect_roundtrip(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, rate = collect_dataset("mikasa", tmp_path / "ds", 3, seed=4, repo_id="local/mikasa", progress=False)
    assert rate == 1.0
    ds = LeRobotDataset("local/mikasa", root=root)
    assert ds.num_episodes == 3 and ds.num_frames == 75 and ds.fps == 20
    assert ds.features["observation.state"]["shape"] == (25,)
    assert ds.features["observation.state"]["names"] == PROPRIO_NAMES
    assert ds.features["observation.environment_state"]["shape"] == (12,)
    assert ds.features["observation.environment_state"]["names"] == env_state_names(3)
    assert ds.features["action"]["shape"] == (4,)
    item = ds[0]
    # Frame 0 holds the reset observation of episode 0 (seed 4), with the same env knobs.
    check = gym.make(MikasaEnv().gym_id, disable_env_checker=True, **MikasaEnv().gym_kwargs)
    obs, _ = check.reset(seed=4)
    assert item["task"] == check.unwrapped.task_description
    np.testing.assert_allclose(item["observation.state"].numpy(), obs["agent_pos"], rtol=1e-6)
    np.testing.assert_allclose(item["observation.environment_state"].numpy(), obs["environment_state"], rtol=1e-6)
    check.close()


# --- LeRobot plumbing -----------------------------------------------------------------------------------


def test_make_env_builds_a_vector_env_and_steps_it():
    assert MikasaEnv().episode_length == 25
    check_vector_env_rollout("mikasa", {"observation.state": (2, 25), "observation.environment_state": (2, 12)})


@pytest.mark.slow
def test_train_and_eval_through_the_cli(tmp_path):
    """Collect 5 episodes, train VPWEM for 4 steps with lerobot-train, evaluate 2 episodes with lerobot-eval."""
    dataset, _ = collect_dataset("mikasa", tmp_path / "data", 5, progress=False)
    bin_dir = Path(sys.executable).parent
    def run(command):
        result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, f"{command}\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"

    run(
        [
            str(bin_dir / "lerobot-train"),
            "--policy.type=vpwem",
            "--dataset.repo_id=local/mikasa",
            f"--dataset.root={dataset}",
            f"--output_dir={tmp_path / 'train'}",
            "--steps=4",
            "--save_freq=4",
            "--batch_size=4",
            "--num_workers=0",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            "--policy.dim_model=32",
            "--policy.denoiser_layers=1",
            "--policy.denoiser_heads=2",
            "--policy.compressor_heads=2",
            "--policy.max_history_frames=20",
            "--policy.num_train_timesteps=5",
        ]
    )
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "vpwem" and "observation.environment_state" in config["input_features"]
    run(
        [
            str(bin_dir / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=mikasa",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            "--policy.device=cpu",
            f"--output_dir={tmp_path / 'eval'}",
        ]
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and "pc_success" in info["overall"]


def test_the_simulated_robot_and_expert_teleoperator_run_a_mikasa_episode(tmp_path):
    """--robot.type=vpwem_sim --robot.env.type=mikasa: proprio + cube features as `.pos` scalars, the expert
    teleoperator solves the episode (ticks driven back to back: the window is wall-clock, the env is not)."""
    from lerobot_robot_vpwem_sim import VpwemSim, VpwemSimConfig
    from lerobot_teleoperator_vpwem_expert import VpwemExpert, VpwemExpertConfig

    from lerobot_vpwem.deploy.sim_task import read_episode_log

    robot = VpwemSim(VpwemSimConfig(env=MikasaEnv(), seed=5, log_path=tmp_path / "log.jsonl", episode_time_s=1e6))
    robot.task.clock = iter(np.arange(0, 1e4, 0.04)).__next__  # one 25 fps tick per call
    teleop = VpwemExpert(VpwemExpertConfig(noise=0.0))
    teleop.connect()
    robot.connect()
    assert len(robot.action_features) == 4 and all(k.endswith(".pos") for k in robot.observation_features)
    for _ in range(MikasaEnv().episode_length):
        robot.get_observation()
        robot.send_action(teleop.get_action())
    robot.disconnect()
    (episode,) = read_episode_log(tmp_path / "log.jsonl")
    assert episode["seed"] == 5 and episode["success"] and not episode["cut"]
