"""robosuite Long-Horizon Square: DP-VPWEM vs memory-off DP vs DP-PTP (L = 8), same data, budget and seeds.

Task ``lhsq`` (``--env.type=long_square``, state mode, the controller's delta actions; ``lhsq_absolute``: the
end-effector pose to reach, ``--env.action_mode=absolute``; ``lerobot_vpwem/envs/long_square.py``): put the nut on
the square peg, rest at home, then move it to the peg farther from where it started: once the robot is home
only the first ~30 frames (before the nut is lifted) tell the target peg. Strict staged success; a policy
that gets every step right but guesses the peg scores 1/2 of the episodes it completes. Episodes are capped
at 400 steps (the noisy expert needs ~290 on average; 57 of 60 of its episodes succeed). The demos are the
expert's successes only: a failed attempt is discarded and the next env seed tried (the smoke budget, whose
episodes are too short to finish, keeps every episode).

Every run is ``lerobot-vpwem-train`` (the same losses as ``lerobot-train``, faster here; ``--trainer`` picks
another) then ``lerobot-eval`` on env seeds disjoint from the demos'.

    python benchmarks/long_square.py                         # quick budget, 3 seeds, all rows, lhsq_absolute
    python benchmarks/long_square.py --tasks lhsq            # the same with the controller's delta actions
    python benchmarks/long_square.py --variants "DP-VPWEM" --seeds 1

Writes ``--out`` (default ``outputs/bench_long_square``): results.json (every run), summary.json, results.md
and success.png. Reruns skip finished runs. Needs ``scripts/install_robosuite.sh``.
"""

from __future__ import annotations

import baselines
import mikasa_memory
import runner
from runner import Budget, Task

EPISODE_LENGTH = 400
BUDGETS = {
    # A check that every stage runs (the tests use it; 30-step episodes, the expert cannot finish); its
    # numbers mean nothing.
    "smoke": Budget(
        episodes=2, steps=4, batch_size=4, seeds=(1,), eval_episodes=2, flags=("--policy.num_train_timesteps=10",),
        env={"episode_length": 30},
    ),
    # Sized for 2 CPU cores: one run (train + a 20-episode eval) takes ~10 min.
    "quick": Budget(
        episodes=50, steps=1500, batch_size=32, seeds=(1, 2, 3), eval_episodes=20, successful_demos_only=True
    ),
}
# The MIKASA CPU configuration, replanning every 8 steps (motions here last tens of steps, and a 400-step
# episode would otherwise cost 200 chunk samplings) with 10 DDIM steps at inference.
BASE_FLAGS = (
    *(flag for flag in mikasa_memory.BASE_FLAGS if not flag.startswith("--policy.n_action_steps=")),
    "--policy.n_action_steps=8",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_inference_steps=10",
)
# The whole episode is the history; memory frames every 10 steps (the nut's start is visible for ~30).
HISTORY = mikasa_memory.history_flags(EPISODE_LENGTH, ratio=10, sampling="strided")
TASKS = {
    "lhsq": Task("lhsq", "long_square", {"episode_length": EPISODE_LENGTH}, HISTORY),
    # The same task with the end-effector pose to reach as the action (``--env.action_mode=absolute``).
    "lhsq_absolute": Task(
        "lhsq_absolute", "long_square", {"episode_length": EPISODE_LENGTH, "action_mode": "absolute"}, HISTORY
    ),
}
_DP_PTP = next(row for row in baselines.ROWS if row.name == "DP-PTP (L=8)")
VARIANTS = {task: [mikasa_memory.VPWEM, mikasa_memory.MEMORY_OFF, _DP_PTP] for task in TASKS}

BENCHMARK = runner.Benchmark(
    title="robosuite Long-Horizon Square: DP-VPWEM vs memory-off DP vs DP-PTP",
    description=__doc__,
    default_out="outputs/bench_long_square",
    budgets=BUDGETS,
    tasks=TASKS,
    variants=VARIANTS,
    base_flags=BASE_FLAGS,
    chance=None,
    trainer="lerobot-vpwem-train",
    # Absolute poses: with the same 50 demos and 6000 steps the memory-off DP puts the nut on the first peg in 6
    # of 20 episodes, against 0 of 20 with delta actions (docs/results/long_square.md).
    default_tasks=("lhsq_absolute",),
)


if __name__ == "__main__":
    runner.main(BENCHMARK)
