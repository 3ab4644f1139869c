"""How does a MIKASA checkpoint fail? Rolls it out and sorts every episode by how it ended.

A success rate says how often the arm ends at rest on the cued cube; this says what the other episodes did,
which tells a memory failure from a control failure:

- ``success``: the strict rule (at rest within 5 cm of the cued cube, never at rest on another);
- ``rested on another cube``: at some step at rest within 5 cm of a wrong cube;
- ``ended nearest a wrong cube``: it went for the wrong cube (what a memory failure looks like);
- ``stopped short``: the cued cube is the nearest but more than 5 cm away (a control failure);
- ``moving at the end``: within 5 cm of the cued cube but not at rest at the last step.

It also counts the episodes whose arm moved (any action component above 0.5 in magnitude; the expert holds
still with noise 0.1) before the cubes appeared: a lurch on a guessed direction, which an action chunk
executed open-loop across that step produces. And it records which cube the arm first heads for: the cube
whose direction (in the table plane, from where the end-effector was when the cubes appeared) best matches
its displacement ``HEADING_STEPS`` steps later. A wrong first heading is a wrong decision at the frame where
the memory must be read; a right heading that ends elsewhere is a later drift.

``--n-action-steps`` replans at another rate than the checkpoint's, ``--memory-guidance-scale`` guides the
denoiser by the memory and ``--noise-scheduler-type`` / ``--num-inference-steps`` sample actions another way
(e.g. deterministic DDIM in 10 steps: the training noise schedule is the same): inference-only settings, so one
checkpoint can be compared both ways. Each episode also records when the cubes appeared and whether the arm was
at rest at the end (an arm that ran out of time or one that settled off target), where the end-effector
and the cubes were at the end, and the ``shortfall``: how far short of the cued cube the arm stopped along
its way there (negative: it overshot); the table averages the short and the overshooting episodes apart.

    python benchmarks/mikasa_outcomes.py --policy-path outputs/.../pretrained_model --task stock_cue_visible

Rolls the episodes the benchmark evaluates (env seeds 10000.. by default) through the same
pre-processor -> ``select_action`` -> post-processor path as ``lerobot-eval``, one env, one episode at a
time. Prints a table and writes ``--out``/outcomes.json and outcomes.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from checkpoints import load_policy
from lerobot.envs.utils import preprocess_observation
from lerobot_cli import EVAL_SEED, command_line
from mikasa_memory import TASKS

from lerobot_vpwem.envs.mikasa import GOAL_THRESH, MikasaRememberColor

OUTCOMES = ("success", "rested on another cube", "ended nearest a wrong cube", "stopped short", "moving at the end")
HEADINGS = ("cued cube", "wrong cube", "none")  # the cube the arm first heads for
EARLY_MOVE = 0.5  # |action| above this before the cubes appear counts as a move
HEADING_STEPS = 3  # steps after the cubes appear at which the heading is read (the expert arrives within ~12)
HEADING_MIN_MOVE = 0.01  # m; a smaller displacement has no heading
# Settings that change how a checkpoint acts, not what it learned: each can be overridden here.
INFERENCE_SETTINGS = ("n_action_steps", "memory_guidance_scale", "noise_scheduler_type", "num_inference_steps")


def first_heading(start: np.ndarray, now: np.ndarray, cubes: np.ndarray) -> int | None:
    """The cube the end-effector heads for: start, now (3,) end-effector positions, cubes (n_cubes, 3).

    Compares directions in the table (x, y) plane; None when the end-effector moved less than
    ``HEADING_MIN_MOVE`` there.
    """
    moved = (now - start)[:2]
    if np.linalg.norm(moved) < HEADING_MIN_MOVE:
        return None
    to_cubes = cubes[:, :2] - start[:2]  # (n_cubes, 2)
    cosine = to_cubes @ moved / (np.linalg.norm(to_cubes, axis=1) * np.linalg.norm(moved) + 1e-9)
    return int(np.argmax(cosine))


def shortfall(start: np.ndarray, end: np.ndarray, cube: np.ndarray) -> float:
    """How far short of ``cube`` the end-effector stopped on its way from ``start`` (all (3,), metres): the
    table-plane offset end - cube projected on the direction from the cube back to the start; positive = it
    stopped between where it set off and the cube, negative = it overshot."""
    back = (start - cube)[:2]
    return float((end - cube)[:2] @ back / (np.linalg.norm(back) + 1e-9))


def outcome(final_distances: np.ndarray, target: int, info: dict) -> str:
    """final_distances (n_cubes,): TCP to each cube centre at the last step; ``info`` the last step's info."""
    if info["is_success"]:
        return "success"
    if info["rested_on_other"]:
        return "rested on another cube"
    if int(np.argmin(final_distances)) != target:
        return "ended nearest a wrong cube"
    if final_distances[target] > GOAL_THRESH:
        return "stopped short"
    return "moving at the end"


@torch.no_grad()
def rollout(policy, preprocessor, postprocessor, env: MikasaRememberColor, seed: int) -> dict:
    """One episode; returns its outcome, how and when the arm moved and where it and the cubes ended."""
    obs, _ = env.reset(seed=seed)
    policy.reset()
    moved_early = False
    start = heading = None
    for _ in range(env.episode_length):
        if env.t == env.manipulation_start:
            start = env.tcp_position
        if env.t == env.manipulation_start + HEADING_STEPS:
            heading = first_heading(start, env.tcp_position, env.cube_positions())
        batch = {key: np.asarray(value)[None] for key, value in obs.items()}  # a batch of one env
        batch = preprocessor({**preprocess_observation(batch), "task": [env.task_description]})
        action = postprocessor(policy.select_action(batch)).numpy()[0]  # (4,)
        moved_early |= env.t < env.manipulation_start and bool(np.abs(action[:3]).max() > EARLY_MOVE)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    cubes, tcp = env.cube_positions(), env.tcp_position  # (n_cubes, 3), (3,) at the last step
    distances = np.linalg.norm(cubes - tcp, axis=1)  # (n_cubes,)
    return {
        "seed": seed,
        "outcome": outcome(distances, env.target_index, info),
        "distance_to_cued_cube": round(float(distances[env.target_index]), 4),
        "moved_before_cubes_appeared": moved_early,
        "first_heading": "none" if heading is None else "cued cube" if heading == env.target_index else "wrong cube",
        "cubes_appeared_at_step": env.manipulation_start,
        "shortfall": None if start is None else round(shortfall(start, tcp, cubes[env.target_index]), 4),
        "at_rest_at_end": bool(info["at_rest"]),
        "final_tcp_position": np.round(tcp, 4).tolist(),
        "cube_positions": np.round(cubes, 4).tolist(),  # the cued one at cued_cube
        "cued_cube": int(env.target_index),
    }


def summarise(episodes: list[dict]) -> dict:
    counts = Counter(e["outcome"] for e in episodes)
    headings = Counter((e["outcome"], e["first_heading"]) for e in episodes)
    return {
        "episodes": len(episodes),
        "rates": {name: counts[name] / len(episodes) for name in OUTCOMES},
        "first_heading": {
            name: {heading: headings[name, heading] / len(episodes) for heading in HEADINGS} for name in OUTCOMES
        },
        "moved_before_cubes_appeared": sum(e["moved_before_cubes_appeared"] for e in episodes) / len(episodes),
        # Short and past apart: a mean over both signs would let a 7 cm undershoot cancel a 7 cm overshoot.
        "mean_stopped_short": {name: _mean(_shortfalls(episodes, name, short=True)) for name in OUTCOMES},
        "mean_overshoot": {name: _mean(_shortfalls(episodes, name, short=False)) for name in OUTCOMES},
        "by_cued_cube": by_cued_cube(episodes),
    }


def by_cued_cube(episodes: list[dict]) -> dict[str, dict]:
    """Per cued cube (a colour): its episodes, their success and how often the arm first headed for it. A policy
    whose memory reads some colours and not others fails on those colours only, which the rates above average away."""
    cubes = sorted({e["cued_cube"] for e in episodes})
    split = {}
    for cube in cubes:
        mine = [e for e in episodes if e["cued_cube"] == cube]
        split[str(cube)] = {
            "episodes": len(mine),
            "success": sum(e["outcome"] == "success" for e in mine) / len(mine),
            "first_heading_cued": sum(e["first_heading"] == "cued cube" for e in mine) / len(mine),
        }
    return split


def _shortfalls(episodes: list[dict], name: str, short: bool) -> list[float]:
    """The distances (metres, >= 0) by which the episodes ending as ``name`` stopped short of the cued cube
    (``short``) or overshot it."""
    values = [e["shortfall"] for e in episodes if e["outcome"] == name and e["shortfall"] is not None]
    return [v for v in values if v >= 0] if short else [-v for v in values if v < 0]


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def table(summary: dict) -> str:
    """One row per outcome; the heading columns split its fraction by the cube the arm first headed for."""
    lines = ["| outcome | fraction of episodes | " + " | ".join(f"first headed for: {h}" for h in HEADINGS)
             + " | mean stopped short by (cm) | mean overshot by (cm) |", "|---|---|" + "---|" * (len(HEADINGS) + 2)]
    for name, rate in summary["rates"].items():
        split = " | ".join(f"{summary['first_heading'][name][h]:.2f}" for h in HEADINGS)
        short, past = (summary[key][name] for key in ("mean_stopped_short", "mean_overshoot"))
        lines.append(f"| {name} | {rate:.2f} | {split} | {_centimetres(short)} | {_centimetres(past)} |")
    lines.append(f"| (moved before the cubes appeared) | {summary['moved_before_cubes_appeared']:.2f} |"
                 + " |" * (len(HEADINGS) + 2))
    lines += ["", "| cued cube | episodes | success | first headed for it |", "|---|---|---|---|"]
    lines += [f"| {cube} | {row['episodes']} | {row['success']:.2f} | {row['first_heading_cued']:.2f} |"
              for cube, row in summary["by_cued_cube"].items()]
    return "\n".join(lines) + f"\n\n{summary['episodes']} episodes\n"


def _centimetres(metres: float | None) -> str:
    return "" if metres is None else f"{100 * metres:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--task", choices=sorted(TASKS), default="stock", help="a mikasa_memory.py task")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help="first env seed; also seeds the diffusion noise")
    parser.add_argument("--n-action-steps", type=int, default=None, help="replan every this many steps (default: saved)")
    parser.add_argument("--memory-guidance-scale", type=float, default=None,
                        help="classifier-free guidance on the episodic memory (default: saved)")
    parser.add_argument("--noise-scheduler-type", choices=("DDPM", "DDIM"), default=None,
                        help="the sampler of the actions (default: saved; the training noise schedule is shared)")
    parser.add_argument("--num-inference-steps", type=int, default=None, help="denoising steps (default: saved)")
    parser.add_argument("--out", type=Path, default=Path("outputs/mikasa_outcomes"))
    args = parser.parse_args(argv)
    task = TASKS[args.task]
    if "obs_type" in task.env:
        raise SystemExit(f"--task {args.task} is a camera task; this tool rolls out state-mode tasks only.")
    overrides = {
        name: value
        for name in INFERENCE_SETTINGS
        if (value := getattr(args, name)) is not None
    }
    policy, preprocessor, postprocessor = load_policy(args.policy_path, **overrides)
    env = MikasaRememberColor(render_mode=None, **task.env)
    torch.manual_seed(args.seed)
    try:
        episodes = [rollout(policy, preprocessor, postprocessor, env, args.seed + i) for i in range(args.episodes)]
    finally:
        env.close()
    summary = summarise(episodes)
    setup = {"policy_path": str(args.policy_path), "task": args.task, "env": task.env, "seed": args.seed,
             **{name: getattr(policy.config, name) for name in INFERENCE_SETTINGS}}
    report = table(summary)
    print(report)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "outcomes.json").write_text(json.dumps({"setup": setup, **summary, "per_episode": episodes}, indent=2))
    command = command_line(["benchmarks/mikasa_outcomes.py", *(argv if argv is not None else sys.argv[1:])])
    (args.out / "outcomes.md").write_text(f"`{command}`\n\n{report}")
    print(f"outcomes: {args.out / 'outcomes.json'}, {args.out / 'outcomes.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
