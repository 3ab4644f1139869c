"""Policy flag presets shared by the CPU-sized benchmarks."""

# A CPU-sized VPWEM for CueRecall (main demo, CueRecall baselines, seed sweep): the paper's structure (L=2,
# M=2, N=2, S=8, DDPM, EMA) at width 64 and denoiser depth 2, 20 diffusion steps; tasks add the history flags.
CUE_RECALL_CPU_FLAGS = (
    "--policy.dim_model=64",
    "--policy.denoiser_layers=2",
    "--policy.compressor_heads=4",
    "--policy.num_train_timesteps=20",
    "--policy.n_action_steps=4",
    "--policy.memory_dropout=0.1",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=20",
    "--policy.ema_decay=0.99",
)
