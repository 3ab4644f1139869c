"""The baselines table on a CPU-sized memory task: CueRecall with a 38-step cue-to-go delay.

The rows of ``baselines.py`` except LeRobot's ``diffusion`` (DP at L = 2, 8, 32, DP-PTP, MaIL, MaIL-VPWEM,
DP-VPWEM) and a memory-dropout ablation of DP-VPWEM, on the main demo's pointer task stretched so that no
working-memory window in the table reaches the cue: the target is shown for the first 2 of 50 steps and the
pointer must move to it from step 40 on. At step 40 even the L = 32 window starts at step 9, so no
memory-less row can do better than chance (1/3).

LeRobot's ``diffusion`` cannot train on this task: LeRobotDataset stores a feature of shape (1,) as a
scalar, so the 1-D pointer action comes back as (B, T) without its last axis and its U-Net fails on the
shape (our policies put the axis back, ``policies/vpwem/batch.py``); it needs an image or an
``environment_state`` too. It is in the MIKASA table (``baselines.py``).

MIKASA's rows (``baselines.py``) need GPU-sized training; these fit 2 CPU cores, so this is where the
table's shape is measured without a GPU.

    python benchmarks/baselines_cue_recall.py                 # quick budget, all rows, 3 seeds
    python benchmarks/baselines_cue_recall.py --seeds 1 --variants "DP-VPWEM,DP (L=32)"

Writes ``--out`` (default ``outputs/bench_baselines_cue_recall``): results.json, summary.json, results.md,
success.png.
"""

from __future__ import annotations

import baselines
import runner
from runner import Budget, Task, Variant

from presets import CUE_RECALL_CPU_FLAGS, PAPER_MEMORY_FLAGS

BUDGETS = {
    "smoke": Budget(episodes=3, steps=4, batch_size=4, seeds=(1,), eval_episodes=2),
    "quick": Budget(episodes=60, steps=1500, batch_size=32, seeds=(1, 2, 3), eval_episodes=50),
    "full": Budget(episodes=200, steps=10000, batch_size=64, seeds=(1, 2, 3), eval_episodes=100),
}

TASK = Task(
    "cue_recall_delay38",
    "cue_recall",
    {"cue_steps": 2, "go_step": 40, "episode_length": 50},
    # Whole-episode dense history: every training sample pushes the first frame of each 5-frame segment,
    # frame 0 (the cue) among them, exactly as inference does.
    (
        "--policy.max_history_frames=50",
        "--policy.subsample_ratio=5",
        "--policy.history_sampling=dense",
        "--policy.memory_frame_choice=first",
    ),
)

# Ablation: DP-VPWEM without whole-set memory dropout (0.1 in the CPU flags, 0.3 in the paper), which tests
# whether that dropout is what makes DP-VPWEM fail on some seeds of this task (README, "baselines on CueRecall").
NO_MEMORY_DROPOUT = Variant("DP-VPWEM (memory dropout 0)", ("--policy.memory_dropout=0",))

BENCHMARK = runner.Benchmark(
    title="Baselines vs DP-VPWEM / MaIL-VPWEM on CueRecall (delay 38)",
    description=__doc__,
    default_out="outputs/bench_baselines_cue_recall",
    budgets=BUDGETS,
    tasks={TASK.name: TASK},
    variants={TASK.name: [*baselines.ROWS_WITHOUT_DIFFUSION, NO_MEMORY_DROPOUT]},
    base_flags=(*CUE_RECALL_CPU_FLAGS, *PAPER_MEMORY_FLAGS),
    chance=1 / 3,
)


if __name__ == "__main__":
    runner.main(BENCHMARK)
