"""MIKASA-Robo memory benchmark: DP-VPWEM vs the same diffusion policy without episodic memory.

Tasks (non-privileged state observation unless noted; see ``lerobot_vpwem/envs/mikasa.py``):

* ``stock``: ``RememberColor3-VLA-v0`` (cue 1-5 steps, gap 1-5, 25 steps).
* ``stock_cue_visible``: ``stock`` with the cued colour (one-hot) in every observation: the Markovian upper
  bound of the same policy, data and budget.
* ``gap30`` / ``gap100`` / ``gap300`` (and ``gap5``): cue 5 steps, then a fixed cue-to-choice delay, then 20
  steps to reach the cube: the delay sweep. ``gap30_cue_visible``: ``gap30``'s Markovian upper bound.
* ``rc5`` / ``rc9``: ``RememberColor5-VLA-v0`` / ``RememberColor9-VLA-v0``, ``stock`` with five / nine cubes
  (chance 1/5, 1/9); ``rc5_cue_visible`` / ``rc9_cue_visible``: their Markovian upper bounds.
* ``long``: ``RememberColor3-Long-VLA-v0`` (cue 10-100, gap 50-450, 600 steps).
* ``rgb``: ``stock`` from the 64x64 base camera + proprio.
* ``<task>_tcp`` (every state task): the cube positions relative to the TCP instead of in the world frame
  (``--env.cube_frame=tcp``).

Variants: ``DP-VPWEM`` (recurrent summary cache, the default), ``DP-VPWEM (input cache)`` (the reference
code's finite receptive field, on the long-delay tasks) and ``DP (memory off)``, all with the same denoiser,
size, data and step budget; and the memory fixes under test (``MEMORY_FIXES``, one row per hypothesis of
docs/memory_sweep.md, e.g. ``DP-VPWEM memory batch-norm + recall + memory fusion + encoder grad``;
``--variants`` picks rows). Every run is
``lerobot-vpwem-train`` (the same losses as ``lerobot-train``, ~3x faster here; ``--trainer`` picks another)
then ``lerobot-eval`` on env seeds disjoint from the demos'. Success is the strict rule (``info["is_success"]``): the arm ends at rest on the cued cube and
never rested on another; chance is one over the number of cubes.

    python benchmarks/mikasa_memory.py                       # quick budget, all tasks
    python benchmarks/mikasa_memory.py --tasks stock          # one task
    python benchmarks/mikasa_memory.py --budget full          # the GPU-sized configuration

Writes ``--out`` (default ``outputs/bench_mikasa``): results.json (every run), summary.json, results.md,
success.png (per task) and delay.png (success vs delay). Reruns skip finished runs.
"""

from __future__ import annotations

import json
import textwrap
from dataclasses import replace
from pathlib import Path

import runner
from runner import Budget, Task, Variant

from lerobot_vpwem.envs.mikasa import CUBE_FEATURES

from presets import PAPER_MEMORY_FLAGS, VPWEM_BN, VPWEM_BN_ENCODER_GRAD

BUDGETS = {
    # A check that every stage runs (the tests use it); its numbers mean nothing. 10 diffusion steps
    # (both LeRobot's diffusion and VPWEM read `num_train_timesteps`) keep its evaluations short.
    "smoke": Budget(
        episodes=3, steps=4, batch_size=4, seeds=(1,), eval_episodes=2, flags=("--policy.num_train_timesteps=10",)
    ),
    # Sized for 2 CPU cores (a memory-off run trains in ~10 min with lerobot-vpwem-train). Measured on the
    # Markovian upper bound (memory-off DP, seed 1, 30 episodes, replanning every step): 100 demos x 2000
    # steps 0.53, 100 x 6000 0.83, 500 x 6000 0.90 (docs/results/mikasa_upper_bound.md). Collecting demos is
    # cheap (~0.8 s each); epochs are not.
    "quick": Budget(episodes=500, steps=6000, batch_size=64, seeds=(1, 2, 3), eval_episodes=50),
    "full": Budget(episodes=1000, steps=20000, batch_size=64, seeds=(1, 2, 3), eval_episodes=100),
}

# The paper's structure (L=2, M=2, N=2, S=8, DDPM 50, EMA) at width 128 and denoiser depth 4, tuned for a
# small CPU budget (measured on this task, 2000 in-process steps, 30 eval episodes): predicting the clean
# sample instead of the noise and no dropout took success from 0.00 to 0.10, and re-planning every 2 steps
# instead of 4 (the arm must react to the cubes appearing) to 0.27. Re-planning every step: the second action
# of a chunk is predicted before the policy sees whether the cubes have appeared, so at the step they appear
# the arm lurched in a guessed direction, off the demos' paths, and then stopped short of the cube (upper
# bound, 500 demos x 6000 steps, one checkpoint evaluated both ways on 30 episodes: 0.80 -> 0.90).
BASE_FLAGS = (
    "--policy.dim_model=128",
    "--policy.denoiser_layers=4",
    "--policy.denoiser_dropout=0.0",
    "--policy.denoiser_attn_dropout=0.0",
    "--policy.prediction_type=sample",
    "--policy.n_action_steps=1",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=100",
    "--policy.ema_decay=0.995",
    *PAPER_MEMORY_FLAGS,
)


def history_flags(frames: int, ratio: int = 5, sampling: str = "dense") -> tuple[str, ...]:
    """Memory-frame flags. ``dense`` + ``first``: training reads the whole history and pushes the first frame
    of every ``ratio``-frame segment, exactly the frames inference pushes (frame 0, the cue, among them)."""
    return (
        f"--policy.max_history_frames={frames}",
        f"--policy.subsample_ratio={ratio}",
        f"--policy.history_sampling={sampling}",
        "--policy.memory_frame_choice=first",
    )


def _mikasa_task(
    name: str, env: dict, flags: tuple[str, ...], cue_visible: bool = False, n_colours: int = 3, **fields
) -> Task:
    """A MIKASA task or, with ``cue_visible``, its Markovian upper bound ``<name>_cue_visible``: the same task with
    the cued colour in every observation. Until the memory-off DP solves that, a low score on the task says the
    control setup or budget fails, not memory."""
    if cue_visible:
        name, env = f"{name}_cue_visible", {**env, "cue_visible": True}
    return Task(name, "mikasa", env, flags, state_entities=(n_colours, len(CUBE_FEATURES)), **fields)


GAP_REACH_STEPS = 20  # a gap<N> episode's steps from the cubes' appearance to its end


def _gap_task(gap: int, cue_visible: bool = False) -> Task:
    # cue 5 = subsample ratio: every strided phase holds exactly one cue frame, so strided loading works.
    return _mikasa_task(
        f"gap{gap}", {"cue_steps": 5, "empty_steps": gap},
        history_flags(5 + gap + GAP_REACH_STEPS, sampling="strided"), cue_visible,
    )


def _colours_task(n_colours: int, cue_visible: bool = False) -> Task:
    """``stock`` with ``n_colours`` cubes (``RememberColor{n}-VLA-v0``), or its upper bound."""
    return _mikasa_task(
        f"rc{n_colours}", {"task": f"RememberColor{n_colours}-VLA-v0"}, history_flags(25), cue_visible,
        n_colours=n_colours, chance=1 / n_colours,
    )


GAPS = {f"gap{gap}": gap for gap in (5, 30, 100, 300)}  # the delay sweep: task name -> cue-to-choice delay
TASKS = {
    "stock": _mikasa_task("stock", {}, history_flags(25)),
    "stock_cue_visible": _mikasa_task("stock", {}, history_flags(25), cue_visible=True),
    **{name: _gap_task(gap) for name, gap in GAPS.items()},
    "gap30_cue_visible": _gap_task(30, cue_visible=True),  # gap30's Markovian upper bound
    **{task.name: task for task in (_colours_task(n, visible) for n in (5, 9) for visible in (False, True))},
    "long": _mikasa_task(
        "long", {"task": "RememberColor3-Long-VLA-v0"}, history_flags(600, ratio=10, sampling="strided")
    ),
    "rgb": Task(
        "rgb",
        "mikasa",
        {"obs_type": "pixels_agent_pos", "observation_height": 64, "observation_width": 64},
        history_flags(25),
    ),
}
# The nine-cube upper bound's misses mostly end on a neighbour of the cued cube (12 of 22 at the nearest or
# second-nearest, 7-20 cm away): it reads roughly where the cube is. Each state task with the cube positions relative
# to the TCP, so the action toward the chosen cube is its record, scaled (offline no better for the flat MLP:
# docs/results/state_encoder_probe.md).
TASKS.update(
    {
        f"{name}_tcp": replace(task, name=f"{name}_tcp", env={**task.env, "cube_frame": "tcp"})
        for name, task in TASKS.items()
        if task.state_entities
    }
)

VPWEM = Variant("DP-VPWEM")
INPUT_CACHE = Variant("DP-VPWEM (input cache)", ("--policy.summary_cache_mode=input",))
MEMORY_OFF = Variant("DP (memory off)", ("--policy.use_episodic_memory=false",))
# With nine cubes the upper bound stays at 0.34-0.38 with twice the steps or four times the demos: the flat state
# MLP must pair each cue colour with its cube's record separately. Read the cubes as a set the rest of the
# state queries (nn/entity_state.py; docs/results/state_encoder_probe.md: better offline, 0.18 vs 0.34 here
# with the slot embedding in the attention's values too, as first built: its attention settled on fixed slots).
MEMORY_OFF_ENTITIES_SLOT_VALUES = Variant("DP (memory off) + entity state", MEMORY_OFF.flags, entity_state=True)
# The slot embedding in the keys only: the attended vector is the records' content, so the loss's gradient on
# which cube to read comes from where the cubes are, not from their random slot embeddings (0.22, seed 1).
MEMORY_OFF_ENTITIES = Variant(
    "DP (memory off) + entity state (slot in keys)",
    (*MEMORY_OFF.flags, "--policy.state_entity_slots=keys"),
    entity_state=True,
)
# Neither learned to follow the cue in the policy, while the same encoder does under the same diffusion loss with
# an MLP denoiser: the transformer reads the frames by cross-attention only, next to the diffusion-step token.
# Add each action token's frame to its input too (`frame_conditioned_actions`): offline that made the selection
# learn on 3 of 3 seeds instead of 2 of 3, here 0.20 with the attention still off the cue (state_encoder_probe.md).
MEMORY_OFF_ENTITIES_FRAME_ACTIONS = Variant(
    f"{MEMORY_OFF_ENTITIES.name} + frame-conditioned actions",
    (*MEMORY_OFF_ENTITIES.flags, "--policy.frame_conditioned_actions=true"),
    entity_state=True,
)
# Offline, the encoder learns to read the cued cube from one frame and one action; in the policy (two frames, nine
# action tokens, AdamW) its attention stayed uniform at 3000 steps, but learned (0.55 on the cued cube, its argmax
# in 94 % of frames) with one frame, one action and no weight decay (state_encoder_probe.md). At 12,000 steps that
# row scores 1.00 on seeds 1-3; with the flat state MLP instead 0.46 (seed 1).
ONE_FRAME_ONE_ACTION = ("--policy.n_obs_steps=1", "--policy.chunk_size=1")
NO_WEIGHT_DECAY = ("--policy.optimizer_weight_decay=0",)
ONE_FRAME_FLAGS = (*ONE_FRAME_ONE_ACTION, *NO_WEIGHT_DECAY)
MEMORY_OFF_ONE_FRAME = Variant(
    f"{MEMORY_OFF.name} + one frame + one action + no weight decay", (*MEMORY_OFF.flags, *ONE_FRAME_FLAGS)
)
# Which of the three changes it needs: weight decay kept (0.12, seed 1), or two frames and nine action tokens kept
# (0.30): both.
MEMORY_OFF_ENTITIES_ONE_FRAME_DECAY = Variant(
    f"{MEMORY_OFF_ENTITIES.name} + one frame + one action", (*MEMORY_OFF_ENTITIES.flags, *ONE_FRAME_ONE_ACTION),
    entity_state=True,
)
MEMORY_OFF_ENTITIES_NO_DECAY = Variant(
    f"{MEMORY_OFF_ENTITIES.name} + no weight decay", (*MEMORY_OFF_ENTITIES.flags, *NO_WEIGHT_DECAY),
    entity_state=True,
)
MEMORY_OFF_ENTITIES_ONE_FRAME = Variant(
    f"{MEMORY_OFF_ENTITIES.name} + one frame + one action + no weight decay",
    (*MEMORY_OFF_ENTITIES.flags, *ONE_FRAME_FLAGS),
    entity_state=True,
)
# The cue says which of the cubes that the working memory shows is the target: let the memory rewrite the
# working-memory tokens before the denoiser reads them (Chi's condition encoder), as the state MLP does with
# the cue in the upper bound.
VPWEM_COND = Variant("DP-VPWEM condition layers", ("--policy.condition_layers=2",))
# The probe (mikasa_memory_probe.py) finds the cue squashed by the compressor: ask the memory to keep what
# it was pushed (an auxiliary recall loss, nn/recall.py), as the whole frame or its episode-specific residual.
VPWEM_RECALL = Variant("DP-VPWEM memory batch-norm + recall", (*VPWEM_BN.flags, "--policy.memory_recall_weight=1"))
VPWEM_RESIDUAL = Variant(
    "DP-VPWEM memory batch-norm + residual recall", (*VPWEM_RECALL.flags, "--policy.memory_recall_target=residual")
)
# Both halves: a memory that keeps the cue (recall) and working tokens it can rewrite (condition layers).
VPWEM_RECALL_COND = Variant(
    "DP-VPWEM memory batch-norm + recall + condition layers", (*VPWEM_RECALL.flags, *VPWEM_COND.flags)
)
# The cue selects one of the cubes the working memory shows: a product of two tokens, which the denoiser's
# attention failed to compose even from a memory that kept the cue (recall). Hand every working-memory token
# an MLP of itself and the memory, as the state MLP gets the cue next to the cubes in the upper bound.
VPWEM_RECALL_FUSION = Variant(
    "DP-VPWEM memory batch-norm + recall + memory fusion", (*VPWEM_RECALL.flags, "--policy.memory_fusion=mlp")
)
# The cue frame's embedding carries the cue only weakly (cue shift 0.29): the encoder learns through the
# working memory only, and no action during the cue depends on its colour. Let the loss reach it through the
# memory too.
VPWEM_ENCODER_GRAD = Variant(
    "DP-VPWEM memory batch-norm + recall + memory fusion + encoder grad",
    (*VPWEM_RECALL_FUSION.flags, "--policy.memory_encoder_grad=true"),
)
# The memory holds the cue on every seed of the row above, yet success stays near 0.5: how much of it is
# memory dropout (memory_dropout's default 0.3 of the training samples act without the memory)?
VPWEM_NO_DROPOUT, VPWEM_DROPOUT_HALF = (
    Variant(f"DP-VPWEM memory batch-norm + recall + memory fusion + encoder grad + memory dropout {rate}",
            (*VPWEM_ENCODER_GRAD.flags, f"--policy.memory_dropout={rate}"))
    for rate in (0, 0.5)
)
# CueRecall's delay-100 recipe (docs/memory_sweep.md) on top of that row: a write gate whose first pass writes in
# full, back-propagation through the last 20 compressor passes, and a linear read-back of every encoded frame's
# low-dim inputs (the cube positions and, in the cue frames, the cue colour among them).
VPWEM_ENCODER_GRAD_GATE_RECON = Variant(
    "DP-VPWEM memory batch-norm + recall + memory fusion + encoder grad + gate (full first write) + BPTT 20 + "
    "observation reconstruction",
    (
        *VPWEM_ENCODER_GRAD.flags,
        "--policy.memory_gate=true",
        "--policy.memory_gate_first_write=full",
        "--policy.compressor_bptt_pushes=20",
        "--policy.observation_reconstruction_weight=1",
    ),
)
# The headline row's misses on `stock` are stopped short of the right cube (docs/results/mikasa_stock.md): the arm
# settles on a blend of cube positions. Each action token reading its own frame (as in the memory-off rows above)
# is the conditioning that taught the cube choice offline on 3 of 3 seeds. On `stock` seed 1: 0.74 against 0.86.
VPWEM_RECIPE_FRAME_ACTIONS = Variant(
    f"{VPWEM_ENCODER_GRAD_GATE_RECON.name} + frame-conditioned actions",
    (*VPWEM_ENCODER_GRAD_GATE_RECON.flags, "--policy.frame_conditioned_actions=true"),
)
# The one-frame entity-state recipe that took the nine-cube upper bound to 1.00, on the memory task: the working
# memory is the current frame, the episodic memory carries the cue.
VPWEM_RECIPE_ENTITIES_ONE_FRAME = Variant(
    f"{VPWEM_ENCODER_GRAD_GATE_RECON.name} + entity state (slot in keys) + one frame + one action + no weight decay",
    (*VPWEM_ENCODER_GRAD_GATE_RECON.flags, "--policy.state_entity_slots=keys", *ONE_FRAME_FLAGS),
    entity_state=True,
)
# That row's encoder builds its query from the current frame, which on rc9 no longer shows the cue (0.24, H 0.30):
# let the episodic memory query the newest frame's cubes, as the cue-visible frame's own features do in the upper
# bound: a second read queried by the memory (`state_entity_memory_query=second_read`, 0.18; its attention stayed
# uniform, 0.11-0.14 on the cued cube, while the encoder's own cue-less heads settled on fixed cubes), or the
# memory in the encoder's own query (`encoder`, 0.62 / 0.94 / 0.92 on seeds 1-3; on `stock` 0.90 / 0.92 / 0.92,
# where the row without it scores 0.90 / 0.86 / 0.92: its four heads' fixed cubes cover all three), so that no
# cue-less read of the cubes is left for the denoiser.
VPWEM_RECIPE_MEMORY_QUERY, VPWEM_RECIPE_MEMORY_IN_QUERY = (
    Variant(
        f"{VPWEM_RECIPE_ENTITIES_ONE_FRAME.name} + {what}",
        (*VPWEM_RECIPE_ENTITIES_ONE_FRAME.flags, f"--policy.state_entity_memory_query={mode}"),
        entity_state=True,
    )
    for what, mode in (("memory-queried cubes", "second_read"), ("memory in the cube query", "encoder"))
)
# On rc9 seed 1 that row's four heads split the colours between them and left two colours to no head (seeds 2-3:
# one head covers eight or nine). With one head the read that selects must cover every colour itself: 0.32 on seed
# 1 (four heads: 0.62); it selected for three colours, and the memory held the cue less well (0.77-0.93).
VPWEM_RECIPE_MEMORY_IN_QUERY_ONE_HEAD = Variant(
    f"{VPWEM_RECIPE_MEMORY_IN_QUERY.name} + one head",
    (*VPWEM_RECIPE_MEMORY_IN_QUERY.flags, "--policy.state_entity_heads=1"),
    entity_state=True,
)
# Seed 1's heads read the memory-free read's fixed cubes with weight ~1 when the cue is 0 or 4, so those colours
# pass no gradient towards their own cube. Key dropout (`state_entity_key_dropout`: each cube hidden from each head
# a quarter of the time in training) did not free them: 0.14 on seed 1. QK-norm (`state_entity_qk_norm`, bounded
# logits) did on seed 1 (0.96) but scored 0.80 and 0.30 on seeds 2-3 (without: 0.94, 0.92): both stay off.
VPWEM_RECIPE_MEMORY_IN_QUERY_KEY_DROPOUT, VPWEM_RECIPE_MEMORY_IN_QUERY_QK_NORM = (
    Variant(f"{VPWEM_RECIPE_MEMORY_IN_QUERY.name} + {what}", (*VPWEM_RECIPE_MEMORY_IN_QUERY.flags, flag), entity_state=True)
    for what, flag in (
        ("key dropout 0.25", "--policy.state_entity_key_dropout=0.25"), ("QK-norm", "--policy.state_entity_qk_norm=true")
    )
)
# A hypothesis for why the memory-free read settles on fixed cubes: with the slot in the keys only, every hidden
# cube's value is the same record, so on the cue frame (one cube shown) the read can tell the colour only by how
# much weight each head puts on the shown cube; heads become detectors of fixed colours, whose saturated softmax
# the memory's query then has to overcome. With the slot in the values too, what the read returns can carry the
# shown cube's identity instead. Measured: 0.20 on seed 1 (the read never selected, the memory held the cue less
# well).
VPWEM_RECIPE_MEMORY_IN_QUERY_SLOT_VALUES = Variant(
    f"{VPWEM_RECIPE_MEMORY_IN_QUERY.name} + slot in values too",
    tuple(
        "--policy.state_entity_slots=keys_values" if flag == "--policy.state_entity_slots=keys" else flag
        for flag in VPWEM_RECIPE_MEMORY_IN_QUERY.flags
    ),
    entity_state=True,
)
# As many heads as cubes: on `stock` four heads' fixed cubes cover all three and the memory picks among their
# reads at the denoiser (0.89 without the memory in the query); on rc9 four heads cannot cover nine cubes. Screened
# at step 3000 (`--stop-at 3000`, seeds 1-3): no colour left to no head on seeds 1-2, one on seed 3 (four heads:
# six, three, one).
VPWEM_RECIPE_MEMORY_IN_QUERY_16_HEADS = Variant(
    f"{VPWEM_RECIPE_MEMORY_IN_QUERY.name} + 16 heads",
    (*VPWEM_RECIPE_MEMORY_IN_QUERY.flags, "--policy.state_entity_heads=16"),
    entity_state=True,
)
# The same three changes on the headline row with the flat state MLP (any task): cheaper steps, and the upper
# bound's flat MLP gained from them too (0.34 -> 0.46 on rc9_cue_visible).
VPWEM_RECIPE_ONE_FRAME = Variant(
    f"{VPWEM_ENCODER_GRAD_GATE_RECON.name} + one frame + one action + no weight decay",
    (*VPWEM_ENCODER_GRAD_GATE_RECON.flags, *ONE_FRAME_FLAGS),
)
DELAY_TASKS = ("gap5", "gap30", "gap100", "gap300", "long")
MEMORY_FIXES = [
    VPWEM_BN, VPWEM_COND, VPWEM_RECALL, VPWEM_RESIDUAL, VPWEM_RECALL_COND, VPWEM_RECALL_FUSION, VPWEM_ENCODER_GRAD,
    VPWEM_BN_ENCODER_GRAD, VPWEM_NO_DROPOUT, VPWEM_DROPOUT_HALF, VPWEM_ENCODER_GRAD_GATE_RECON,
    VPWEM_RECIPE_FRAME_ACTIONS, VPWEM_RECIPE_ONE_FRAME,
]
VARIANTS = {
    name: [
        VPWEM,
        *MEMORY_FIXES,
        *([INPUT_CACHE] if name.removesuffix("_tcp") in DELAY_TASKS else []),
        MEMORY_OFF,
        MEMORY_OFF_ONE_FRAME,
        *(
            [
                MEMORY_OFF_ENTITIES_SLOT_VALUES, MEMORY_OFF_ENTITIES, MEMORY_OFF_ENTITIES_FRAME_ACTIONS,
                MEMORY_OFF_ENTITIES_ONE_FRAME_DECAY, MEMORY_OFF_ENTITIES_NO_DECAY, MEMORY_OFF_ENTITIES_ONE_FRAME,
                VPWEM_RECIPE_ENTITIES_ONE_FRAME, VPWEM_RECIPE_MEMORY_QUERY, VPWEM_RECIPE_MEMORY_IN_QUERY,
                VPWEM_RECIPE_MEMORY_IN_QUERY_ONE_HEAD, VPWEM_RECIPE_MEMORY_IN_QUERY_KEY_DROPOUT,
                VPWEM_RECIPE_MEMORY_IN_QUERY_QK_NORM, VPWEM_RECIPE_MEMORY_IN_QUERY_SLOT_VALUES,
                VPWEM_RECIPE_MEMORY_IN_QUERY_16_HEADS,
            ]
            if task.state_entities
            else []
        ),
    ]
    for name, task in TASKS.items()
}


def delay_plot(summary: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 3.4))
    for variant in dict.fromkeys(variant for name in GAPS for variant in VARIANTS[name]):
        points = sorted(
            (GAPS[r["task"]], r["success_mean"], r["success_std"])
            for r in summary
            if r["task"] in GAPS and r["variant"] == variant.name
        )
        if points:
            x, y, err = zip(*points, strict=True)
            label = "\n".join(textwrap.wrap(variant.name, 60))  # the fix rows' names are long
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
    ax.axhline(1 / 3, ls="--", c="k", lw=0.8, label="chance")
    ax.set_xscale("log")
    ax.set_xlabel("cue-to-choice delay (steps)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2))  # below the axes, not over them
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def choice_frames(task: Task) -> tuple[int, ...]:
    """Episode frames at which every episode of ``task`` shows the cubes, so the cue can only come from memory:
    from the step the cubes appear (``gap<N>``: 5 + N, ``GAP_REACH_STEPS`` before the end; the stock 25-step
    tasks: by step 10) to the last."""
    if task.env.get("task", "").endswith("-Long-VLA-v0") or task.env.get("obs_type", "state") != "state":
        raise SystemExit(f"task {task.name!r} has no memory-probe screen (state-mode 25-step and gap tasks only)")
    if "empty_steps" in task.env:
        appear = task.env["cue_steps"] + task.env["empty_steps"]
        last = appear + GAP_REACH_STEPS - 1
    else:
        appear, last = 10, 24
    return appear, appear + 4, appear + 10, last


def screen_summary(rows: list[dict], frames: tuple[int, ...]) -> dict:
    """What an early checkpoint's probe rows (``mikasa_memory_probe.probe``) say at the choice ``frames``: how
    well the episodic memory holds the cue (its worst frame), and, with the memory in the cube query, that
    read's best head's mean weight on the cued cube and the cued colours no head picks at some frame."""
    at = [r for r in rows if r["frame"] in frames]
    reads = [r for r in at if r["what"] == "the memory-queried read"]
    return {
        "memory accuracy (worst frame)": min(r["accuracy"] for r in at if r["what"] == "memory"),
        "memory-queried read on the cued cube": sum(r["weight"] for r in reads) / len(reads) if reads else None,
        "unread colours": sorted({c for r in reads for c in r["unread_colours"]}) if reads else None,
    }


def screen_probe(checkpoint: Path, task: Task, dataset: Path) -> dict:
    """``--stop-at``'s measurement: the memory probe on the training demos at the task's choice frames."""
    import mikasa_memory_probe

    frames = choice_frames(task)
    out = checkpoint.parents[2] / f"screen_probe_{checkpoint.parent.name}"  # beside the run's train/ and eval/
    argv = ["--policy-path", str(checkpoint), "--dataset", str(dataset), "--frames", ",".join(map(str, frames)),
            "--episodes", "150", "--replay", "0", "--out", str(out)]
    mikasa_memory_probe.main(argv)
    rows = json.loads((out / "probe.json").read_text())["rows"]
    return {**screen_summary(rows, frames), "probe": str(out / "probe.json")}


BENCHMARK = runner.Benchmark(
    title="MIKASA-Robo RememberColor: DP-VPWEM vs memory-off DP",
    description=__doc__,
    default_out="outputs/bench_mikasa",
    budgets=BUDGETS,
    tasks=TASKS,
    variants=VARIANTS,
    base_flags=BASE_FLAGS,
    chance=1 / 3,
    trainer="lerobot-vpwem-train",
    screen=screen_probe,
)


def main() -> None:
    args, summary = runner.main(BENCHMARK)
    if any(r["task"] in GAPS for r in summary):
        delay_plot(summary, args.out / "delay.png")


if __name__ == "__main__":
    main()
