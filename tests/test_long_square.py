"""Tests for the robosuite Long-Horizon Square env plugin (``--env.type=long_square``): determinism, the
staged strict success rule, the scripted expert, the memory probe (the target peg cannot be read once the
robot is home), pixel mode, dataset collection and ``lerobot-eval`` of a tiny checkpoint.

Skipped as a whole when robosuite is not installed (``scripts/install_robosuite.sh``); the pixel test also
skips when MuJoCo cannot render offscreen.
"""

import pytest
from helpers import robosuite_skip_reason

_SKIP = robosuite_skip_reason()
if _SKIP:
    pytest.skip(_SKIP, allow_module_level=True)

import gymnasium as gym
import numpy as np
from helpers import cli_eval, cli_train

from lerobot_vpwem.envs import LongSquareEnv
from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.envs.experts import DEFAULT_NOISE, NoisyExpert
from lerobot_vpwem.envs.long_square import (
    ABSOLUTE_ACTION_NAMES,
    ACTION_NAMES,
    ENV_STATE_NAMES,
    FIRST_PEG,
    NUT_TABLE_Z,
    PEGS_XY,
    PROPRIO_NAMES,
    STAGES,
    LongHorizonSquare,
    rotation_6d,
    rotation_from_6d,
    target_peg_for,
)
from lerobot_vpwem.envs.long_square_expert import SCRIPT, long_square_expert

HOLD = np.zeros(7, dtype=np.float32)


@pytest.fixture(scope="module")
def env():
    env = LongHorizonSquare()
    yield env
    env.close()


def expert_episode(env, seed, side=None, noise=DEFAULT_NOISE["long_square"]):
    """Run the noisy expert for one episode; returns (final info, the stages in the order they were entered)."""
    expert = NoisyExpert(long_square_expert, noise, seed=seed)
    env.reset(seed=seed, options=None if side is None else {"side": side})
    stages, done = [env.stage_name], False
    while not done:
        _, _, terminated, truncated, info = env.step(expert(env))
        done = terminated or truncated
        if info["stage"] != stages[-1]:
            stages.append(info["stage"])
    return info, stages


def place_nut(env, xy, z=NUT_TABLE_Z):
    """Teleport the nut (upright, handle toward the robot) to ``xy``."""
    env.sim.data.set_joint_qpos("SquareNut_joint0", np.array([xy[0], xy[1], z, 0.0, 0.0, 0.0, 1.0]))
    env.sim.forward()


def features(obs):
    return np.concatenate([obs["agent_pos"], obs["environment_state"]])


# --- spaces, determinism, the rule ---------------------------------------------------------------------


def test_reset_shapes_and_config_features_agree(env):
    obs, info = env.reset(seed=0)
    cfg = LongSquareEnv()
    assert obs["agent_pos"].shape == cfg.features["agent_pos"].shape == (len(PROPRIO_NAMES),)
    assert obs["environment_state"].shape == cfg.features["environment_state"].shape == (len(ENV_STATE_NAMES),)
    assert obs["agent_pos"].dtype == np.float32 and info == {"is_success": False}
    assert env.action_space.shape == cfg.features["action"].shape == (7,)
    assert cfg.gym_id == "gym_long_square/LongHorizonSquare-v0" and cfg.fps == 20


def test_the_nut_is_also_observed_relative_to_the_gripper(env):
    """environment_state = nut position 3, rotation 6, handle - end-effector 3, nut rotation in the gripper's
    frame 6. While the expert lifts the nut (turning its handle toward the robot) and carries it to the first
    peg, the nut moves and turns in the world but stays still in the gripper."""
    expert = NoisyExpert(long_square_expert, 0.0, seed=0)
    obs, _ = env.reset(seed=0)
    state = obs["environment_state"]
    np.testing.assert_allclose(state[9:12], env.handle_position - env.eef_position, atol=1e-6)
    np.testing.assert_allclose(state[12:], rotation_6d(env.eef_rotation.T @ env.nut_rotation), atol=1e-6)
    held = []
    while env.expert_state is None or SCRIPT[env.expert_state.index] != ("lower", 0):
        obs, _, terminated, truncated, _ = env.step(expert(env))
        assert not (terminated or truncated), "the expert did not reach the first peg"
        if SCRIPT[env.expert_state.index] in (("lift", 0), ("carry", 0)):
            held.append(obs["environment_state"])
    held = np.stack(held)  # (frames, 18)
    assert len(held) >= 20
    assert np.linalg.norm(held[-1, :3] - held[0, :3]) > 0.1  # the nut travels
    assert np.abs(held[:, 3:9] - held[0, 3:9]).max() > 0.3  # and turns in the world
    assert np.linalg.norm(held[:, 9:12], axis=1).max() < 0.03  # with its handle between the fingers
    assert np.abs(held[:, 12:] - held[0, 12:]).max() < 0.03  # and still in the gripper's frame


def test_same_seed_same_episode_and_seeds_differ(env):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (15, 7)).astype(np.float32)

    def run(seed):
        observations = [features(env.reset(seed=seed)[0])]
        observations += [features(env.step(a)[0]) for a in actions]
        return np.stack(observations)

    first = run(3)
    np.testing.assert_array_equal(first, run(3))
    assert not np.allclose(first[0], run(4)[0])


def test_the_target_is_the_peg_farther_from_where_the_nut_started(env):
    for side in (1, -1):
        env.reset(seed=5, options={"side": side})
        assert np.sign(env.nut_start_xy[1]) == side
        # Left half (y > 0) -> the right peg (index 1, y = -0.1), and vice versa.
        assert env.target_peg == (1 if side == 1 else 0) == target_peg_for(env.nut_start_xy)
        np.testing.assert_allclose(env.nut_position[:2], env.nut_start_xy, atol=2e-3)  # resting where drawn
    with pytest.raises(ValueError, match="side"):
        env.reset(seed=5, options={"side": 0})


def test_the_nut_on_the_wrong_peg_ends_the_episode_as_a_failure(env):
    env.reset(seed=1)
    place_nut(env, PEGS_XY[1 - FIRST_PEG])  # the first step wants the first peg
    _, reward, terminated, truncated, info = env.step(HOLD)
    assert terminated and not truncated and not info["is_success"] and reward == 0.0


def test_the_first_peg_alone_is_not_success_and_the_episode_is_truncated(env):
    env = LongHorizonSquare(episode_length=3)
    env.reset(seed=1)
    place_nut(env, PEGS_XY[FIRST_PEG])
    _, reward, terminated, truncated, info = env.step(HOLD)
    assert info["stage"] == "home" and not terminated and not info["is_success"] and reward == 0.25
    for _ in range(2):
        _, _, terminated, truncated, info = env.step(HOLD)
    assert truncated and not terminated and not info["is_success"]
    env.close()


@pytest.mark.parametrize("side", [1, -1])
def test_the_expert_goes_through_every_stage_in_order(env, side):
    info, stages = expert_episode(env, seed=11, side=side)
    assert info["is_success"]
    assert tuple(stages) == STAGES
    assert env.peg_under_nut() == env.target_peg


@pytest.mark.parametrize("action_mode, action_dim", [("delta", 7), ("absolute", 10)])
def test_lerobot_builds_the_env_from_its_config(action_mode, action_dim):
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = make_env_config("long_square", episode_length=4, action_mode=action_mode)
    assert {k: v.shape for k, v in env_to_policy_features(cfg).items()} == {
        "action": (action_dim,), "observation.state": (25,), "observation.environment_state": (18,)
    }
    vec = make_env(cfg, n_envs=1)["long_square"][0]
    obs, _ = vec.reset(seed=[0])
    batch = preprocess_observation(obs)
    assert {k: tuple(v.shape) for k, v in batch.items()} == {
        "observation.state": (1, 25), "observation.environment_state": (1, 18)
    }
    hold = vec.call("action_from_expert", HOLD)[0][None]  # stay where the arm is, either mode
    for _ in range(4):
        obs, _, terminated, truncated, info = vec.step(hold)
    assert truncated.all() and not terminated.any()
    assert info["final_info"]["is_success"].dtype == bool
    vec.close()


# --- absolute actions ----------------------------------------------------------------------------------


def test_rotation_from_6d_inverts_rotation_6d_and_makes_noisy_columns_a_rotation():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for matrix in Rotation.random(20, random_state=1).as_matrix():
        np.testing.assert_allclose(rotation_from_6d(rotation_6d(matrix)), matrix, atol=1e-12)
        noisy = rotation_from_6d(rotation_6d(matrix) + 0.05 * rng.standard_normal(6))
        np.testing.assert_allclose(noisy @ noisy.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(noisy), 1.0) and np.abs(noisy - matrix).max() < 0.2


def test_absolute_actions_make_the_same_motion_as_the_expert_s_delta_commands(env):
    """The noisy expert, the same seeds, in both modes: the absolute env records the pose each command moves to
    and turns it back into that command, so the two episodes are one."""
    absolute = LongHorizonSquare(action_mode="absolute", render_mode=None)
    assert absolute.action_names == ABSOLUTE_ACTION_NAMES and env.action_names == ACTION_NAMES
    assert absolute.action_space.shape == (10,) and absolute.expert_action_space == env.action_space
    runs = {}
    try:
        for mode, task in (("delta", env), ("absolute", absolute)):
            expert = NoisyExpert(long_square_expert, DEFAULT_NOISE["long_square"], seed=5)
            obs, _ = task.reset(seed=5)
            states, actions = [features(obs)], []
            for _ in range(120):  # past the first grasp and lift
                actions.append(expert(task))
                obs, *_ = task.step(actions[-1])
                states.append(features(obs))
            runs[mode] = np.array(states), np.array(actions), task.expert_state.index
    finally:
        absolute.close()
    np.testing.assert_allclose(runs["absolute"][0], runs["delta"][0], atol=1e-4)
    assert runs["absolute"][2] == runs["delta"][2] > SCRIPT.index(("lift", 0))
    # The recorded absolute action is a pose near the end-effector: within one step's reach of it.
    positions = runs["absolute"][1][:, :3]
    eef = runs["absolute"][0][:-1, 14:17]
    assert np.linalg.norm(positions - eef, axis=1).max() <= 0.05 * np.sqrt(3) + 1e-5


def test_the_arm_reaches_and_holds_an_absolute_pose_and_long_moves_keep_their_direction():
    from scipy.spatial.transform import Rotation

    env = LongHorizonSquare(action_mode="absolute", render_mode=None)
    try:
        env.reset(seed=2)
        start = env.eef_position
        turn = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
        goal_position, goal_rotation = start + [0.04, -0.03, 0.03], turn @ env.eef_rotation
        goal = np.r_[goal_position, rotation_6d(goal_rotation), -1.0].astype(np.float32)
        for _ in range(40):
            env.step(goal)
        assert np.linalg.norm(env.eef_position - goal_position) < 0.01
        angle = np.linalg.norm(Rotation.from_matrix(goal_rotation @ env.eef_rotation.T).as_rotvec())
        assert angle < np.deg2rad(3)

        far = np.r_[env.eef_position + [0.3, -0.2, 0.1], rotation_6d(env.eef_rotation), -1.0]
        command = env._delta_command(far)
        np.testing.assert_allclose(command[:3], np.array([0.3, -0.2, 0.1]) / 0.3, atol=1e-5)  # shortened, not bent
        assert np.abs(command[3:6]).max() < 1e-5  # the rotation held
        degenerate = np.r_[env.eef_position, np.zeros(6), -1.0]  # columns that span no plane: the rotation held
        assert np.abs(env._delta_command(degenerate)[3:6]).max() < 1e-9
        with pytest.raises(ValueError, match="span no plane"):
            rotation_from_6d(np.r_[1.0, 0.0, 0.0, 2.0, 0.0, 0.0])
    finally:
        env.close()


def test_an_unknown_action_mode_names_the_modes():
    with pytest.raises(ValueError, match=r"\('delta', 'absolute'\)"):
        LongSquareEnv(action_mode="abs")


def test_the_simulated_robot_takes_the_state_mode_and_refuses_two_cameras():
    from lerobot_vpwem.deploy.sim_task import SimTask

    task = SimTask(LongSquareEnv(), seed=3)
    assert task.state_keys == [f"{name}.pos" for name in PROPRIO_NAMES + ENV_STATE_NAMES]
    assert len(task.action_keys) == 7 and task.image_shape is None
    task.env.close()
    with pytest.raises(ValueError, match="obs_type=agent_pos"):
        SimTask(LongSquareEnv(obs_type="pixels_agent_pos"))


# --- slow: expert rate, memory probe, pixels, collection, CLI --------------------------------------------


@pytest.mark.slow
def test_expert_success_rate(env):
    """The noisy expert (the demonstrations' settings) under the strict staged rule, 20 episodes."""
    successes = [expert_episode(env, seed)[0]["is_success"] for seed in range(100, 120)]
    assert np.mean(successes) >= 0.95


def _ridge_loo_accuracy(x: np.ndarray, labels: np.ndarray, lam: float = 1.0) -> float:
    """Leave-one-out accuracy of a ridge classifier on standardised features (labels 0/1)."""
    y = 2.0 * labels - 1.0
    hits = 0
    for i in range(len(y)):
        train = np.arange(len(y)) != i
        mean, std = x[train].mean(0), x[train].std(0) + 1e-8
        a = (x[train] - mean) / std
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ y[train])
        hits += np.sign(((x[i] - mean) / std) @ w) == y[i]
    return hits / len(y)


@pytest.mark.slow
def test_a_probe_reads_the_target_peg_at_the_start_but_not_once_the_robot_is_home(env):
    """Episode pairs that differ only in the nut's starting half: a linear probe on the observation predicts
    the target peg from the first frame, and no better than chance from the frame where the robot rests
    at home with the nut on the first peg (from then on a memory-less policy must guess)."""
    first, home, labels = [], [], []
    for seed in range(16):
        for side in (1, -1):
            expert = NoisyExpert(long_square_expert, DEFAULT_NOISE["long_square"], seed=seed)
            obs, _ = env.reset(seed=seed, options={"side": side})
            start = features(obs)
            done = False
            while env.stage_name != "lift" and not done:
                obs, _, terminated, truncated, _ = env.step(expert(env))
                done = terminated or truncated
            if not done:
                first.append(start)
                home.append(features(obs))
                labels.append(env.target_peg)
    labels = np.array(labels)
    assert len(labels) >= 28 and 0.4 < labels.mean() < 0.6
    assert _ridge_loo_accuracy(np.stack(first), labels) >= 0.9
    assert _ridge_loo_accuracy(np.stack(home), labels) <= 0.7


@pytest.mark.slow
def test_pixels_give_both_cameras_and_no_object_state():
    reason = robosuite_skip_reason(pixels=True)
    if reason:
        pytest.skip(reason)
    cfg = LongSquareEnv(obs_type="pixels_agent_pos")
    assert set(cfg.features) == {"action", "agent_pos", "pixels/agentview", "pixels/eye_in_hand"}
    assert cfg.features_map["pixels/eye_in_hand"] == "observation.images.eye_in_hand"
    env = gym.make(cfg.gym_id, disable_env_checker=True, **cfg.gym_kwargs)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent_pos", "pixels"} and set(obs["pixels"]) == {"agentview", "eye_in_hand"}
    for image in obs["pixels"].values():
        assert image.shape == (84, 84, 3) and image.dtype == np.uint8 and image.std() > 10
    assert env.render().shape == (84, 84, 3)
    env.close()


@pytest.mark.slow
def test_collect_then_train_and_evaluate_through_lerobots_clis(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, rate = collect_dataset("long_square", tmp_path / "data", 2, seed=7, progress=False)
    assert rate == 1.0
    dataset = LeRobotDataset("local/long_square", root=root)
    assert dataset.num_episodes == 2 and dataset.fps == 20
    assert dataset.features["observation.state"]["names"] == PROPRIO_NAMES
    assert dataset.features["observation.environment_state"]["names"] == ENV_STATE_NAMES
    check = LongHorizonSquare()
    obs, _ = check.reset(seed=7)
    np.testing.assert_allclose(dataset[0]["observation.state"].numpy(), obs["agent_pos"], rtol=1e-6)
    np.testing.assert_allclose(dataset[0]["observation.environment_state"].numpy(), obs["environment_state"], rtol=1e-6)
    check.close()

    out = cli_train(tmp_path, root, "train", repo_id="local/long_square")
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    info = cli_eval(tmp_path, checkpoint, "--eval.n_episodes=2", "--env.episode_length=30", env_type="long_square")
    assert info["overall"]["n_episodes"] == 2 and info["overall"]["pc_success"] == 0.0
