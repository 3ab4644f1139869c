"""Does a trained policy's episodic memory carry the cue? A step-by-step probe on CueRecall.

Rolls a VPWEM-family checkpoint out on CueRecall with every target forced in ``--episodes-per-target``
episodes and, at every ``--every``-th step, measures across the episodes how well the episodic memory (the M
tokens the denoiser reads) tells the targets apart:

- ``accuracy``: leave-one-out nearest-centroid accuracy of the target from the memory (chance 1/n_choices);
- ``cue shift``: mean distance between the per-target mean memories over the mean memory norm, i.e. how far
  the cue moves the memory. A memory that separates the targets only by a tiny shift is one the denoiser has
  to amplify, and the policy's own jitter (its actions differ across episodes) can drown it.

``--hold-still`` executes the expert's action (hold at 0) before the go step instead of the policy's, which
removes that jitter: if the memory then separates the targets but the policy still fails, the denoiser is
not reading the memory. Success per target is reported at the end and, without ``--hold-still``, the fraction
of episodes whose pointer the policy moved off 0 by the success radius before the go step (an early guess that
its later steps may keep, since the pointer is observed), with their success. Where the failures go: for each
cued target, the fraction of its episodes that ended nearest each target; and how the targets lie in the cue
frame's embedding and in the memory before the go step (distances between their mean rows: a cue embedded
between two others on a line can be told apart by a nearest centroid yet read as a blend of them).

    python benchmarks/memory_probe.py --policy-path outputs/train/checkpoints/last/pretrained_model

The task defaults to the CueRecall baselines benchmark's (cue in frames 0-1, go step 40 of 50). Prints a table
and writes ``--out``/probe.json and probe.md (the command and the table).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from baselines_cue_recall import TASK
from checkpoints import load_policy
from lerobot_cli import command_line
from torch import Tensor

from lerobot_vpwem.envs.cue_recall import CueRecall, cue_recall_expert


def separation(features: Tensor, labels: Tensor) -> tuple[float, float]:
    """features (E, F) one row per episode, labels (E,) long in [0, K). Returns (leave-one-out nearest-centroid
    accuracy, mean centroid distance / mean row norm). Every label needs >= 2 episodes."""
    features = features.double()
    classes = labels.unique()
    counts = torch.stack([(labels == k).sum() for k in classes]).double()  # (K,)
    if bool((counts < 2).any()):
        raise ValueError("Every target needs at least 2 episodes for a leave-one-out centroid.")
    sums = torch.stack([features[labels == k].sum(0) for k in classes])  # (K, F)
    own = (labels[:, None] == classes[None, :]).double()  # (E, K)
    centroids = (sums[None] - own[..., None] * features[:, None]) / (counts[None, :, None] - own[..., None])  # (E, K, F)
    predicted = classes[(centroids - features[:, None]).norm(dim=-1).argmin(dim=1)]
    means = sums / counts[:, None]
    shift = torch.pdist(means).mean() / features.norm(dim=1).mean().clamp(min=1e-12)
    return float((predicted == labels).double().mean()), float(shift)


def centroid_distances(features: Tensor, labels: Tensor) -> list[list[float]]:
    """features (E, F), labels (E,) in [0, K). Returns the (K, K) distances between the per-target mean rows: how
    the targets lie relative to each other, e.g. one between two others on a line, which a nearest-centroid
    accuracy does not show."""
    features = features.flatten(1).double()
    means = torch.stack([features[labels == k].mean(0) for k in labels.unique()])  # (K, F)
    return torch.cdist(means, means).round(decimals=3).tolist()


def ended_nearest(finals: np.ndarray, targets: np.ndarray, labels: np.ndarray) -> list[list[float]]:
    """finals (E, P) final pointers, targets (K, P), labels (E,). Row k: the fraction of target-k episodes that
    ended nearest each target (the diagonal is the right one)."""
    nearest = np.linalg.norm(finals[:, None] - targets[None], axis=-1).argmin(1)  # (E,)
    return [[round(float((nearest[labels == k] == j).mean()), 3) for j in range(len(targets))] for k in range(len(targets))]


def load_memory_policy(path: Path):
    """Any VPWEM-family checkpoint written by lerobot-train, with its pre/post-processors."""
    policy, preprocessor, postprocessor = load_policy(path)
    if not getattr(policy.config, "use_episodic_memory", False):
        raise SystemExit(f"{path} is a {policy.config.type!r} policy without episodic memory: there is nothing to probe.")
    return policy, preprocessor, postprocessor


@torch.no_grad()
def probe(
    policy, preprocessor, postprocessor, env_kwargs: dict, episodes_per_target: int, every: int, hold_still: bool,
    seed: int,
) -> dict:
    """Run one batch of episodes (every target ``episodes_per_target`` times) and return the probe's numbers."""
    obs_type = "pixels_agent_pos" if policy.config.image_features else "agent_pos"
    probe_env = CueRecall(**env_kwargs, obs_type=obs_type)
    labels = torch.arange(probe_env.n_choices).repeat_interleave(episodes_per_target)  # (E,)
    envs = [CueRecall(**env_kwargs, obs_type=obs_type) for _ in labels]
    observations = [env.reset(seed=seed + i, options={"target": int(k)})[0] for i, (env, k) in enumerate(zip(envs, labels))]
    torch.manual_seed(seed)
    policy.reset()
    config, rows = policy.config, []
    moved = np.zeros(len(envs), dtype=bool)  # (E,) pointer left 0 by >= the success radius before the go step
    for t in range(probe_env.episode_length):
        stacked = {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
        batch = preprocessor({**preprocess_observation(stacked), "task": [""] * len(envs)})
        actions = postprocessor(policy.select_action(batch)).numpy()  # (E, 1)
        if t == 0:  # the newest working-memory token: the embedding of the cue frame
            cue_frame = centroid_distances(policy.memory_state.window[:, -1], labels)
        if t % every == 0 or t == probe_env.go_step - 1:
            memory = policy.episodic_memory.flatten(1)  # (E, M * D)
            accuracy, shift = separation(memory, labels)
            pushed = max(0, (t - config.n_obs_steps) // config.subsample_ratio + 1)
            rows.append({"step": t, "frames_pushed": pushed, "accuracy": accuracy, "cue_shift": shift})
            if t == probe_env.go_step - 1:
                memory_before_go = centroid_distances(memory, labels)
        if hold_still and t < probe_env.go_step:
            actions = np.stack([cue_recall_expert(env) for env in envs])
        if t < probe_env.go_step:
            moved |= np.linalg.norm(np.clip(actions, -1.0, 1.0), axis=1) >= probe_env.success_threshold
        observations = [env.step(action)[0] for env, action in zip(envs, actions)]
    finals = np.array([env.pointer for env in envs])  # (E, pointer_dims)
    success = np.linalg.norm(finals - probe_env.targets[labels.numpy()], axis=1) < probe_env.success_threshold
    per_target = [float(success[labels.numpy() == k].mean()) for k in range(probe_env.n_choices)]
    return {
        "rows": rows,
        "success_per_target": per_target,
        "chance": 1 / probe_env.n_choices,
        "success": success.tolist(),  # per episode
        "ended_nearest": ended_nearest(finals, probe_env.targets, labels.numpy()),  # (K, K), rows: the cued target
        "cue_frame_distances": cue_frame,  # (K, K) between the targets' mean cue-frame embeddings
        "memory_distances_before_go": memory_before_go,  # (K, K) the same for the memory the go step reads
        "moved_before_go": None if hold_still else moved.tolist(),  # per episode; the expert's hold never moves
    }


def early_moves(result: dict) -> dict:
    """The episodes whose pointer left 0 before the go step: their fraction and their success rate (None if none)."""
    moved, success = np.array(result["moved_before_go"]), np.array(result["success"])
    return {
        "moved_before_go": round(float(moved.mean()), 3),
        "success_when_moved": round(float(success[moved].mean()), 3) if moved.any() else None,
    }


def _matrix(title: str, rows: list[list[float]]) -> str:
    header = " | ".join(str(j) for j in range(len(rows)))
    lines = [f"{title}:", "", f"| target | {header} |", "|---" * (len(rows) + 1) + "|"]
    return "\n".join(lines + [f"| {k} | " + " | ".join(f"{v:.2f}" for v in row) + " |" for k, row in enumerate(rows)])


def table(result: dict) -> str:
    lines = ["| step | frames pushed | target accuracy | cue shift |", "|---|---|---|---|"]
    lines += [f"| {r['step']} | {r['frames_pushed']} | {r['accuracy']:.2f} | {r['cue_shift']:.3f} |" for r in result["rows"]]
    rates = ", ".join(f"{rate:.2f}" for rate in result["success_per_target"])
    text = "\n".join(lines) + f"\n\nsuccess per target: {rates} (chance accuracy {result['chance']:.2f})"
    text += "\n\n" + _matrix("cued target -> ended nearest target (fraction of its episodes)", result["ended_nearest"])
    text += "\n\n" + _matrix("distances between the targets' mean cue-frame embeddings", result["cue_frame_distances"])
    text += "\n\n" + _matrix("the same for the memory before the go step", result["memory_distances_before_go"])
    if result["moved_before_go"] is None:  # --hold-still: the expert held the pointer
        return text
    moves = early_moves(result)
    text += f"; pointer left 0 before the go step in {moves['moved_before_go']:.2f} of the episodes"
    return text + (f" (success there {moves['success_when_moved']:.2f})" if moves["success_when_moved"] is not None else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    for name, default in TASK.env.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=default)
    parser.add_argument("--episodes-per-target", type=int, default=20)
    parser.add_argument("--every", type=int, default=5, help="probe every this many steps (and before the go step)")
    parser.add_argument("--hold-still", action="store_true", help="execute the expert's hold before the go step")
    parser.add_argument("--seed", type=int, default=10_000, help="first env seed; also seeds the diffusion noise")
    parser.add_argument("--out", type=Path, default=Path("outputs/memory_probe"))
    args = parser.parse_args(argv)
    env_kwargs = {name: getattr(args, name) for name in TASK.env}
    policy, preprocessor, postprocessor = load_memory_policy(args.policy_path)
    result = probe(
        policy, preprocessor, postprocessor, env_kwargs, args.episodes_per_target, args.every, args.hold_still, args.seed
    )
    result["setup"] = {"policy_path": str(args.policy_path), "env": env_kwargs, **{
        k: getattr(args, k) for k in ("episodes_per_target", "hold_still", "seed")}}
    write_probe(args.out, command_line(["benchmarks/memory_probe.py", *(argv or sys.argv[1:])]), result, table(result))
    return 0


def write_probe(out: Path, command: str, result: dict, report: str) -> None:
    """Print ``report`` and write ``out``/probe.json (``result``) and probe.md (the command, then the report)."""
    print(report)
    out.mkdir(parents=True, exist_ok=True)
    (out / "probe.json").write_text(json.dumps(result, indent=2))
    (out / "probe.md").write_text(f"`{command}`\n\n{report}\n")
    print(f"probe: {out / 'probe.json'}, {out / 'probe.md'}")


if __name__ == "__main__":
    raise SystemExit(main())
