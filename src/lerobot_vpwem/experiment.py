"""Train with ``lerobot-train`` and evaluate with ``lerobot-eval`` as subprocesses, and summarise results.

The main demo (``examples/memory_demo.py``) and the benchmarks (``benchmarks/``) are all built from these
three calls, so every number they report went through LeRobot's own entry points, exactly as a user runs
them. Each call logs to a file and fails with the log's tail when the command fails.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent
EVAL_SEED = 10_000  # evaluation env seeds start here; demos use seeds from 0, so they never overlap
# A CPU-sized VPWEM for CueRecall (main demo, CueRecall baselines benchmark): the paper's structure (L=2, M=2,
# N=2, S=8, DDPM, EMA) at width 64 and denoiser depth 2, 20 diffusion steps; callers add the history flags.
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


def run_logged(command: list[str], log: Path) -> float:
    """Run ``command`` with its output in ``log``; returns the wall-clock seconds."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with log.open("w") as handle:
        result = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env)
    if result.returncode != 0:
        tail = "\n".join(log.read_text().splitlines()[-30:])
        raise SystemExit(f"command failed ({result.returncode}): {' '.join(command)}\n{tail}\n(full log: {log})")
    return time.time() - start


def lerobot_train(
    dataset: Path,
    out: Path,
    steps: int,
    batch_size: int,
    seed: int,
    policy_flags: list[str],
    policy_type: str = "vpwem",
    entry_point: str = "lerobot-train",
    log_freq: int = 100,
) -> tuple[Path, float]:
    """Train one policy on a local dataset with ``entry_point`` (``lerobot-train`` or ``lerobot-vpwem-train``,
    which takes the same flags). Returns (final pretrained_model dir, seconds); the log is ``out``.log."""
    shutil.rmtree(out, ignore_errors=True)
    seconds = run_logged(
        [
            str(BIN / entry_point),
            f"--policy.type={policy_type}",
            f"--dataset.repo_id=local/{dataset.name}",
            f"--dataset.root={dataset}",
            f"--output_dir={out}",
            f"--steps={steps}",
            f"--batch_size={batch_size}",
            f"--save_freq={steps}",
            f"--log_freq={log_freq}",
            "--num_workers=1",  # one loader beside the trainer: more only fight it for 2 cores
            f"--seed={seed}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            *policy_flags,
        ],
        out.with_suffix(".log"),
    )
    return out / "checkpoints" / "last" / "pretrained_model", seconds


def lerobot_eval(
    checkpoint: Path, out: Path, env_flags: list[str], n_episodes: int, batch_size: int = 10
) -> dict:
    """Evaluate a checkpoint on fresh env seeds. Returns success rate, per-episode successes and seconds."""
    shutil.rmtree(out, ignore_errors=True)
    seconds = run_logged(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            *env_flags,
            f"--eval.n_episodes={n_episodes}",
            f"--eval.batch_size={min(batch_size, n_episodes)}",
            "--policy.device=cpu",
            f"--seed={EVAL_SEED}",
            f"--output_dir={out}",
        ],
        out.with_suffix(".log"),
    )
    info = json.loads((out / "eval_info.json").read_text())
    successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
    return {"success": info["overall"]["pc_success"] / 100.0, "successes": successes, "eval_s": round(seconds, 1)}


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def machine() -> str:
    gpu = "no GPU"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return f"{platform.machine()}, {os.cpu_count()} CPU cores, {gpu}"
