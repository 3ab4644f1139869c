"""Collect scripted-expert demonstrations of the bundled memory tasks into a local LeRobotDataset (v3).

The env is built from the same ``EnvConfig`` that ``lerobot-eval --env.type=...`` uses, so a dataset
and an evaluation env made with the same knobs agree on features, fps and task string. By default every
episode is kept (failures included); ``--successes_only=true`` keeps the expert's successes only, trying the
next env seed after each failure. The expert's success rate is reported so a broken expert fails loudly.

Example::

    lerobot-vpwem-collect --env.type=reacher_memory --episodes=100 --root=data/reacher_memory
    lerobot-vpwem-collect --env.type=mikasa --env.task=RememberColor3-VLA-v0 --env.cue_steps=3 \
        --env.empty_steps=30 --episodes=100 --root=data/mikasa_gap30
    lerobot-vpwem-collect --env.type=long_square --episodes=200 --successes_only=true --root=data/long_square
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from pathlib import Path

import datasets
import draccus
from draccus.utils import DecodingError, ParsingError
import gymnasium as gym
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_config
from lerobot.utils.constants import ACTION
from tqdm import tqdm

from lerobot_vpwem.envs.experts import DEFAULT_NOISE, EXPERTS, NoisyExpert

ENV_NAMES = tuple(EXPERTS)


class TooFewSuccesses(RuntimeError):
    """``successes_only`` ran out of attempts before it had saved the episodes it was asked for."""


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
    # One camera ("pixels") or several ("pixels/<camera>", as env obs {"pixels": {camera: image}}).
    for key, feature in cfg.features.items():
        if key == "pixels" or key.startswith("pixels/"):
            features[cfg.features_map[key]] = {
                "dtype": "video" if video else "image",
                "shape": tuple(feature.shape),
                "names": ["height", "width", "channels"],
            }
    return features


def flat_observation(obs: dict) -> dict:
    """``{"pixels": {camera: image}}`` -> ``{"pixels/<camera>": image}``, the keys of ``EnvConfig.features_map``."""
    flat = {}
    for key, value in obs.items():
        if isinstance(value, dict):
            flat.update({f"{key}/{name}": item for name, item in value.items()})
        else:
            flat[key] = value
    return flat


def expert_episode(
    gym_env: gym.Env, cfg: EnvConfig, expert: NoisyExpert, seed: int, task: str
) -> tuple[list[dict], bool]:
    """One expert rollout from ``reset(seed=seed)``: its frames (dataset keys, the executed action) and
    whether it succeeded. Frames are buffered so that a discarded episode never reaches the dataset."""
    frames = []
    obs, info = gym_env.reset(seed=seed)
    done = False
    while not done:
        action = expert(gym_env)
        frame = {cfg.features_map[key]: value for key, value in flat_observation(obs).items()}
        frames.append({**frame, ACTION: action, "task": task})
        obs, _, terminated, truncated, info = gym_env.step(action)
        done = terminated or truncated
    return frames, bool(info["is_success"])


def collect_dataset(
    env: str | EnvConfig,
    root: str | Path,
    n_episodes: int,
    seed: int = 0,
    *,
    repo_id: str | None = None,
    noise: float | None = None,
    video: bool = False,
    successes_only: bool = False,
    progress: bool = True,
    **env_kwargs,
) -> tuple[Path, float]:
    """Roll out the scripted expert and save ``n_episodes`` episodes; attempt ``i`` uses env seed ``seed + i``.

    ``env`` is an env type name with ``env_kwargs`` as fields of its ``EnvConfig`` (``obs_type``,
    ``cue_steps``, ``go_step``, ``episode_length``, ...), or that config itself. ``noise`` is the relative
    action noise (default per env, see ``experts.DEFAULT_NOISE``); the executed action is stored. With
    ``successes_only`` a failed attempt is discarded and the next seed tried, for at most ``2 * n_episodes``
    attempts (an expert below 50 % is broken): past that, ``TooFewSuccesses`` is raised and ``root`` removed.
    ``root`` must not exist yet.
    Returns the dataset root and the expert's success rate over all attempts.
    """
    cfg = make_env_config(env, **env_kwargs) if isinstance(env, str) else env
    env_name = cfg.type
    if env_name not in EXPERTS:
        raise ValueError(f"env type {env_name!r} has no scripted expert; expected one of {ENV_NAMES}")
    if n_episodes < 1:
        raise ValueError("n_episodes must be >= 1")
    noise = DEFAULT_NOISE[env_name] if noise is None else noise
    max_attempts = 2 * n_episodes if successes_only else n_episodes
    gym_env = gym.make(cfg.gym_id, disable_env_checker=True, **cfg.gym_kwargs)
    task = gym_env.unwrapped.task_description
    dataset = LeRobotDataset.create(
        repo_id=repo_id or f"local/{env_name}",
        fps=cfg.fps,
        features=dataset_features(cfg, gym_env, video),
        root=root,
        use_videos=video,
    )
    # save_episode() shows a `datasets` progress bar per episode; ours already counts episodes.
    bars_were_on = not datasets.are_progress_bars_disabled()
    datasets.disable_progress_bars()
    try:
        attempts = successes = saved = 0
        with tqdm(total=n_episodes, desc=f"collecting {env_name}", unit="ep", disable=not progress) as bar:
            while saved < n_episodes:
                if attempts == max_attempts:
                    shutil.rmtree(dataset.root)  # a partial, unfinalised dataset: nothing to resume from
                    raise TooFewSuccesses(
                        f"the {env_name} expert succeeded on {successes} of {attempts} attempts (env seeds {seed}.."
                        f"{seed + attempts - 1}, noise {noise}), too few for {n_episodes} successful episodes; "
                        "lower the noise (--noise) or keep its failures (--successes_only=false)"
                    )
                expert = NoisyExpert(EXPERTS[env_name], noise, seed=seed + attempts)
                frames, success = expert_episode(gym_env, cfg, expert, seed + attempts, task)
                attempts += 1
                successes += success
                if success or not successes_only:
                    for frame in frames:
                        dataset.add_frame(frame)
                    dataset.save_episode()
                    saved += 1
                    bar.update()
                bar.set_postfix(success=f"{successes / attempts:.3f}")
        dataset.finalize()
    finally:
        if bars_were_on:
            datasets.enable_progress_bars()
        gym_env.close()
    return Path(dataset.root), successes / attempts


@dataclasses.dataclass
class CollectConfig:
    """``lerobot-vpwem-collect`` flags. The env takes the same ``--env.type=... --env.<field>=...`` flags as
    ``lerobot-eval``, so a dataset and its evaluation env are built from one spelling of the task."""

    env: EnvConfig
    episodes: int
    root: Path  # dataset directory; must not exist yet
    seed: int = 0  # attempt i uses env seed `seed + i`
    repo_id: str | None = None  # default: local/<env.type>
    noise: float | None = None  # relative action noise; default per env (experts.DEFAULT_NOISE)
    video: bool = False  # store images as video instead of PNG frames
    successes_only: bool = False  # discard the expert's failed episodes (the next env seed is tried instead)
    # Exit non-zero below this expert success rate (a broken expert fails loudly). Not checked with
    # successes_only, whose dataset holds successes only (an expert below 0.5 fails there instead).
    min_success: float = 0.98
    progress: bool = True


def main(argv: list[str] | None = None) -> int:
    try:
        cfg = draccus.parse(config_class=CollectConfig, args=sys.argv[1:] if argv is None else argv)
    except (DecodingError, ParsingError) as error:  # a wrong flag: the message, not a traceback
        raise SystemExit(f"lerobot-vpwem-collect: {error}") from None
    if cfg.env.type not in EXPERTS:
        raise SystemExit(f"lerobot-vpwem-collect: --env.type={cfg.env.type} has no scripted expert; choose one of {ENV_NAMES}")
    start = time.perf_counter()
    try:
        root, rate = collect_dataset(
            cfg.env, cfg.root, cfg.episodes, cfg.seed, repo_id=cfg.repo_id, noise=cfg.noise, video=cfg.video,
            successes_only=cfg.successes_only, progress=cfg.progress,
        )
    except TooFewSuccesses as error:  # the message names the fix
        print(f"error: {error}", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - start
    kept = "its successes only" if cfg.successes_only else "failures included"
    print(f"wrote {cfg.episodes} episodes ({kept}) to {root} in {elapsed:.1f} s; expert success {rate:.3f}")
    if rate < cfg.min_success and not cfg.successes_only:
        print(f"error: expert success {rate:.3f} < --min_success {cfg.min_success}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
