"""The paper's baselines and both VPWEM backbones in one harness: same data, same step budget, same seeds.

Rows: DP with working memory only at context L = 2, 8, 32 (the paper's "longer context" comparison),
DP-PTP (L = 8, past-action tokens in the loss, test-time selection among 4 sampled chunks by agreement
with the executed actions), MaIL (Mamba denoiser, no episodic memory), MaIL-VPWEM, DP-VPWEM, and LeRobot's
built-in ``diffusion`` policy (its U-Net at a CPU-sized width, sampled with 10 DDIM steps, fed the same
state + cube features).

Tasks: ``gap30`` (MIKASA RememberColor3, cue 5 steps, 30-step delay, 55 steps: the cue is out of even the
L = 32 window at every choice step but the first) and ``reacher`` (the MuJoCo Reacher memory smoke task;
all rows but LeRobot diffusion, which needs an image or ``observation.environment_state``).

On ``gap30`` the table is the MIKASA benchmark's (``mikasa_memory.py``) extended: the same task, data, flags and
trainer, and the same default ``--out``, so the runs both record are trained once. Its DP at L = 2 is the MIKASA
row ``DP (memory off)``, and it adds two MIKASA rows next to the paper's recipe (``DP-VPWEM``): the defaults +
recall, and the headline row (the cubes read as objects, the memory in their query).

    python benchmarks/baselines.py --tasks gap30 --steps 12000    # the MIKASA gap30 budget, all rows, 3 seeds
    python benchmarks/baselines.py --tasks reacher --variants "DP-VPWEM,DP (L=2)"

Writes ``--out`` (default ``outputs/bench_mikasa``): results.json, summary.json, results.md, success.png.
"""

from __future__ import annotations

import mikasa_memory
import runner
from runner import Task, Variant

BUDGETS = mikasa_memory.BUDGETS
BASE_FLAGS = mikasa_memory.BASE_FLAGS
TASKS = {
    "gap30": mikasa_memory.TASKS["gap30"],
    "reacher": Task("reacher", "reacher_memory", {}, ("--policy.max_history_frames=50",)),
}


def _dp(context: int, *extra: str) -> tuple[str, ...]:
    return ("--policy.use_episodic_memory=false", f"--policy.n_obs_steps={context}", *extra)


ROWS = [
    Variant("DP (L=2)", _dp(2)),
    Variant("DP (L=8)", _dp(8)),
    Variant("DP (L=32)", _dp(32)),
    Variant("DP-PTP (L=8)", _dp(8, "--policy.ptp_num_samples=4")),
    Variant("MaIL", ("--policy.use_episodic_memory=false",), policy_type="mail_vpwem"),
    Variant("MaIL-VPWEM", (), policy_type="mail_vpwem"),
    Variant("DP-VPWEM", ()),
    Variant(
        "LeRobot diffusion",
        (
            "--policy.down_dims=[64,128,256]",
            "--policy.n_action_steps=4",
            "--policy.noise_scheduler_type=DDIM",  # 10 DDIM steps: 100 DDPM U-Net passes per chunk are too slow on CPU
            "--policy.num_inference_steps=10",
            "--policy.optimizer_lr=1e-3",
            "--policy.scheduler_warmup_steps=100",
        ),
        policy_type="diffusion",
    ),
]
# LeRobot's diffusion needs an image or `observation.environment_state`; the Reacher task has only a state.
ROWS_WITHOUT_DIFFUSION = [row for row in ROWS if row.policy_type != "diffusion"]
# gap30: DP at L = 2 is the MIKASA benchmark's memory-off row (the same flags: L = 2 is the default), and two
# MIKASA rows join the paper's DP-VPWEM: the defaults + recall, and the headline (the cubes read as objects, the
# memory in their query).
DP_VPWEM = next(row for row in ROWS if row.name == "DP-VPWEM")
GAP30_ROWS = [
    *(mikasa_memory.MEMORY_OFF if row.name == "DP (L=2)" else row for row in ROWS[: ROWS.index(DP_VPWEM) + 1]),
    mikasa_memory.VPWEM_ENCODER_GRAD_GATE_RECON,
    mikasa_memory.VPWEM_RECIPE_MEMORY_IN_QUERY,
    *ROWS[ROWS.index(DP_VPWEM) + 1 :],
]
VARIANTS = {"gap30": GAP30_ROWS, "reacher": ROWS_WITHOUT_DIFFUSION}


BENCHMARK = runner.Benchmark(
    title="Baselines vs DP-VPWEM / MaIL-VPWEM",
    description=__doc__,
    default_out=mikasa_memory.BENCHMARK.default_out,
    budgets=BUDGETS,
    tasks=TASKS,
    variants=VARIANTS,
    base_flags=BASE_FLAGS,
    trainer=mikasa_memory.BENCHMARK.trainer,
)


if __name__ == "__main__":
    runner.main(BENCHMARK)
