"""Main demo: VPWEM vs the memory-off DP on the Reacher memory task, through LeRobot's own CLIs.

1. `lerobot-vpwem-collect`'s scripted expert writes a local LeRobotDataset (target shown only for the
   first 5 of 50 steps; the arm holds still until step 15, then reaches the remembered target).
2. `lerobot-train --policy.type=vpwem` trains DP-VPWEM and, with `--policy.use_episodic_memory=false`, the
   plain transformer DP with the same denoiser, on the same data for the same number of steps.
3. `lerobot-eval --env.type=reacher_memory` evaluates both; the success table is printed and written to
   `<out>/results.md` / `results.json`, with a bar chart in `<out>/success.png`.

The default configuration fits in about 15 minutes on 2 CPU cores; `--full` trains longer.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tqdm import tqdm

from lerobot_vpwem.envs.collect import collect_dataset

BIN = Path(sys.executable).parent
VARIANTS = {
    "DP-VPWEM": [],
    "DP (memory off)": ["--policy.use_episodic_memory=false"],
}
# A CPU-sized VPWEM: the paper's time structure (L=2, M=2, N=2, S=8, chunk 8, ratio 5, DDPM) with a
# smaller width and denoiser depth so training fits the demo's budget.
DEMO_POLICY = [
    "--policy.device=cpu",
    "--policy.dim_model=128",
    "--policy.denoiser_layers=4",
    "--policy.max_history_frames=50",
    "--policy.num_train_timesteps=50",
    "--policy.optimizer_lr=3e-4",
    "--policy.scheduler_warmup_steps=100",
    "--policy.ema_decay=0.995",
]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/reacher_demo"))
    parser.add_argument("--episodes", type=int, default=100, help="expert demonstrations to collect")
    parser.add_argument("--steps", type=int, default=1500, help="training steps per policy")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000, help="training seed; eval uses seeds from 10_000")
    parser.add_argument("--full", action="store_true", help="the longer configuration (6000 steps, 200 demos)")
    args = parser.parse_args()
    if args.full:
        args.steps, args.episodes = 6000, 200
    return args


def run_logged(command: list[str], log: Path) -> None:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    with log.open("w") as handle:
        result = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env)
    if result.returncode != 0:
        tail = "\n".join(log.read_text().splitlines()[-30:])
        raise SystemExit(f"command failed ({result.returncode}): {' '.join(command)}\n{tail}\n(full log: {log})")


def train_and_evaluate(name: str, flags: list[str], dataset: Path, args, progress: tqdm) -> dict:
    slug = name.split()[0].lower().replace("-", "_") + ("_off" if flags else "")
    train_dir, eval_dir = args.out / f"train_{slug}", args.out / f"eval_{slug}"
    shutil.rmtree(train_dir, ignore_errors=True)
    shutil.rmtree(eval_dir, ignore_errors=True)
    progress.set_description(f"train {name}")
    start = time.time()
    run_logged(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=vpwem",
            "--dataset.repo_id=local/reacher_memory",
            f"--dataset.root={dataset}",
            f"--output_dir={train_dir}",
            f"--steps={args.steps}",
            f"--batch_size={args.batch_size}",
            f"--save_freq={args.steps}",
            "--log_freq=100",
            "--num_workers=1",  # one loader beside the trainer: 2 workers only fight it for the 2 cores
            f"--seed={args.seed}",
            *DEMO_POLICY,
            *flags,
        ],
        args.out / f"train_{slug}.log",
    )
    train_s = time.time() - start
    progress.update(1)
    progress.set_description(f"eval {name}")
    start = time.time()
    run_logged(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={train_dir / 'checkpoints' / 'last' / 'pretrained_model'}",
            "--env.type=reacher_memory",
            f"--eval.n_episodes={args.eval_episodes}",
            "--eval.batch_size=10",
            "--policy.device=cpu",
            "--seed=10000",
            f"--output_dir={eval_dir}",
        ],
        args.out / f"eval_{slug}.log",
    )
    progress.update(1)
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    return {
        "policy": name,
        "success": overall["pc_success"] / 100.0,
        "train_s": round(train_s, 1),
        "eval_s": round(time.time() - start, 1),
    }


def write_results(rows: list[dict], args, expert_success: float) -> str:
    header = "| policy | success | train time (s) | eval time (s) |\n|---|---|---|---|\n"
    body = "".join(f"| {r['policy']} | {r['success']:.2f} | {r['train_s']} | {r['eval_s']} |\n" for r in rows)
    setup = (
        f"Reacher memory task, {args.episodes} expert demos (expert success {expert_success:.2f}), "
        f"{args.steps} training steps x batch {args.batch_size} per policy, seed {args.seed}, "
        f"{args.eval_episodes} eval episodes (seeds 10000+), {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPU cores, torch threads default.\n"
    )
    table = header + body
    (args.out / "results.md").write_text(setup + "\n" + table)
    (args.out / "results.json").write_text(json.dumps({"setup": vars(args) | {"out": str(args.out)}, "rows": rows}, indent=2))
    _plot(rows, args.out / "success.png")
    return setup + "\n" + table


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.bar([r["policy"] for r in rows], [r["success"] for r in rows], color=["tab:blue", "tab:gray"])
    ax.axhline(1 / 3, ls="--", c="k", lw=0.8, label="chance (1/3)")
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.set_title("Reacher memory task")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tqdm(total=1 + 2 * len(VARIANTS), desc="collect demos", unit="stage") as progress:
        dataset = args.out / "data"
        shutil.rmtree(dataset, ignore_errors=True)
        dataset, expert_success = collect_dataset(
            "reacher_memory", dataset, n_episodes=args.episodes, seed=0, progress=False
        )
        progress.update(1)
        rows = [train_and_evaluate(name, flags, dataset, args, progress) for name, flags in VARIANTS.items()]
    print(write_results(rows, args, expert_success))
    print(f"plot: {args.out / 'success.png'}")


if __name__ == "__main__":
    main()
