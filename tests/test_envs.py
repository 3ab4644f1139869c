"""Tests for the bundled memory tasks: spaces, determinism, no cue leak, experts, datasets, LeRobot wiring."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from helpers import check_vector_env_rollout, rollout

from lerobot_vpwem.envs import CueRecallEnv, ReacherMemoryEnv
from lerobot_vpwem.envs.collect import TooFewSuccesses, collect_dataset, main
from lerobot_vpwem.envs.cue_recall import CueRecall, cue_recall_expert
from lerobot_vpwem.envs.experts import DEFAULT_NOISE, NoisyExpert
from lerobot_vpwem.envs.reacher_expert import (
    joint_pd,
    reacher_memory_expert,
    two_link_ik,
)
from lerobot_vpwem.envs.reacher_memory import ReacherMemory


@pytest.fixture(scope="module")
def reacher():
    env = ReacherMemory()
    yield env
    env.close()


@pytest.fixture(scope="module")
def reacher_pixels():
    """A pixel-mode Reacher, or a skip when this machine cannot render MuJoCo offscreen."""
    env = ReacherMemory(obs_type="pixels_agent_pos")
    try:
        env.reset(seed=0)
    except Exception as exc:  # EGL/OSMesa missing or broken: state mode still works
        env.close()
        pytest.skip(f"MuJoCo offscreen rendering unavailable (MUJOCO_GL={os.environ['MUJOCO_GL']}): {exc!r}")
    yield env
    env.close()


def check_obs(env, obs):
    assert set(obs) == set(env.observation_space.spaces)
    assert obs["agent_pos"].dtype == np.float32
    assert obs["agent_pos"].shape == env.observation_space["agent_pos"].shape
    if "pixels" in obs:
        assert obs["pixels"].dtype == np.uint8
        assert obs["pixels"].shape == env.observation_space["pixels"].shape


# --- spaces and shapes --------------------------------------------------------------------------------


@pytest.mark.parametrize("obs_type", ["agent_pos", "pixels_agent_pos"])
def test_cue_recall_spaces(obs_type):
    env = CueRecall(obs_type=obs_type)
    obs, info = env.reset(seed=0)
    assert env.observation_space["agent_pos"].shape == (5,)
    assert env.action_space.shape == (1,)
    check_obs(env, obs)
    assert info["is_success"] is False
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    check_obs(env, obs)
    assert isinstance(info["is_success"], bool) and not terminated and not truncated
    if obs_type == "pixels_agent_pos":
        assert obs["pixels"].shape == (32, 32, 3)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (32, 32, 3)
    assert env.metadata["render_fps"] == 10
    assert isinstance(env.task, str) and isinstance(env.task_description, str)


def test_cue_recall_layout():
    env = CueRecall(n_choices=4, cue_steps=3, go_step=5, episode_length=8)
    np.testing.assert_allclose(env.targets[:, 0], [-0.75, -0.25, 0.25, 0.75])
    np.testing.assert_allclose(CueRecall().targets[:, 0], [-0.75, 0.0, 0.75])
    obs, _ = env.reset(seed=0, options={"target": 2})
    np.testing.assert_array_equal(obs["agent_pos"], [0, 0, 1, 0, 0, 0])
    obs, *_ = env.step(np.array([0.4]))
    np.testing.assert_allclose(obs["agent_pos"], [0, 0, 1, 0, 0.4, 1 / 8], rtol=1e-6)
    obs, *_ = env.step(np.array([7.0]))  # actions are clipped to the pointer's range
    assert obs["agent_pos"][-2] == 1.0
    with pytest.raises(ValueError):
        CueRecall(cue_steps=5, go_step=3)


def test_reacher_spaces(reacher):
    obs, info = reacher.reset(seed=0)
    assert reacher.observation_space["agent_pos"].shape == (12,)
    assert reacher.action_space.shape == (2,)
    check_obs(reacher, obs)
    state = obs["agent_pos"]
    np.testing.assert_allclose(state[8:10], reacher.target_xy, atol=1e-6)
    assert state[10] == 1.0 and state[11] == 0.0
    np.testing.assert_allclose(np.linalg.norm(reacher.targets, axis=1), 0.15)
    np.testing.assert_allclose(np.degrees(np.arctan2(*reacher.targets[:, ::-1].T)) % 360, [90, 210, 330])
    obs, _, terminated, truncated, info = reacher.step(np.zeros(2, dtype=np.float32))
    check_obs(reacher, obs)
    assert isinstance(info["is_success"], bool) and not terminated and not truncated
    assert reacher.metadata["render_fps"] == 50


def test_reacher_pixel_spaces(reacher_pixels):
    obs, _ = reacher_pixels.reset(seed=1)
    check_obs(reacher_pixels, obs)
    assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].std() > 0
    frame = reacher_pixels.render()
    assert frame.dtype == np.uint8 and frame.shape == (64, 64, 3)


# --- determinism ----------------------------------------------------------------------------------------


def random_policy(seed):
    rng = np.random.default_rng(seed)
    return lambda env: rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)


@pytest.mark.parametrize("make", [lambda: CueRecall(obs_type="pixels_agent_pos"), ReacherMemory])
def test_same_seed_same_observations(make):
    env_a, env_b = make(), make()
    env_b.reset(seed=123)  # a previous episode must not influence a seeded reset
    obs_a, _ = rollout(env_a, random_policy(0), seed=7)
    obs_b, _ = rollout(env_b, random_policy(0), seed=7)
    assert len(obs_a) == len(obs_b)
    for a, b in zip(obs_a, obs_b, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    targets = set()
    for seed in range(20):
        env_a.reset(seed=seed)
        targets.add(env_a.target_index)
    assert len(targets) > 1  # the seeded RNG actually varies the target


# --- no information about the target after the cue -----------------------------------------------------


def assert_post_cue_blind(env, expert, seed, cue_slots):
    """Force each target with the same seed: post-cue observations up to ``go_step`` must be identical.

    The arm's (or pointer's) initial state is drawn before the target, so the same seed gives the same
    initial state for every target. If every observation from ``cue_steps`` to ``go_step`` is identical
    across targets, no function of them (in particular a memory-less policy's window) can tell the
    targets apart, so such a policy is at chance (1 / n targets).
    """
    runs = [rollout(env, expert, seed, options={"target": k})[0] for k in range(len(env.targets))]
    for t in range(env.episode_length + 1):
        for run in runs:
            if t >= env.cue_steps:
                assert not run[t]["agent_pos"][cue_slots].any(), f"cue slots not zero at t={t}"
        if env.cue_steps <= t <= env.go_step:
            for run in runs[1:]:
                for key in run[t]:
                    np.testing.assert_array_equal(
                        run[t][key], runs[0][t][key], err_msg=f"{key} leaks at t={t}"
                    )
    # During the cue the target is visible, so the same seed does give different observations.
    assert not np.array_equal(runs[0][0]["agent_pos"], runs[1][0]["agent_pos"])
    return runs


@pytest.mark.parametrize("obs_type", ["agent_pos", "pixels_agent_pos"])
def test_cue_recall_post_cue_observations_hide_target(obs_type):
    env = CueRecall(obs_type=obs_type)
    for seed in range(5):
        runs = assert_post_cue_blind(env, cue_recall_expert, seed, cue_slots=slice(0, env.n_choices))
        if obs_type == "pixels_agent_pos":
            assert not np.array_equal(runs[0][0]["pixels"], runs[1][0]["pixels"])


def test_reacher_post_cue_observations_hide_target(reacher):
    for seed in range(5):
        assert_post_cue_blind(reacher, reacher_memory_expert, seed, cue_slots=slice(8, 11))


def test_reacher_post_cue_pixels_hide_target(reacher_pixels):
    runs = assert_post_cue_blind(reacher_pixels, reacher_memory_expert, seed=3, cue_slots=slice(8, 11))
    assert not np.array_equal(
        runs[0][0]["pixels"], runs[1][0]["pixels"]
    )  # the target is drawn during the cue


# --- success detection and experts ----------------------------------------------------------------------


def test_cue_recall_success_detection():
    env = CueRecall()
    _, infos = rollout(env, cue_recall_expert, seed=0)
    assert all(isinstance(info["is_success"], bool) for info in infos)
    assert [info["is_success"] for info in infos] == [False] * env.episode_length + [True]

    def wrong_target(e):
        wrong = e.targets[(e.target_index + 1) % e.n_choices]
        return np.array([wrong if e.t >= e.go_step else 0.0], dtype=np.float32)

    _, infos = rollout(env, wrong_target, seed=0)
    assert not any(info["is_success"] for info in infos)


def test_cue_recall_expert_always_succeeds():
    env = CueRecall()
    successes = [rollout(env, cue_recall_expert, seed)[1][-1]["is_success"] for seed in range(100)]
    print(f"CueRecall expert success: {np.mean(successes):.3f} over 100 seeds")
    assert all(successes)


def test_reacher_success_detection(reacher):
    _, infos = rollout(reacher, reacher_memory_expert, seed=0)
    assert all(isinstance(info["is_success"], bool) for info in infos)
    assert [info["is_success"] for info in infos] == [False] * reacher.episode_length + [True]

    def wrong_target(e):
        if e.t < e.go_step:
            return reacher_memory_expert(e)
        wrong = e.targets[(e.target_index + 1) % e.n_targets]
        return joint_pd(e.joint_pos, e.joint_vel, two_link_ik(wrong, e.link_lengths, near=e.home_qpos))

    _, infos = rollout(reacher, wrong_target, seed=0)
    assert not any(info["is_success"] for info in infos)


def test_two_link_ik_reaches_target(reacher):
    reacher.reset(seed=0)
    l1, l2 = reacher.link_lengths
    for xy in reacher.targets:
        q = two_link_ik(xy, reacher.link_lengths, near=np.zeros(2))
        tip = [l1 * np.cos(q[0]) + l2 * np.cos(q.sum()), l1 * np.sin(q[0]) + l2 * np.sin(q.sum())]
        np.testing.assert_allclose(tip, xy, atol=1e-9)


@pytest.mark.parametrize("noise", [0.0, DEFAULT_NOISE["reacher_memory"]])
def test_reacher_expert_success_rate(reacher, noise):
    successes = []
    for seed in range(50):
        expert = NoisyExpert(reacher_memory_expert, noise, seed=seed)
        successes.append(rollout(reacher, expert, seed)[1][-1]["is_success"])
    rate = float(np.mean(successes))
    print(f"ReacherMemory expert success (noise {noise}): {rate:.3f} over 50 seeds")
    assert rate >= 0.98


def test_relative_noise_vanishes_with_the_action():
    env = CueRecall()
    env.reset(seed=0)
    noisy = NoisyExpert(cue_recall_expert, noise=0.5, seed=0)
    assert noisy(env)[0] == 0.0  # the hold action is exactly 0, so it stays exact
    env.t = env.go_step
    actions = [noisy(env)[0] for _ in range(50)]
    assert np.std(actions) > 0 and np.all(np.abs(actions) <= 1.0)


# --- dataset collection ---------------------------------------------------------------------------------


def read_dataset(root, repo_id):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def test_collect_cue_recall_roundtrip(tmp_path):
    root, rate = collect_dataset(
        "cue_recall",
        tmp_path / "ds",
        3,
        seed=5,
        repo_id="local/cue",
        progress=False,
        episode_length=10,
        go_step=6,
    )
    assert rate == 1.0
    ds = read_dataset(root, "local/cue")
    assert ds.num_episodes == 3 and ds.num_frames == 30 and ds.fps == 10
    assert ds.features["observation.state"]["shape"] == (5,)
    assert ds.features["observation.state"]["names"] == ["cue_0", "cue_1", "cue_2", "pointer_x", "time"]
    assert ds.features["action"]["shape"] == (1,)
    assert "observation.image" not in ds.features
    item = ds[0]
    assert item["task"] == CueRecall().task_description
    assert item["observation.state"].shape == (5,) and item["observation.state"][:3].sum() == 1.0


def test_collect_pixels_roundtrip(tmp_path):
    root, _ = collect_dataset("cue_recall", tmp_path / "ds", 2, progress=False, obs_type="pixels_agent_pos")
    ds = read_dataset(root, "local/cue_recall")
    assert ds.num_episodes == 2 and ds.num_frames == 40
    assert ds.features["observation.image"]["dtype"] == "image"
    assert ds.features["observation.image"]["shape"] == (32, 32, 3)
    image = ds[0]["observation.image"]
    assert image.shape == (3, 32, 32) and image.dtype == torch.float32 and image.max() <= 1.0


def test_collect_reacher_roundtrip(tmp_path):
    root, rate = collect_dataset("reacher_memory", tmp_path / "ds", 2, seed=0, progress=False)
    assert rate == 1.0
    ds = read_dataset(root, "local/reacher_memory")
    assert ds.num_episodes == 2 and ds.num_frames == 100 and ds.fps == 50
    assert ds.features["observation.state"]["shape"] == (12,)
    assert ds.features["action"]["shape"] == (2,)
    # Frame t holds the observation the action was taken from: frame 0 is the reset observation.
    env = ReacherMemory()
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(ds[0]["observation.state"].numpy(), obs["agent_pos"], rtol=1e-6)


def test_successes_only_keeps_the_experts_successful_episodes_and_tries_the_next_seed_after_a_failure(tmp_path):
    noise = 3.0  # the CueRecall expert then succeeds from env seeds 1, 6 and 9 only among 0-9
    succeeded = [
        seed for seed in range(10)
        if rollout(CueRecall(), NoisyExpert(cue_recall_expert, noise, seed=seed), seed)[1][-1]["is_success"]
    ]
    assert succeeded == [1, 6, 9]
    # From seed 6, two episodes: seeds 6 (kept), 7, 8 (discarded) and 9 (kept), the most that 2 episodes may try.
    root, rate = collect_dataset(
        "cue_recall", tmp_path / "ds", 2, seed=6, noise=noise, successes_only=True, progress=False
    )
    assert rate == 0.5
    ds = read_dataset(root, "local/cue_recall")
    assert ds.num_episodes == 2
    for episode, seed in enumerate([6, 9]):  # episode i is the i-th successful seed, frame for frame
        observations, _ = rollout(CueRecall(), NoisyExpert(cue_recall_expert, noise, seed=seed), seed)
        assert ds.meta.episodes[episode]["length"] == len(observations) - 1
        start = ds.meta.episodes[episode]["dataset_from_index"]
        stored = np.stack([ds[start + t]["observation.state"].numpy() for t in range(len(observations) - 1)])
        np.testing.assert_allclose(stored, np.stack([o["agent_pos"] for o in observations[:-1]]), rtol=1e-6)


def test_successes_only_gives_up_after_twice_the_episodes_in_attempts_and_names_the_fix(tmp_path, capsys):
    # Env seeds 2-5 all fail at noise 3.0 (see the test above): 2 episodes get 4 attempts, none succeeds.
    message = r"succeeded on 0 of 4 attempts \(env seeds 2\.\.5, noise 3\.0\).*--successes_only=false"
    with pytest.raises(TooFewSuccesses, match=message):
        collect_dataset("cue_recall", tmp_path / "ds", 2, seed=2, noise=3.0, successes_only=True, progress=False)
    assert not (tmp_path / "ds").exists()  # removed, so the suggested rerun can write there
    flags = ["--env.type=cue_recall", "--episodes=2", "--noise=3", "--successes_only=true", "--progress=false"]
    assert main([*flags, "--seed=2", f"--root={tmp_path / 'cli'}"]) == 1
    assert "--successes_only=false" in capsys.readouterr().err
    # Seeds 6-9 give 2 successes in 4 attempts: a success rate of 0.5 is below --min_success (0.98), which
    # does not apply here, since the dataset holds successes only.
    assert main([*flags, "--seed=6", f"--root={tmp_path / 'ok'}"]) == 0
    assert "wrote 2 episodes (its successes only)" in capsys.readouterr().out


def test_collect_cli_takes_lerobot_eval_env_flags(tmp_path, capsys):
    ok = ["--env.type=cue_recall", "--env.cue_steps=1", "--episodes=2", f"--root={tmp_path / 'ok'}", "--progress=false"]
    assert main(ok) == 0
    assert "expert success 1.000" in capsys.readouterr().out
    meta = read_dataset(tmp_path / "ok", "local/cue_recall")
    assert meta.num_episodes == 2
    # A broken expert (huge noise) must fail loudly, while still writing its episodes.
    bad = ["--env.type=cue_recall", "--episodes=4", f"--root={tmp_path / 'bad'}", "--progress=false", "--noise=5"]
    assert main(bad) == 1
    assert read_dataset(tmp_path / "bad", "local/cue_recall").num_episodes == 4
    with pytest.raises(SystemExit, match="n_targets"):  # a field the env does not have
        main(["--env.type=cue_recall", "--env.n_targets=4", "--episodes=1", f"--root={tmp_path / 'x'}"])
    with pytest.raises(SystemExit, match="no scripted expert"):
        main(["--env.type=aloha", "--episodes=1", f"--root={tmp_path / 'y'}"])


# --- LeRobot plumbing -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env_type", "kwargs", "expected"),
    [
        ("cue_recall", {}, {"observation.state": (2, 5)}),
        (
            "cue_recall",
            {"obs_type": "pixels_agent_pos"},
            {"observation.state": (2, 5), "observation.image": (2, 3, 32, 32)},
        ),
        ("reacher_memory", {"episode_length": 20}, {"observation.state": (2, 12)}),
    ],
)
def test_make_env_vector_rollout(env_type, kwargs, expected):
    check_vector_env_rollout(env_type, expected, **kwargs)


def test_config_features_follow_knobs():
    cfg = CueRecallEnv(n_choices=5, obs_type="pixels_agent_pos", observation_height=24, observation_width=40)
    assert cfg.features["agent_pos"].shape == (7,)
    assert cfg.features["pixels"].shape == (24, 40, 3)
    assert cfg.gym_kwargs["max_episode_steps"] == cfg.episode_length
    assert cfg.gym_id == "gym_cue_recall/CueRecall-v0"
    reacher_cfg = ReacherMemoryEnv()
    assert "pixels" not in reacher_cfg.features and reacher_cfg.fps == 50
    assert reacher_cfg.gym_id == "gym_reacher_memory/ReacherMemory-v0"


def test_importing_envs_does_not_import_mujoco():
    code = "import sys, lerobot_vpwem.envs; assert 'mujoco' not in sys.modules, 'mujoco imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
