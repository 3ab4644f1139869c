"""Train with ``lerobot-train`` and evaluate with ``lerobot-eval`` as subprocesses, and summarise results.

The main demo and every benchmark are built from these calls, so every number they report went through
LeRobot's own entry points, exactly as a user runs them. Each call logs to a file, shows the command's own
progress (training steps, eval batches) on one line, and fails with the log's tail when the command fails.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import platform
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

BIN = Path(sys.executable).parent
EVAL_SEED = 10_000  # evaluation env seeds start here; demos use seeds from 0, so they never overlap
# A lock file that makes the evaluations of every benchmark sharing it take turns (two Long-Horizon Square
# evaluations at once, 10 robosuite workers each, exhaust 24 GiB); unset, evaluations do not wait.
EVAL_LOCK_VARIABLE = "LEROBOT_VPWEM_EVAL_LOCK"
# The counter of a tqdm bar in the command's output ("Training:  40%|####  | 600/1500 [...").
_PROGRESS = re.compile(rb"\| *(\d+)/(\d+) \[")


def run_logged(
    command: list[str],
    log: Path,
    label: str | None = None,
    cwd: Path | None = None,
    append: bool = False,
    stop_when: Callable[[], bool] | None = None,
) -> float:
    """Run ``command`` (in ``cwd``) with its output in ``log`` (after what it holds, with ``append``); returns the
    wall-clock seconds. With ``label``, a progress line follows the last tqdm counter the command prints (its
    steps or eval batches). ``stop_when`` is asked (at most once a second, as the command prints) whether the
    command has done enough: then it is terminated, and that counts as success."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    bar = tqdm(desc=label, disable=label is None, leave=False, dynamic_ncols=True)
    stopped, last_asked = False, start
    with (
        log.open("ab" if append else "wb") as handle,
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=cwd) as process,
    ):
        while chunk := process.stdout.read1(65536):
            handle.write(chunk)
            if counters := _PROGRESS.findall(chunk):
                done, total = (int(v) for v in counters[-1])
                bar.total = total
                bar.n = done
                bar.refresh()
            if stop_when is not None and not stopped and time.time() - last_asked >= 1.0:
                last_asked = time.time()
                if stop_when():
                    process.terminate()
                    stopped = True
    bar.close()
    if process.returncode != 0 and not stopped:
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
    save_freq: int | None = None,
    stop_at: int | None = None,
) -> tuple[Path, float]:
    """Train one policy on a local dataset with ``entry_point`` (``lerobot-train`` or ``lerobot-vpwem-train``,
    which takes the same flags). Returns (final pretrained_model dir, seconds); the log is ``out``.log.

    A finished training leaves ``out``.done.json with its command and seconds. With ``reuse_finished``, a call
    with the same command whose checkpoint is still there returns that checkpoint and its recorded seconds
    instead of training again (a benchmark stopped during evaluation resumes at the evaluation), and a call
    that finds the same command's *unfinished* training (``out``.started.json) resumes it from its last
    checkpoint with LeRobot's ``--resume=true``, so a benchmark stopped mid-training (a session that ends)
    loses at most ``save_freq`` steps (default: ``steps``, one checkpoint at the end). The seconds returned
    are the training's own: each stopped segment counts up to its last checkpoint, the steps it redid after
    that are not counted twice.

    ``stop_at`` (a multiple of ``save_freq``, with ``reuse_finished``) stops the training once its checkpoint at
    that step is written and returns that checkpoint: the schedule is still the ``steps`` one, so it is the
    checkpoint the whole training passes through, and a later call without ``stop_at`` resumes from it (a
    screen of early checkpoints costs the full runs nothing)."""
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    done, started = out.with_suffix(".done.json"), out.with_suffix(".started.json")
    command = [
        str(BIN / entry_point),
        f"--policy.type={policy_type}",
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={min(save_freq or steps, steps)}",
        f"--log_freq={log_freq}",
        "--num_workers=1",  # one loader beside the trainer: more only fight it for 2 cores
        f"--seed={seed}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        *policy_flags,
    ]
    if stop_at is not None:
        if not (reuse_finished and save_freq and 0 < stop_at < steps and stop_at % save_freq == 0):
            raise ValueError(f"stop_at={stop_at} must be a multiple of save_freq ({save_freq}) below steps ({steps})")
        if done.exists() and json.loads(done.read_text())["command"] == command:
            raise SystemExit(
                f"{out} holds this training finished, and its step-{stop_at} checkpoint is gone (only the final one "
                "is kept): screen it in another output directory."
            )
        early = out / "checkpoints" / f"{stop_at:06d}" / "pretrained_model"
    if reuse_finished and done.exists() and checkpoint.is_dir():
        finished = json.loads(done.read_text())
        if finished["command"] == command:
            print(f"[train] reusing the finished training in {out} ({finished['seconds']:.0f} s when it ran)")
            return checkpoint, finished["seconds"]
    done.unlink(missing_ok=True)
    progress = _stopped_training(started, command, out) if reuse_finished else None
    if progress is None:
        shutil.rmtree(out, ignore_errors=True)
        progress, run = {"seconds": 0.0, "resumes": 0}, command
    else:
        step = _last_step(out)
        if stop_at is not None and step >= stop_at:
            if not early.is_dir():
                raise SystemExit(f"{out} stopped at step {step}, past {stop_at}, and kept no step-{stop_at} checkpoint.")
            print(f"[train] the stopped training in {out} is at step {step}: its step-{stop_at} checkpoint is there")
            return early, progress["seconds"]
        print(f"[train] resuming the stopped training in {out} at step {step} of {steps}")
        run = [str(BIN / entry_point), f"--config_path={checkpoint / 'train_config.json'}", "--resume=true"]
    started.parent.mkdir(parents=True, exist_ok=True)
    started.write_text(json.dumps({"command": command, **progress, "segment_start": time.time()}, indent=1))
    stop_when = (lambda: _last_step(out) >= stop_at) if stop_at is not None else None
    seconds = progress["seconds"] + run_logged(
        run, out.with_suffix(".log"), label, append=progress["resumes"] > 0, stop_when=stop_when
    )
    if stop_at is not None:  # started.json stays: the next call resumes from here
        return early, seconds
    done.write_text(json.dumps({"command": command, "seconds": seconds, "resumes": progress["resumes"]}, indent=1))
    started.unlink()
    final = (out / "checkpoints" / "last").resolve()
    for kept in (out / "checkpoints").iterdir():  # the resume points: only the final checkpoint is the result
        if kept.is_dir() and not kept.is_symlink() and kept.resolve() != final:
            shutil.rmtree(kept)
    return checkpoint, seconds


def _last_step(out: Path) -> int:
    """The step of the training's last complete checkpoint in ``out`` (0: none yet). LeRobot points
    ``checkpoints/last`` at a checkpoint once it is written whole."""
    state = out / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"] if state.exists() else 0


def _stopped_training(started: Path, command: list[str], out: Path) -> dict | None:
    """The progress of ``command``'s stopped training in ``out`` (seconds up to its last checkpoint, resumes so
    far, this one included), or None when there is none to resume (another command, or no checkpoint yet)."""
    state = out / "checkpoints" / "last" / "training_state" / "training_step.json"
    if not (started.exists() and state.exists()):
        return None
    record = json.loads(started.read_text())
    if record["command"] != command:
        return None
    segment = max(0.0, state.stat().st_mtime - record["segment_start"])  # a checkpoint older than it adds nothing
    return {"seconds": record["seconds"] + segment, "resumes": record["resumes"] + 1}


@contextlib.contextmanager
def exclusive_lock(path: Path | str, waiting: str | None = None):
    """Hold an exclusive ``flock`` on the file ``path`` (created if missing), waiting for it; ``waiting`` is
    printed when another process holds it. Released when the block exits (the file closes)."""
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if waiting:
                print(waiting, flush=True)
            fcntl.flock(handle, fcntl.LOCK_EX)
        yield


@contextlib.contextmanager
def eval_turn():
    """Hold the lock file named by ``$LEROBOT_VPWEM_EVAL_LOCK`` (waiting for it), or nothing when it is unset.
    The lock is the runner's: a runner killed during an evaluation frees it while its ``lerobot-eval`` may
    still be running."""
    path = os.environ.get(EVAL_LOCK_VARIABLE)
    if not path:
        yield
        return
    with exclusive_lock(path, f"[eval] another evaluation holds ${EVAL_LOCK_VARIABLE} ({path}): waiting for it"):
        yield


def lerobot_eval(
    checkpoint: Path,
    out: Path,
    env_flags: list[str],
    n_episodes: int,
    batch_size: int = 10,
    device: str = "cpu",
    label: str | None = None,
) -> dict:
    """Evaluate a checkpoint on fresh env seeds. Returns success rate, per-episode successes and seconds (not
    counting a wait for :func:`eval_turn`)."""
    shutil.rmtree(out, ignore_errors=True)
    command = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        *env_flags,
        f"--eval.n_episodes={n_episodes}",
        f"--eval.batch_size={min(batch_size, n_episodes)}",
        f"--policy.device={device}",
        f"--seed={EVAL_SEED}",
        f"--output_dir={out}",
    ]
    with eval_turn():
        seconds = run_logged(command, out.with_suffix(".log"), label)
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


def command_line(argv: list[str]) -> str:
    """The command a report quotes, shell-quoted so it pastes back as it ran (variant names hold spaces)."""
    return "python " + shlex.join(argv)


def machine() -> str:
    gpu = "no GPU"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return f"{platform.machine()}, {os.cpu_count()} CPU cores, {gpu}"
