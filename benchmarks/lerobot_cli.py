"""Train with ``lerobot-train`` and evaluate with ``lerobot-eval`` as subprocesses, and summarise results.

The main demo and every benchmark are built from these calls, so every number they report went through
LeRobot's own entry points, exactly as a user runs them. Each call logs to a file, shows the command's own
progress (training steps, eval batches) on one line, and fails with the log's tail when the command fails.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from tqdm import tqdm

BIN = Path(sys.executable).parent
EVAL_SEED = 10_000  # evaluation env seeds start here; demos use seeds from 0, so they never overlap
# The counter of a tqdm bar in the command's output ("Training:  40%|####  | 600/1500 [...").
_PROGRESS = re.compile(rb"\| *(\d+)/(\d+) \[")


def run_logged(command: list[str], log: Path, label: str | None = None, cwd: Path | None = None) -> float:
    """Run ``command`` (in ``cwd``) with its output in ``log``; returns the wall-clock seconds. With ``label``, a
    progress line follows the last tqdm counter the command prints (its steps or eval batches)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    bar = tqdm(desc=label, disable=label is None, leave=False, dynamic_ncols=True)
    with (
        log.open("wb") as handle,
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=cwd) as process,
    ):
        while chunk := process.stdout.read1(65536):
            handle.write(chunk)
            if counters := _PROGRESS.findall(chunk):
                done, total = (int(v) for v in counters[-1])
                bar.total = total
                bar.n = done
                bar.refresh()
    bar.close()
    if process.returncode != 0:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-30:])
        raise SystemExit(f"command failed ({process.returncode}): {' '.join(command)}\n{tail}\n(full log: {log})")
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
    device: str = "cpu",
    label: str | None = None,
    reuse_finished: bool = False,
) -> tuple[Path, float]:
    """Train one policy on a local dataset with ``entry_point`` (``lerobot-train`` or ``lerobot-vpwem-train``,
    which takes the same flags). Returns (final pretrained_model dir, seconds); the log is ``out``.log.

    A finished training leaves ``out``.done.json with its command and seconds. With ``reuse_finished``, a call
    with the same command whose checkpoint is still there returns that checkpoint and its recorded seconds
    instead of training again (a benchmark stopped during evaluation resumes at the evaluation)."""
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    done = out.with_suffix(".done.json")
    command = [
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
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        *policy_flags,
    ]
    if reuse_finished and done.exists() and checkpoint.is_dir():
        finished = json.loads(done.read_text())
        if finished["command"] == command:
            print(f"[train] reusing the finished training in {out} ({finished['seconds']:.0f} s when it ran)")
            return checkpoint, finished["seconds"]
    done.unlink(missing_ok=True)
    shutil.rmtree(out, ignore_errors=True)
    seconds = run_logged(command, out.with_suffix(".log"), label)
    done.write_text(json.dumps({"command": command, "seconds": seconds}, indent=1))
    return checkpoint, seconds


def lerobot_eval(
    checkpoint: Path,
    out: Path,
    env_flags: list[str],
    n_episodes: int,
    batch_size: int = 10,
    device: str = "cpu",
    label: str | None = None,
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
            f"--policy.device={device}",
            f"--seed={EVAL_SEED}",
            f"--output_dir={out}",
        ],
        out.with_suffix(".log"),
        label,
    )
    info = json.loads((out / "eval_info.json").read_text())
    successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
    max_rewards = [float(r) for task in info["per_task"] for r in task["metrics"]["max_rewards"]]
    return {
        "success": info["overall"]["pc_success"] / 100.0,
        "successes": successes,
        "max_rewards": max_rewards,  # per episode; staged envs (long_square) reward progress, the others success
        "eval_s": round(seconds, 1),
    }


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
