"""Main demo: DP-VPWEM vs the same DP without episodic memory on CueRecall, through LeRobot's own CLIs.

CueRecall: a pointer must end on one of 3 targets; the target is shown only in frames 0-1 and the expert
holds the pointer still until frame 12, so nothing in a short window says where to go and a memory-less
policy can do no better than chance (1/3). The runner collects the expert's demos into a local
LeRobotDataset, trains both policies with ``lerobot-train`` (same encoder, denoiser, data, steps and seed)
and evaluates both with ``lerobot-eval`` on fresh env seeds (10000+).

    python benchmarks/demo.py                   # ~16 min on 2 CPU cores beside another job
    python benchmarks/demo.py --budget full     # 4x the steps, 2x the demos
    python benchmarks/demo.py --device cuda

Writes ``--out`` (default ``outputs/demo_cue_recall``): results.json, summary.json, results.md, success.png.
"""

from __future__ import annotations

import runner
from presets import CUE_RECALL_CPU_FLAGS
from runner import Budget, Task, Variant

SEED = (1000,)
BUDGETS = {
    "smoke": Budget(episodes=4, steps=4, batch_size=4, seeds=SEED, eval_episodes=2),
    "quick": Budget(episodes=60, steps=1500, batch_size=32, seeds=SEED, eval_episodes=50),
    "full": Budget(episodes=120, steps=6000, batch_size=32, seeds=SEED, eval_episodes=50),
}
# 20-frame episodes: the whole history is 20 frames; one memory frame per 2 (the cue frames 0-1 among them).
TASK = Task("cue_recall", "cue_recall", {}, ("--policy.max_history_frames=20", "--policy.subsample_ratio=2"))
VARIANTS = [Variant("DP-VPWEM"), Variant("DP (memory off)", ("--policy.use_episodic_memory=false",))]

BENCHMARK = runner.Benchmark(
    title="Main demo: DP-VPWEM vs memory-off DP on CueRecall",
    description=__doc__,
    default_out="outputs/demo_cue_recall",
    budgets=BUDGETS,
    tasks={TASK.name: TASK},
    variants={TASK.name: VARIANTS},
    base_flags=CUE_RECALL_CPU_FLAGS,
    chance=1 / 3,
)


if __name__ == "__main__":
    runner.main(BENCHMARK)
