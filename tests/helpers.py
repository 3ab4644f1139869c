"""Small builders shared by the tests: configs, synthetic batches (no dataset needed), and CLI runners."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_vpwem.policies.vpwem.configuration_vpwem import MemoryPolicyConfig, VpwemConfig
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

STATE_DIM, ACTION_DIM = 5, 2


def tiny_config(
    images: bool = False, config_cls: type[MemoryPolicyConfig] = VpwemConfig, **overrides
) -> MemoryPolicyConfig:
    features = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
    if images:
        features["observation.images.cam"] = PolicyFeature(FeatureType.VISUAL, (3, 24, 24))
    kwargs = dict(
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        device="cpu",
        dim_model=32,
        compressor_heads=2,
        cache_size=4,
        max_history_frames=24,
        subsample_ratio=3,
        num_train_timesteps=10,
        spatial_softmax_num_keypoints=8,
        vision_backbone="resnet18",
    )
    if issubclass(config_cls, VpwemConfig):  # the transformer denoiser's own fields
        kwargs.update(denoiser_layers=2, denoiser_heads=2)
    kwargs.update(overrides)
    return config_cls(**kwargs)


def tiny_policy(seed: int = 0, fps: int = 10, policy_cls: type[VpwemPolicy] = VpwemPolicy, **overrides) -> VpwemPolicy:
    torch.manual_seed(seed)
    policy = policy_cls(tiny_config(config_cls=policy_cls.config_class, **overrides))
    policy.config.dataset_fps = fps
    return policy


def history_batch(config: VpwemConfig, episodes: dict[str, torch.Tensor], current: torch.Tensor, fps: int = 10):
    """Slice LeRobot-style training samples out of whole episodes.

    episodes: key -> (B, E, ...) one episode per row; current: (B,) frame index per row. History offsets are
    clamped at the episode start with `*_is_pad` flags, exactly as LeRobotDataset does.
    """
    offsets = torch.tensor(config.observation_delta_indices)
    frames = current[:, None] + offsets[None, :]  # (B, T)
    is_pad = frames < 0
    index = frames.clamp(min=0)
    batch = {}
    for key, value in episodes.items():
        gather = index.view(*index.shape, *([1] * (value.dim() - 2))).expand(-1, -1, *value.shape[2:])
        batch[key] = value.gather(1, gather)
        batch[f"{key}_is_pad"] = is_pad
    batch["action"] = torch.randn(current.shape[0], config.n_action_tokens, config.action_feature.shape[0])
    batch["action_is_pad"] = torch.zeros(current.shape[0], config.n_action_tokens, dtype=torch.bool)
    batch["timestamp"] = current.float() / fps
    return batch


def train_batch(policy, batch_size=4, length=30, images=False):
    current = torch.randint(0, length, (batch_size,))
    episodes = {"observation.state": torch.randn(batch_size, length, STATE_DIM)}
    if images:
        episodes["observation.images.cam"] = torch.rand(batch_size, length, 3, 24, 24)
    return history_batch(policy.config, episodes, current)


def frame(batch_size=2, images=False):
    obs = {"observation.state": torch.randn(batch_size, STATE_DIM)}
    if images:
        obs["observation.images.cam"] = torch.rand(batch_size, 3, 24, 24)
    return obs


# --- LeRobot's real entry points, in subprocesses (offline) -------------------------------------------------
BIN = Path(sys.executable).parent
TINY_POLICY = [
    "--policy.device=cpu",
    "--policy.dim_model=32",
    "--policy.compressor_heads=2",
    "--policy.spatial_softmax_num_keypoints=8",
    "--policy.max_history_frames=20",
    "--policy.num_train_timesteps=5",
]


def run_cli(command: list[str], cwd: Path, extra_env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, **(extra_env or {})}
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{' '.join(command)}\n--- stdout\n{result.stdout[-4000:]}\n--- stderr\n{result.stderr[-6000:]}"
    return result


TINY_TRANSFORMER_DENOISER = ["--policy.denoiser_layers=1", "--policy.denoiser_heads=2"]  # vpwem only


def cli_train(
    tmp_path: Path,
    dataset: Path,
    out: str,
    *extra: str,
    policy_type: str = "vpwem",
    extra_env: dict | None = None,
    repo_id: str = "local/cue_recall",
) -> Path:
    """4 steps of lerobot-train on a local dataset (cue_recall by default), checkpoints at steps 2 and 4.
    Returns the output dir."""
    run_cli(
        [
            str(BIN / "lerobot-train"),
            f"--policy.type={policy_type}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={dataset}",
            f"--output_dir={tmp_path / out}",
            "--steps=4",
            "--save_freq=2",
            "--batch_size=4",
            "--num_workers=0",
            "--log_freq=1",
            *TINY_POLICY,
            *(TINY_TRANSFORMER_DENOISER if policy_type == "vpwem" else []),
            *extra,
        ],
        tmp_path,
        extra_env,
    )
    return tmp_path / out


def cli_eval(tmp_path: Path, checkpoint: Path, *extra: str, env_type: str = "cue_recall") -> dict:
    """lerobot-eval of a checkpoint on an env (cue_recall by default; CPU, batches of 2). Returns eval_info.json."""
    run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            f"--env.type={env_type}",
            "--eval.batch_size=2",
            "--policy.device=cpu",
            f"--output_dir={tmp_path / 'eval'}",
            *extra,
        ],
        tmp_path,
    )
    return json.loads((tmp_path / "eval" / "eval_info.json").read_text())


def rollout(env, policy, seed, options=None):
    """Observations (including the final one) and infos of one episode of ``policy(env) -> action``."""
    obs, info = env.reset(seed=seed, options=options)
    observations, infos = [obs], [info]
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(env))
        observations.append(obs)
        infos.append(info)
        done = terminated or truncated
    return observations, infos


def assert_same_actions(first: VpwemPolicy, second: VpwemPolicy, observations: list[dict]) -> None:
    """Both policies, run from reset with the same sampling noise, return bit-identical actions."""
    outputs = []
    for policy in (first, second):
        policy.eval().reset()
        torch.manual_seed(5)
        outputs.append(torch.stack([policy.select_action(o) for o in observations]))
    torch.testing.assert_close(outputs[0], outputs[1], rtol=0, atol=0)


def mikasa_skip_reason() -> str | None:
    """Why the MIKASA tests cannot run here (None when they can): ManiSkill / MIKASA missing, or no Vulkan."""
    missing = [name for name in ("mani_skill", "mikasa_robo_suite") if importlib.util.find_spec(name) is None]
    if missing:
        return f"{', '.join(missing)} not installed: run `sudo bash scripts/install_mikasa.sh`"
    from lerobot_vpwem.envs.vulkan import vulkan_device_error

    error = vulkan_device_error()
    if error:
        return f"SAPIEN finds no Vulkan device ({error}): run `sudo bash scripts/install_mikasa.sh`"
    return None


def robosuite_skip_reason(pixels: bool = False) -> str | None:
    """Why the robosuite (long_square) tests cannot run here (None when they can): robosuite missing, or with
    ``pixels`` no MuJoCo offscreen rendering (EGL / OSMesa)."""
    if importlib.util.find_spec("robosuite") is None:
        return "robosuite not installed: run `bash scripts/install_robosuite.sh` (pip install -e '.[robosuite]')"
    if pixels:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        try:
            renderer = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8)
        except Exception as error:  # noqa: BLE001 - any GL failure means no rendering here
            return f"MuJoCo cannot render offscreen with MUJOCO_GL={os.environ['MUJOCO_GL']}: {error}"
        renderer.close()
    return None


def check_vector_env_rollout(env_type: str, expected: dict[str, tuple], **env_kwargs) -> None:
    """Build ``env_type`` through LeRobot's ``make_env`` (2 rows), check that the policy features are exactly
    ``expected`` minus the batch axis, and run one random-action episode checking LeRobot's observation
    shapes each step, termination at the last step only, and a bool ``is_success`` in ``final_info``."""
    import gymnasium as gym
    import numpy as np
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = make_env_config(env_type, **env_kwargs)
    policy_features = env_to_policy_features(cfg)
    assert {k: v.shape for k, v in policy_features.items() if k != "action"} == {k: v[1:] for k, v in expected.items()}
    envs = make_env(cfg, n_envs=2)
    vec = envs[env_type][0]
    assert isinstance(vec, gym.vector.VectorEnv) and vec.num_envs == 2
    assert vec.call("_max_episode_steps") == (cfg.episode_length,) * 2
    assert all(isinstance(s, str) for s in vec.call("task_description") + vec.call("task"))
    obs, _ = vec.reset(seed=[0, 1])
    rng = np.random.default_rng(0)
    for step in range(cfg.episode_length):
        batch = preprocess_observation(obs)
        assert {k: tuple(v.shape) for k, v in batch.items()} == expected
        obs, _, terminated, truncated, info = vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
        assert terminated.any() == (step == cfg.episode_length - 1)
    assert info["final_info"]["is_success"].dtype == bool
    vec.close()
