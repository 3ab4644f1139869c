"""Collect scripted-expert demonstrations of the bundled memory tasks into a local LeRobotDataset (v3).

The env is built from the same ``EnvConfig`` that ``lerobot-eval --env.type=...`` uses, so a dataset
and an evaluation env made with the same knobs agree on features, fps and task string. Every episode
is kept (failures included); the expert's success rate is reported so a broken expert fails loudly.

Example::

    lerobot-vpwem-collect --env reacher_memory --episodes 100 --root data/reacher_memory
    lerobot-vpwem-collect --env mikasa --task RememberColor3-VLA-v0 --cue-steps 3 --empty-steps 30 \
        --episodes 100 --root data/mikasa_gap30
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import gymnasium as gym
import datasets
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_config
from lerobot.utils.constants import ACTION
from tqdm import tqdm

from lerobot_vpwem.envs.experts import DEFAULT_NOISE, EXPERTS, NoisyExpert

ENV_NAMES = tuple(EXPERTS)


def dataset_features(cfg: EnvConfig, env: gym.Env, video: bool) -> dict[str, dict]:
    """LeRobotDataset feature spec for the env's observations (renamed via ``features_map``) and actions."""
    e = env.unwrapped
    features = {
        cfg.features_map["agent_pos"]: {
            "dtype": "float32",
            "shape": tuple(cfg.features["agent_pos"].shape),
            "names": list(e.state_names),
        },
        ACTION: {
            "dtype": "float32",
            "shape": tuple(cfg.features[ACTION].shape),
            "names": list(e.action_names),
        },
    }
    if "environment_state" in cfg.features:
        features[cfg.features_map["environment_state"]] = {
            "dtype": "float32",
            "shape": tuple(cfg.features["environment_state"].shape),
            "names": list(e.env_state_names),
        }
    if "pixels" in cfg.features:
        features[cfg.features_map["pixels"]] = {
            "dtype": "video" if video else "image",
            "shape": tuple(cfg.features["pixels"].shape),
            "names": ["height", "width", "channels"],
        }
    return features


def collect_dataset(
    env_name: str,
    root: str | Path,
    n_episodes: int,
    seed: int = 0,
    *,
    repo_id: str | None = None,
    noise: float | None = None,
    video: bool = False,
    progress: bool = True,
    **env_kwargs,
) -> tuple[Path, float]:
    """Roll out the scripted expert for ``n_episodes`` (episode ``i`` uses seed ``seed + i``) and save them.

    ``env_kwargs`` are fields of the env's ``EnvConfig`` (``obs_type``, ``cue_steps``, ``go_step``,
    ``episode_length``, ...). ``noise`` is the relative action noise (default per env, see
    ``experts.DEFAULT_NOISE``); the executed action is stored. ``root`` must not exist yet.
    Returns the dataset root and the expert's success rate.
    """
    if env_name not in EXPERTS:
        raise ValueError(f"unknown env {env_name!r}; expected one of {ENV_NAMES}")
    if n_episodes < 1:
        raise ValueError("n_episodes must be >= 1")
    cfg = make_env_config(env_name, **env_kwargs)
    noise = DEFAULT_NOISE[env_name] if noise is None else noise
    env = gym.make(cfg.gym_id, disable_env_checker=True, **cfg.gym_kwargs)
    task = env.unwrapped.task_description
    dataset = LeRobotDataset.create(
        repo_id=repo_id or f"local/{env_name}",
        fps=cfg.fps,
        features=dataset_features(cfg, env, video),
        root=root,
        use_videos=video,
    )
    # save_episode() shows a `datasets` progress bar per episode; ours already counts episodes.
    bars_were_on = not datasets.are_progress_bars_disabled()
    datasets.disable_progress_bars()
    try:
        successes = 0
        bar = tqdm(range(n_episodes), desc=f"collecting {env_name}", unit="ep", disable=not progress)
        for i in bar:
            expert = NoisyExpert(EXPERTS[env_name], noise, seed=seed + i)
            obs, info = env.reset(seed=seed + i)
            done = False
            while not done:
                action = expert(env)
                frame = {cfg.features_map[key]: value for key, value in obs.items()}
                dataset.add_frame({**frame, ACTION: action, "task": task})
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            successes += bool(info["is_success"])
            dataset.save_episode()
            bar.set_postfix(success=f"{successes / (i + 1):.3f}")
        dataset.finalize()
    finally:
        if bars_were_on:
            datasets.enable_progress_bars()
    env.close()
    return Path(dataset.root), successes / n_episodes


def _config_fields(env_name: str) -> set[str]:
    return {f.name for f in dataclasses.fields(EnvConfig.get_choice_class(env_name))}


# CLI flag -> EnvConfig field, for the task knobs; each applies only to envs whose config has the field.
_KNOBS = {
    "task": str,
    "episode_length": int,
    "cue_steps": int,
    "empty_steps": int,
    "go_step": int,
    "n_choices": int,
    "n_targets": int,
    "target_radius": float,
    "success_threshold": float,
    "observation_height": int,
    "observation_width": int,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-vpwem-collect", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, choices=ENV_NAMES)
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--root", type=Path, required=True, help="dataset directory (must not exist)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED + i")
    parser.add_argument("--obs-type", default="agent_pos", choices=("agent_pos", "pixels_agent_pos"))
    parser.add_argument("--repo-id", default=None, help="default: local/<env>")
    parser.add_argument(
        "--noise", type=float, default=None, help=f"relative action noise (default {DEFAULT_NOISE})"
    )
    parser.add_argument("--video", action="store_true", help="store images as video instead of PNG frames")
    parser.add_argument(
        "--min-success", type=float, default=0.98, help="exit non-zero below this success rate"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    for name, kind in _KNOBS.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    knobs = {name: getattr(args, name) for name in _KNOBS if getattr(args, name) is not None}
    unknown = sorted(set(knobs) - _config_fields(args.env))
    if unknown:
        parser.error(
            f"{', '.join('--' + k.replace('_', '-') for k in unknown)} do(es) not apply to --env {args.env}"
        )

    start = time.perf_counter()
    root, rate = collect_dataset(
        args.env,
        args.root,
        args.episodes,
        args.seed,
        repo_id=args.repo_id,
        noise=args.noise,
        video=args.video,
        progress=not args.quiet,
        obs_type=args.obs_type,
        **knobs,
    )
    elapsed = time.perf_counter() - start
    print(f"wrote {args.episodes} episodes to {root} in {elapsed:.1f} s; expert success {rate:.3f}")
    if rate < args.min_success:
        print(f"error: expert success {rate:.3f} < --min-success {args.min_success}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
