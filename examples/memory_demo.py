"""Main demo: VPWEM vs the memory-off DP on a memory task, through LeRobot's own CLIs.

1. The task's scripted expert (`lerobot-vpwem-collect`) writes a local LeRobotDataset.
2. `lerobot-train --policy.type=vpwem` trains DP-VPWEM and, with `--policy.use_episodic_memory=false`, the
   plain transformer DP with the same encoder and denoiser, on the same data for the same number of steps.
3. `lerobot-eval` evaluates both on fresh env seeds; the success table is printed and written to
   `<out>/results.md` / `results.json`, with a bar chart in `<out>/success.png`.

Tasks (`--env`):
- `cue_recall` (default, a few minutes on 2 CPU cores): the cue is visible in frames 0-1 only, and the
  pointer must move at frame 12 to the cued one of 3 targets; a memory-less policy is at chance (1/3).
- `reacher_memory`: MuJoCo Reacher-v5, the target (one of 3) is shown for the first 5 of 50 steps and the
  arm must reach it from step 15 on. It needs far more training than a CPU demo affords (see README).

MIKASA-Robo has its own benchmark with seeds and delay sweeps: `python benchmarks/mikasa_memory.py`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from tqdm import tqdm

from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.experiment import CUE_RECALL_CPU_FLAGS, EVAL_SEED, lerobot_eval, lerobot_train, machine

VARIANTS = {
    "DP-VPWEM": [],
    "DP (memory off)": ["--policy.use_episodic_memory=false"],
}
# Per task: demo sizes and a CPU-sized VPWEM. Both keep the paper's structure (L=2, M=2, N=2, S=8, DDPM,
# EMA) with a smaller width and denoiser depth so that training fits the demo's budget.
PRESETS = {
    "cue_recall": {
        "episodes": 60,
        "steps": 1500,
        "batch_size": 32,
        "policy": [*CUE_RECALL_CPU_FLAGS, "--policy.max_history_frames=20", "--policy.subsample_ratio=2"],
    },
    "reacher_memory": {
        "episodes": 100,
        "steps": 1500,
        "batch_size": 64,
        "policy": [
            "--policy.dim_model=128",
            "--policy.denoiser_layers=4",
            "--policy.max_history_frames=50",
            "--policy.optimizer_lr=3e-4",
            "--policy.scheduler_warmup_steps=100",
            "--policy.ema_decay=0.995",
        ],
    },
}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(PRESETS), default="cue_recall")
    parser.add_argument("--out", type=Path, default=None, help="default: outputs/demo_<env>")
    parser.add_argument("--episodes", type=int, default=None, help="expert demonstrations (default: per task)")
    parser.add_argument("--steps", type=int, default=None, help="training steps per policy (default: per task)")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000, help="training seed; eval uses env seeds from 10_000")
    parser.add_argument("--full", action="store_true", help="the longer configuration (4x steps, 2x demos)")
    args = parser.parse_args()
    preset = PRESETS[args.env]
    args.episodes = args.episodes or preset["episodes"] * (2 if args.full else 1)
    args.steps = args.steps or preset["steps"] * (4 if args.full else 1)
    args.batch_size = args.batch_size or preset["batch_size"]
    args.out = args.out or Path(f"outputs/demo_{args.env}")
    return args


def train_and_evaluate(name: str, flags: list[str], dataset: Path, args, progress: tqdm) -> dict:
    slug = name.split()[0].lower().replace("-", "_") + ("_off" if flags else "")
    progress.set_description(f"train {name}")
    checkpoint, train_s = lerobot_train(
        dataset, args.out / f"train_{slug}", args.steps, args.batch_size, args.seed, [*PRESETS[args.env]["policy"], *flags]
    )
    progress.update(1)
    progress.set_description(f"eval {name}")
    result = lerobot_eval(checkpoint, args.out / f"eval_{slug}", [f"--env.type={args.env}"], args.eval_episodes)
    progress.update(1)
    return {"policy": name, "success": result["success"], "train_s": round(train_s, 1), "eval_s": result["eval_s"]}


def write_results(rows: list[dict], args, expert_success: float, wall_s: float) -> str:
    command = "python examples/memory_demo.py " + " ".join(sys.argv[1:])
    setup = (
        f"`{command.strip()}`: task `{args.env}`, {args.episodes} expert demos "
        f"(expert success {expert_success:.2f}), {args.steps} training steps x batch {args.batch_size} per policy, "
        f"training seed {args.seed}, {args.eval_episodes} eval episodes (env seeds {EVAL_SEED}+); "
        f"{machine()}; whole demo {wall_s / 60:.1f} min wall-clock.\n"
    )
    header = "| policy | success | train time (s) | eval time (s) |\n|---|---|---|---|\n"
    body = "".join(f"| {r['policy']} | {r['success']:.2f} | {r['train_s']} | {r['eval_s']} |\n" for r in rows)
    report = setup + "\n" + header + body
    (args.out / "results.md").write_text(report)
    results = {"setup": vars(args) | {"out": str(args.out)}, "wall_s": wall_s, "rows": rows}
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    _plot(rows, args.out / "success.png", args.env)
    return report


def _plot(rows: list[dict], path: Path, args_env: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.bar([r["policy"] for r in rows], [r["success"] for r in rows], color=["tab:blue", "tab:gray"])
    ax.axhline(1 / 3, ls="--", c="k", lw=0.8, label="chance (1/3)")
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.set_title(f"{args_env} memory task")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with tqdm(total=1 + 2 * len(VARIANTS), desc="collect demos", unit="stage") as progress:
        dataset = args.out / "data"
        shutil.rmtree(dataset, ignore_errors=True)
        dataset, expert_success = collect_dataset(args.env, dataset, n_episodes=args.episodes, seed=0, progress=False)
        progress.update(1)
        rows = [train_and_evaluate(name, flags, dataset, args, progress) for name, flags in VARIANTS.items()]
    print(write_results(rows, args, expert_success, time.time() - start))
    print(f"plot: {args.out / 'success.png'}")


if __name__ == "__main__":
    main()
