"""Policy flag presets and benchmark rows shared by the CPU-sized benchmarks."""

from runner import Variant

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

# Lei et al.'s memory recipe: the episodic memory read as the compressor outputs it, memory frames encoded
# without gradient, no write gate, no BPTT, no memory fusion, no auxiliary loss (these options otherwise default
# to what the seed sweep showed to make memory use reliable, `memory_recipe`). The benchmarks whose rows measure
# the paper's DP-VPWEM / MaIL-VPWEM and its ablations start from it; a row's own flags (e.g.
# `--policy.memory_norm=batch`) come later and override it.
PAPER_MEMORY_FLAGS = (
    "--policy.memory_norm=none",
    "--policy.memory_encoder_grad=false",
    "--policy.memory_gate=false",
    "--policy.compressor_bptt_pushes=0",
    "--policy.memory_fusion=none",
    "--policy.observation_reconstruction_weight=0",
)

# The memory fixes of the CueRecall seed sweep (docs/memory_sweep.md), as rows on top of PAPER_MEMORY_FLAGS:
# batch-norm made memory use emerge on 9 of 10 seeds at delay 38, with the encoder gradient on 10 of 10.
# The seed sweep and the MIKASA benchmark run the same rows.
MEMORY_BATCH_NORM = ("--policy.memory_norm=batch",)
# DP-VPWEM's default memory recipe (`VpwemConfig.memory_recipe`) spelled out, for rows that start from
# PAPER_MEMORY_FLAGS: the memory-path half (what a frozen encoder's stage 2 keeps) and the encoder half.
RECIPE_MEMORY_PATH = (
    *MEMORY_BATCH_NORM,
    "--policy.memory_gate=true",
    "--policy.memory_gate_first_write=full",
    "--policy.compressor_bptt_pushes=20",
    "--policy.memory_fusion=mlp",
)
RECIPE_ENCODER = ("--policy.memory_encoder_grad=true", "--policy.observation_reconstruction_weight=1")
BN_ENCODER_GRAD = (*MEMORY_BATCH_NORM, "--policy.memory_encoder_grad=true")
VPWEM_BN = Variant("DP-VPWEM memory batch-norm", MEMORY_BATCH_NORM)
VPWEM_BN_ENCODER_GRAD = Variant("DP-VPWEM memory batch-norm + encoder grad", BN_ENCODER_GRAD)
