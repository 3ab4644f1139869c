"""Seed sweep on CueRecall (delay 38 / 100): does VPWEM learn to use its memory on every training seed?

Trains K seeds of each hypothesis (a ``Variant``: one change against the paper's DP-VPWEM, ``PAPER_MEMORY_FLAGS``;
DP-VPWEM's defaults are the "... + gate (full first write) + BPTT 20 + memory fusion + observation reconstruction"
row, which made memory use reliable at both delays) with the shared
runner (``lerobot-vpwem-train`` by default: same losses as ``lerobot-train``, several times faster here),
evaluates each with ``lerobot-eval`` on env seeds 10000+, and probes each final checkpoint with
``memory_probe.probe`` before it is deleted: the target accuracy from the episodic memory and the cue shift
(how far the cue moves the memory, relative to its norm) at the step before the go step, the cue shift every
``PROBE_EVERY`` steps of the delay, the fraction of the policy's own probe episodes that move the pointer off 0
before the go step (with their success), and the success when the expert holds the pointer still until the go
step (two probe rollouts per run). A run that failed to use its memory shows chance success and a cue shift near 0
(see ``docs/memory_sweep.md``).

    python benchmarks/seed_sweep.py                                  # every hypothesis, both delays, seeds 1-10
    python benchmarks/seed_sweep.py --variants "DP-VPWEM" --seeds 1,2,3
    python benchmarks/seed_sweep.py --tasks cue_recall_delay100 --variants "DP-VPWEM memory batch-norm"

Writes ``--out`` (default ``outputs/seed_sweep``): results.json (every run with its probe numbers), results.md,
summary.json and success.png (this invocation's selection), and hypotheses.md (every run in results.json, per
hypothesis and per run); reruns skip finished runs, ``--report-only`` writes the reports of the recorded runs and trains nothing.
"""

from __future__ import annotations

from pathlib import Path

import json
from dataclasses import replace

import numpy as np
import runner
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_STATE
from lerobot_vpwem.envs.cue_recall import CueRecall
from baselines_cue_recall import TASK
from memory_probe import early_moves, load_memory_policy, probe
from runner import Budget, Task, Variant

from lerobot_cli import EVAL_SEED, mean_std
from presets import (
    BN_ENCODER_GRAD,
    CUE_RECALL_CPU_FLAGS,
    MEMORY_BATCH_NORM,
    PAPER_MEMORY_FLAGS,
    VPWEM_BN,
    VPWEM_BN_ENCODER_GRAD,
)

SEEDS = tuple(range(1, 11))
# The same task with the go step 100 frames after the cue (episodes of 112 frames, the whole history kept).
DELAY_100 = replace(
    TASK,
    name="cue_recall_delay100",
    env={**TASK.env, "go_step": 102, "episode_length": 112},
    policy_flags=tuple(f.replace("max_history_frames=50", "max_history_frames=112") for f in TASK.policy_flags),
)
TASKS = {task.name: task for task in (TASK, DELAY_100)}
BUDGETS = {
    "smoke": Budget(episodes=3, steps=4, batch_size=4, seeds=(1,), eval_episodes=2),
    "quick": Budget(episodes=60, steps=1500, batch_size=32, seeds=SEEDS, eval_episodes=50),
}
MEMORY_OFF = ("--policy.use_episodic_memory=false",)
# Batch-norm + encoder grad (DP-VPWEM's defaults before the gate recipe) + the write gate, its first pass blended
# into the empty-memory constant (as the gate rows were first run) or written in full (the gate's default since);
# + BPTT through the 20 pushes before the go step.
GATE = (*BN_ENCODER_GRAD, "--policy.memory_gate=true")
GATE_BLEND = (*GATE, "--policy.memory_gate_first_write=blend")
GATE_FULL = (*GATE, "--policy.memory_gate_first_write=full")
BPTT_20 = "--policy.compressor_bptt_pushes=20"
HYPOTHESES = [
    Variant("DP-VPWEM"),  # the paper's recipe, as in the CueRecall baselines table
    Variant("DP (memory off)", MEMORY_OFF),
    # The cue moves a failing run's memory by ~1 % of its norm: normalise the memory over the batch.
    VPWEM_BN,
    # The encoder frozen after a memory-off stage 1 of the same seed; stage 2 trains compressor + denoiser.
    Variant("DP-VPWEM two-stage", stage1_flags=MEMORY_OFF),
    Variant("DP-VPWEM compressor lr x10", ("--policy.compressor_lr_scale=10",)),
    # Delay 100 pushes 20 frames before the go step: with S = 8 the cue frame has left the observation cache
    # and survives only through the recurrent summary caches. A cache that holds every push tests whether
    # that recurrence is what fails (not a fix: S must not have to grow with the delay).
    Variant("DP-VPWEM memory batch-norm + cache 24", (*MEMORY_BATCH_NORM, "--policy.cache_size=24")),
    # The general alternative: a training signal through the recurrence (truncated BPTT over 20 replayed
    # pushes, all of them before the go step at delay 100).
    Variant("DP-VPWEM memory batch-norm + BPTT 20", (*MEMORY_BATCH_NORM, "--policy.compressor_bptt_pushes=20")),
    Variant("MaIL-VPWEM memory batch-norm", MEMORY_BATCH_NORM, policy_type="mail_vpwem"),
    # The loss reaches the encoder through the memory (memory frames encoded with grad): on MIKASA stock the
    # encoder otherwise never learns to keep a cue whose frames carry no action signal (docs/memory_sweep.md).
    # The DP-VPWEM row is what `--policy.type=vpwem` trains with no flags (`memory_encoder_grad` unset: on).
    VPWEM_BN_ENCODER_GRAD,
    Variant("MaIL-VPWEM memory batch-norm + encoder grad", BN_ENCODER_GRAD, policy_type="mail_vpwem"),
    # At delay 100 the cue frame has left the observation cache: with BPTT the loss reaches it (and the encoder)
    # through the replayed pushes.
    Variant(
        "DP-VPWEM memory batch-norm + encoder grad + BPTT 20", (*BN_ENCODER_GRAD, "--policy.compressor_bptt_pushes=20")
    ),
    # A memory write path that keeps what it wrote: each pass starts from the previous pass's memory tokens
    # (`memory_carry`), so the cue needs no re-selection by attention at every push to reach the go step.
    Variant("DP-VPWEM memory batch-norm + encoder grad + carry", (*BN_ENCODER_GRAD, "--policy.memory_carry=true")),
    Variant(
        "DP-VPWEM memory batch-norm + encoder grad + carry + BPTT 20",
        (*BN_ENCODER_GRAD, "--policy.memory_carry=true", "--policy.compressor_bptt_pushes=20"),
    ),
    # A memory that decays instead of being rewritten: each pass blends into the previous memory through a
    # keep gate initialised to time constants of 2..T passes (`memory_gate`), so the cue's write is still in the
    # memory at the go step before anything has learned to keep it; alone and with the gradient through the
    # recurrence, which lets the gate learn what to keep.
    Variant("DP-VPWEM memory batch-norm + encoder grad + gate", GATE_BLEND),
    Variant("DP-VPWEM memory batch-norm + encoder grad + gate + BPTT 20", (*GATE_BLEND, BPTT_20)),
    # On the seeds where gate + BPTT fails the cue barely moves the memory even while it is still in the observation
    # cache: the first pass (the cue frame) is blended into the empty-memory constant. Write it in full instead;
    # without BPTT too (in the copy task the full first write keeps the cue through training without it).
    Variant("DP-VPWEM memory batch-norm + encoder grad + gate (full first write)", GATE_FULL),
    *(
        Variant(
            f"{family} memory batch-norm + encoder grad + gate (full first write) + BPTT 20",
            (*GATE_FULL, BPTT_20),
            policy_type=policy_type,
        )
        for family, policy_type in (("DP-VPWEM", "vpwem"), ("MaIL-VPWEM", "mail_vpwem"))
    ),
    # Where DP-VPWEM still fails with that recipe the memory tells the cues apart perfectly, yet the denoiser
    # sends one cue to two targets: the encoder put that cue's frame between the other two on a line, so its
    # memory lies between theirs. Give the denoiser a non-linear reading of the whole memory at every frame.
    Variant(
        "DP-VPWEM memory batch-norm + encoder grad + gate (full first write) + BPTT 20 + memory fusion",
        (*GATE_FULL, BPTT_20, "--policy.memory_fusion=mlp"),
    ),
    # Or keep the cue frames apart where the collapse happens, in the encoder: a linear read-back of every encoded
    # frame's state cannot decode a point between two others as anything but their blend.
    Variant(
        "DP-VPWEM memory batch-norm + encoder grad + gate (full first write) + BPTT 20 + observation reconstruction",
        (*GATE_FULL, BPTT_20, "--policy.observation_reconstruction_weight=1"),
    ),
    # Both: cue frames kept apart in the encoder, and read non-linearly from the memory.
    Variant(
        "DP-VPWEM memory batch-norm + encoder grad + gate (full first write) + BPTT 20 + memory fusion + observation "
        "reconstruction",
        (*GATE_FULL, BPTT_20, "--policy.memory_fusion=mlp", "--policy.observation_reconstruction_weight=1"),
    ),
    # MaIL-VPWEM reads the same memory on every seed. Its Mamba denoiser has no attention; the transformer's
    # cross-attention drops 30 % of its weights in training (Chi's default), so the one or two memory tokens that
    # carry the cue are often unread: train the transformer with attention dropout 0.
    Variant(
        "DP-VPWEM memory batch-norm + encoder grad + gate (full first write) + BPTT 20 + attention dropout 0",
        (*GATE_FULL, BPTT_20, "--policy.denoiser_attn_dropout=0"),
    ),
    # Gate + BPTT carries the cue when a loss asks the memory for it directly (benchmarks/compressor_copy.py), but in
    # the policy the denoiser's loss alone does so on some seeds only: add the recall loss as that direct signal.
    *(
        Variant(
            f"DP-VPWEM memory batch-norm + encoder grad + gate + BPTT 20 + {name}",
            (*GATE_BLEND, BPTT_20, "--policy.memory_recall_weight=1", f"--policy.memory_recall_target={target}"),
        )
        for name, target in (("recall", "frame"), ("residual recall", "residual"))
    ),
    # A training signal for keeping every pushed frame: reconstruct a random pushed frame from the memory
    # (nn/recall.py), alone and with the gradient through the recurrence.
    Variant("DP-VPWEM memory batch-norm + recall", (*MEMORY_BATCH_NORM, "--policy.memory_recall_weight=1")),
    Variant(
        "DP-VPWEM memory batch-norm + recall + BPTT 20",
        (*MEMORY_BATCH_NORM, "--policy.memory_recall_weight=1", "--policy.compressor_bptt_pushes=20"),
    ),
    # Recall only what a time-only prior cannot predict (the part of a frame that differs between episodes).
    Variant(
        "DP-VPWEM memory batch-norm + residual recall",
        (*MEMORY_BATCH_NORM, "--policy.memory_recall_weight=1", "--policy.memory_recall_target=residual"),
    ),
]
PROBE_EPISODES_PER_TARGET = 10
PROBE_EVERY = 10  # frames between the cue-shift samples over the delay


def probe_memory(checkpoint: Path, task: Task) -> dict:
    """The episodic memory over the delay, and the policy's success when the expert holds the pointer still.

    ``cue_shift_by_step`` tells a cue that was never written (~0 throughout) from one written and then washed out
    (large early, ~0 before the go step); ``hold_still_success`` (the expert acts until the go step, the policy
    after it) separates reading the memory from the policy's own drift over the delay; ``moved_before_go`` (the
    fraction of the policy's own episodes whose pointer left 0 before the go step) and ``success_when_moved``
    tell whether that drift is an early guess; ``hold_still_ended_nearest`` (per cued target, where its held-still
    episodes ended) and ``cue_frame_distances`` (between the targets' mean cue-frame embeddings) tell a cue read
    as another target from one read as a blend of two.
    """
    if not PreTrainedConfig.from_pretrained(checkpoint).use_episodic_memory:
        return {}  # a memory-off row: nothing to probe
    policy, preprocessor, postprocessor = load_memory_policy(checkpoint)
    go_step = task.env["go_step"]
    own = probe(policy, preprocessor, postprocessor, task.env, PROBE_EPISODES_PER_TARGET, PROBE_EVERY, False, EVAL_SEED)
    held = probe(policy, preprocessor, postprocessor, task.env, PROBE_EPISODES_PER_TARGET, go_step, True, EVAL_SEED)
    last = next(r for r in own["rows"] if r["step"] == go_step - 1)
    return {
        "probe_accuracy": round(last["accuracy"], 3),
        "cue_shift": round(last["cue_shift"], 4),
        "cue_shift_by_step": {str(r["step"]): round(r["cue_shift"], 4) for r in own["rows"] if r["step"] < go_step},
        "hold_still_success": round(sum(held["success_per_target"]) / len(held["success_per_target"]), 3),
        **early_moves(own),
        "hold_still_ended_nearest": held["ended_nearest"],
        "cue_frame_distances": own["cue_frame_distances"],
    }


BENCHMARK = runner.Benchmark(
    title="Seed sweep on CueRecall: memory use per training seed",
    description=__doc__,
    default_out="outputs/seed_sweep",
    budgets=BUDGETS,
    tasks=TASKS,
    variants={name: HYPOTHESES for name in TASKS},
    base_flags=(*CUE_RECALL_CPU_FLAGS, *PAPER_MEMORY_FLAGS),
    chance=1 / 3,
    after_eval=probe_memory,
    trainer="lerobot-vpwem-train",
)


def main() -> None:
    args, _ = runner.main(BENCHMARK)  # --report-only: the report of the recorded runs, nothing trained
    runs = json.loads((args.out / "results.json").read_text())["runs"]
    text = hypothesis_table(runs) + "\n" + per_run_table(runs) + "\n" + targets_table(runs)
    (args.out / "hypotheses.md").write_text(text)
    print(text)


def hypothesis_table(runs: list[dict]) -> str:
    """One row per (task, hypothesis, steps) over every run in results.json: each seed's success and cue shift."""
    groups: dict[tuple, list[dict]] = {}
    for r in sorted(runs, key=lambda r: (r["task"], r["steps"], r["seed"])):
        groups.setdefault((r["task"], r["variant"], r["steps"]), []).append(r)
    lines = ["| task | hypothesis | steps | seeds | success per seed | mean ± std | seeds >= 0.90 | seeds >= 0.80 | "
             "cue shift before the go step, per seed |", "|---|---|---|---|---|---|---|---|---|"]
    for (task, variant, steps), group in groups.items():
        success = [r["success"] for r in group]
        mean, std = mean_std(success)
        shifts = ", ".join(f"{r['cue_shift']:.3f}" for r in group) if "cue_shift" in group[0] else "-"
        lines.append(
            f"| {task} | {variant} | {steps} | {','.join(str(r['seed']) for r in group)} | "
            f"{', '.join(f'{v:.2f}' for v in success)} | {mean:.2f} ± {std:.2f} | "
            f"{sum(v >= 0.9 for v in success)}/{len(success)} | {sum(v >= 0.8 for v in success)}/{len(success)} | {shifts} |"
        )
    return "\n".join(lines) + "\n"


def per_run_table(runs: list[dict]) -> str:
    """Every run's success, probe accuracy and cue shift before the go step, and (runs probed since they were
    recorded) its success with the pointer held still over the delay, the fraction of its own probe episodes
    whose pointer left 0 before the go step (their success in brackets) and its cue shift over the delay."""
    lines = [
        "| task | hypothesis | steps | seed | success | probe accuracy | cue shift | hold-still success | "
        f"moved before go (success) | cue shift every {PROBE_EVERY} steps |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (r["task"], r["variant"], r["steps"], r["seed"])):
        over_delay = ", ".join(f"{v:.3f}" for v in r["cue_shift_by_step"].values()) if "cue_shift_by_step" in r else "-"
        moved = "-"
        if "moved_before_go" in r:
            when_moved = r["success_when_moved"]
            moved = f"{r['moved_before_go']:.2f} ({'-' if when_moved is None else f'{when_moved:.2f}'})"
        lines.append(
            f"| {r['task']} | {r['variant']} | {r['steps']} | {r['seed']} | {r['success']:.2f} | "
            f"{r.get('probe_accuracy', '-')} | {r.get('cue_shift', '-')} | {r.get('hold_still_success', '-')} | "
            f"{moved} | {over_delay} |"
        )
    return "\n".join(lines) + "\n"


def targets_table(runs: list[dict]) -> str:
    """Per task: how many demos and evaluation episodes cue each target. The demos come from a few env seeds, so
    the targets are not balanced, and a run that fails on one cue loses that cue's share of the episodes."""
    lines = ["| task | demos per target | evaluation episodes per target |", "|---|---|---|"]
    recorded: dict[tuple, list[Path]] = {}  # one dataset name per demo count: the collection is seeded
    for r in runs:
        recorded.setdefault((r["task"], Path(r["dataset"]).name, r["eval_episodes"]), []).append(Path(r["dataset"]))
    for (task_name, dataset, episodes), roots in sorted(recorded.items()):
        root = next((root for root in roots if root.exists()), None)
        demos = "-" if root is None else " / ".join(map(str, demo_targets(root)))
        evaluation = " / ".join(map(str, eval_targets(TASKS[task_name], episodes)))
        lines.append(f"| {task_name} ({dataset}, {episodes} evaluation episodes) | {demos} | {evaluation} |")
    return "\n".join(lines) + "\n"


def demo_targets(root: Path) -> list[int]:
    """Demos per target of a CueRecall dataset: the cue one-hot of each episode's first frame."""
    dataset = LeRobotDataset("local/sweep", root=root)
    meta, frames = dataset.meta, dataset.hf_dataset
    cue = [i for i, name in enumerate(meta.features[OBS_STATE]["names"]) if name.startswith("cue_")]
    first = [np.asarray(frames[int(start)][OBS_STATE])[cue] for start in meta.episodes["dataset_from_index"]]
    return np.bincount(np.argmax(first, axis=1), minlength=len(cue)).tolist()


def eval_targets(task: Task, episodes: int) -> list[int]:
    """Evaluation episodes per target: the target that ``lerobot-eval``'s env seeds draw."""
    env = CueRecall(**task.env)
    drawn = []
    for episode in range(episodes):
        env.reset(seed=EVAL_SEED + episode)
        drawn.append(env.target_index)
    return np.bincount(drawn, minlength=env.n_choices).tolist()


if __name__ == "__main__":
    main()
