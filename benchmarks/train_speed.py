"""Training step time: stock ``lerobot-train`` vs ``lerobot-vpwem-train`` (in-memory dataset), same flags.

For each configuration, the same VPWEM run (task flags, batch, seed) is trained for ``--steps`` steps by
both entry points, one after the other on this machine, and the step time is read from LeRobot's own
training log (``updt_s`` + ``data_s``, averaged over the log windows after the first). Reported as ratios
measured side by side. Configurations:

* ``mikasa_stock``: the MIKASA-Robo RememberColor3 quick-budget configuration (state mode, batch 64, 100 demos),
  exactly the flags of ``benchmarks/mikasa_memory.py``.
* ``cue_recall_delay38``: the CueRecall delay-38 configuration of ``benchmarks/baselines_cue_recall.py``
  (batch 32, 60 demos).

    python benchmarks/train_speed.py                 # both, 200 steps each
    python benchmarks/train_speed.py --configs mikasa_stock --steps 300

Writes ``--out`` (default ``outputs/bench_train_speed``): results.json and results.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import shutil
import statistics
import sys
from pathlib import Path

import baselines_cue_recall
import mikasa_memory
from runner import Budget, Task, _dataset

from lerobot_cli import command_line, lerobot_train, machine

CONFIGS: dict[str, tuple[Task, Budget, tuple[str, ...]]] = {
    # Step time does not depend on the demo count: 100 demos (the quick budget collects 500) keep setup short.
    "mikasa_stock": (
        mikasa_memory.TASKS["stock"],
        dataclasses.replace(mikasa_memory.BUDGETS["quick"], episodes=100),
        mikasa_memory.BASE_FLAGS,
    ),
    "cue_recall_delay38": (
        baselines_cue_recall.TASK,
        baselines_cue_recall.BUDGETS["quick"],
        baselines_cue_recall.BENCHMARK.base_flags,
    ),
}
ENTRY_POINTS = ("lerobot-train", "lerobot-vpwem-train")
LOG_LINE = re.compile(r"updt_s:([0-9.]+) data_s:([0-9.]+)")


def step_times(log: Path) -> dict:
    """Mean update and data-loading seconds per step over the log windows after the first."""
    windows = [(float(u), float(d)) for u, d in LOG_LINE.findall(log.read_text())][1:]
    if not windows:
        raise SystemExit(f"no step timings in {log}: train for more than two log windows")
    update = statistics.fmean(u for u, _ in windows)
    data = statistics.fmean(d for _, d in windows)
    losses = re.findall(r"step:\S+ .*?loss:([0-9.]+)", log.read_text())
    return {"updt_s": round(update, 4), "data_s": round(data, 4), "step_s": round(update + data, 4), "losses": losses}


def train(entry: str, dataset: Path, out: Path, steps: int, batch_size: int, flags: list[str]) -> dict:
    """One run with ``entry``, both with the benchmarks' one loader worker (same flags: the same losses)."""
    _, wall = lerobot_train(
        dataset, out, steps, batch_size, seed=1, policy_flags=flags, entry_point=entry, log_freq=max(steps // 8, 1)
    )
    shutil.rmtree(out / "checkpoints", ignore_errors=True)
    return {**step_times(out.with_suffix(".log")), "wall_s": round(wall, 1), "entry_point": entry}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default=",".join(CONFIGS))
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_train_speed"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {"datasets": {}, "runs": {}}
    rows = []
    for name in args.configs.split(","):
        task, budget, base_flags = CONFIGS[name]
        dataset = _dataset(task, budget, args.out, results)
        flags = [*base_flags, *task.policy_flags]
        timings = {}
        for entry in ENTRY_POINTS:
            timings[entry] = train(entry, dataset, args.out / "runs" / f"{name}_{entry}", args.steps, budget.batch_size, flags)
            results["runs"][f"{name}/{entry}"] = timings[entry]
            results_path.write_text(json.dumps(results, indent=2))
        stock, fast = timings["lerobot-train"], timings["lerobot-vpwem-train"]
        rows.append(
            f"| {name} | {budget.batch_size} | {stock['data_s']:.3f} + {stock['updt_s']:.3f} = {stock['step_s']:.3f} | "
            f"{fast['data_s']:.3f} + {fast['updt_s']:.3f} = {fast['step_s']:.3f} | {stock['step_s'] / fast['step_s']:.1f}x | "
            f"{'yes' if stock['losses'] == fast['losses'] else 'no'} ({len(stock['losses'])} logged) |"
        )
    text = "\n".join(
        [
            f"`{command_line(sys.argv)}`: {args.steps} steps per run, seed 1; {machine()}. Step time = LeRobot's "
            "logged data_s + updt_s, mean over the log windows after the first; both runs of a row back to back, "
            "both with --num_workers=1.",
            "",
            "| configuration | batch | lerobot-train s/step | lerobot-vpwem-train s/step | speed-up | same losses |",
            "|---|---|---|---|---|---|",
            *rows,
        ]
    )
    (args.out / "results.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
