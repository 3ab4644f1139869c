"""End-to-end learning on a memory task that a memory-less policy provably cannot solve.

CueRecall shows the target only in frames 0-1, and the expert does not move before frame 12, so at the go
step nothing in a 2-frame window says where to go: the memory-off DP is at chance (1/3). VPWEM must carry
the cue through its episodic memory for 10+ frames.
"""

import pytest

from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.envs.configs import CueRecallEnv

from learning import success_rate, train

SMALL_VPWEM = dict(
    dim_model=64,
    denoiser_layers=2,
    denoiser_heads=4,
    compressor_heads=4,
    compressor_layers=2,
    cache_size=8,
    max_history_frames=20,
    subsample_ratio=2,
    num_train_timesteps=20,
    n_action_steps=4,
    memory_dropout=0.1,
    ema_decay=0.99,
    optimizer_lr=1e-3,
    scheduler_warmup_steps=20,
)


@pytest.mark.slow
def test_vpwem_learns_the_cue_and_memory_off_stays_at_chance(tmp_path):
    env_cfg = CueRecallEnv()
    root, expert = collect_dataset("cue_recall", tmp_path / "data", n_episodes=60, seed=0, progress=False)
    assert expert == 1.0
    rates = {}
    for memory in (True, False):
        policy, pre, post = train(root, env_cfg, steps=800, seed=1, use_episodic_memory=memory, **SMALL_VPWEM)
        rates[memory] = success_rate(policy, pre, post, env_cfg, n_episodes=30, batch_size=10, start_seed=1000)
    print(f"success: VPWEM {rates[True]:.2f}, memory-off {rates[False]:.2f}")
    assert rates[True] >= 0.8
    assert rates[False] <= 0.55
    assert rates[True] - rates[False] >= 0.35
