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

# Lei et al.'s memory recipe: the episodic memory read as the compressor outputs it and memory frames encoded
# without gradient (`memory_norm` and `memory_encoder_grad` otherwise default to what the seed sweep showed to
# make memory use reliable). The benchmarks whose rows measure the paper's DP-VPWEM / MaIL-VPWEM and its
# ablations start from it; a row's own flags (e.g. `--policy.memory_norm=batch`) come later and override it.
PAPER_MEMORY_FLAGS = ("--policy.memory_norm=none", "--policy.memory_encoder_grad=false")

# The memory fixes of the CueRecall seed sweep (docs/memory_sweep.md), as rows on top of PAPER_MEMORY_FLAGS:
# batch-norm made memory use emerge on 9 of 10 seeds, with the encoder gradient on 10 of 10 (DP-VPWEM's
# defaults). The seed sweep and the MIKASA benchmark run the same rows.
MEMORY_BATCH_NORM = ("--policy.memory_norm=batch",)
BN_ENCODER_GRAD = (*MEMORY_BATCH_NORM, "--policy.memory_encoder_grad=true")
VPWEM_BN = Variant("DP-VPWEM memory batch-norm", MEMORY_BATCH_NORM)
VPWEM_BN_ENCODER_GRAD = Variant("DP-VPWEM memory batch-norm + encoder grad", BN_ENCODER_GRAD)
