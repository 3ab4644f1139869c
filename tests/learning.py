"""In-process train + evaluate loop for the learning test.

The data path is LeRobot's own (LeRobotDataset with the policy's delta timestamps, its pre/post processors,
and `lerobot_eval.eval_policy` on the registered env); only the optimisation loop is local, so that a
few hundred steps fit in a CPU test: the tiny dataset is decoded once and batches are drawn from memory.
"""

from __future__ import annotations

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.envs.utils import env_to_policy_features
from lerobot.policies.factory import make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy

from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy


def load_samples(root, config: VpwemConfig) -> tuple[dict[str, torch.Tensor], LeRobotDatasetMetadata]:
    meta = LeRobotDatasetMetadata("local/learning", root=root)
    dataset = LeRobotDataset("local/learning", root=root, delta_timestamps=resolve_delta_timestamps(config, meta))
    loader = torch.utils.data.DataLoader(dataset, batch_size=len(dataset), shuffle=False, num_workers=0)
    batch = next(iter(loader))
    return {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}, meta


def train(root, env_cfg, steps: int, seed: int, batch_size: int = 32, **config_kwargs):
    torch.manual_seed(seed)
    features = env_to_policy_features(env_cfg)
    config = VpwemConfig(
        input_features={k: v for k, v in features.items() if k != "action"},
        output_features={"action": features["action"]},
        device="cpu",
        **config_kwargs,
    )
    samples, meta = load_samples(root, config)
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=meta.stats)
    samples = {k: v for k, v in preprocessor(samples).items() if isinstance(v, torch.Tensor)}
    policy = VpwemPolicy(config, dataset_meta=meta)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, steps)
    n_samples = samples["action"].shape[0]
    policy.train()
    for _ in range(steps):
        index = torch.randint(0, n_samples, (batch_size,))
        loss, _ = policy({k: v[index] for k, v in samples.items()})
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.trainable_parameters(), config.optimizer_grad_clip_norm)
        optimizer.step()
        scheduler.step()
        policy.update()
    return policy, preprocessor, postprocessor


def success_rate(policy, preprocessor, postprocessor, env_cfg, n_episodes: int, batch_size: int, start_seed: int):
    envs = env_cfg.create_envs(n_envs=batch_size)
    env = envs[env_cfg.type][0]
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    policy.eval()
    with torch.no_grad():
        info = eval_policy(env, policy, env_pre, env_post, preprocessor, postprocessor, n_episodes, start_seed=start_seed)
    env.close()
    return info["aggregated"]["pc_success"] / 100.0
