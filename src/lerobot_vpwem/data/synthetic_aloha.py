"""A synthetic LeRobotDataset in the layout of ALOHA / AgileX bimanual teleop data, for tests and benchmarks.

Layout as those datasets record it: 14-D ``observation.state`` and ``action`` (two 6-joint arms + grippers),
cameras ``cam_high``, ``cam_low``, ``cam_left_wrist``, ``cam_right_wrist`` under ``observation.images.*``
(video-encoded by default), 50 fps, long episodes. The content is a smooth random joint trajectory per
episode (the action is the next state) and camera frames that move with it, so encoders have something
to see; it measures cost and plumbing, not learning.

    python -m lerobot_vpwem.data.synthetic_aloha --root data/aloha_synth --episodes 4 --frames 600
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

CAMERAS = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
JOINTS = [f"{arm}_{joint}" for arm in ("left", "right") for joint in ARM_JOINTS]
FPS = 50


def make_synthetic_aloha(
    root: str | Path,
    n_episodes: int,
    frames: int | list[int],
    *,
    cameras: int = 3,
    image_shape: tuple[int, int] = (96, 128),
    wrist_shape: tuple[int, int] | None = None,
    video: bool = True,
    seed: int = 0,
    repo_id: str = "local/aloha_synthetic",
) -> Path:
    """Write the dataset to ``root`` (must not exist). ``frames``: one length for all episodes, or one per
    episode. ``wrist_shape``: give the wrist cameras another (H, W) than ``image_shape``, as real rigs do."""
    if not 1 <= cameras <= len(CAMERAS):
        raise ValueError(f"`cameras` must be in [1, {len(CAMERAS)}], got {cameras}.")
    lengths = [frames] * n_episodes if isinstance(frames, int) else list(frames)
    if len(lengths) != n_episodes:
        raise ValueError(f"{len(lengths)} episode lengths given for {n_episodes} episodes.")
    shapes = {
        name: (wrist_shape if wrist_shape is not None and "wrist" in name else image_shape)
        for name in CAMERAS[:cameras]
    }
    features = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "action": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        **{
            f"observation.images.{name}": {
                "dtype": "video" if video else "image",
                "shape": (*shape, 3),
                "names": ["height", "width", "channels"],
            }
            for name, shape in shapes.items()
        },
    }
    dataset = LeRobotDataset.create(repo_id, FPS, features=features, root=root, use_videos=video)
    rng = np.random.default_rng(seed)
    for length in lengths:
        # Smooth joint trajectory: integrated noise, low-passed; action = next state (position control).
        velocity = np.cumsum(rng.normal(0, 0.02, (length + 1, 14)), axis=0)
        state = np.cumsum(velocity, axis=0) / 50.0
        state = (state - state.mean(0)).astype(np.float32)
        for t in range(length):
            frame = {"observation.state": state[t], "action": state[t + 1], "task": "synthetic bimanual task"}
            for i, (name, (height, width)) in enumerate(shapes.items()):
                frame[f"observation.images.{name}"] = _render(state[t], i, height, width)
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return Path(root)


def _render(state: np.ndarray, camera: int, height: int, width: int) -> np.ndarray:
    """A gradient background and a bright square whose position follows two joints (per camera)."""
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[..., 0] = np.linspace(0, 120, width, dtype=np.uint8)[None, :]
    image[..., 1] = np.linspace(0, 120, height, dtype=np.uint8)[:, None]
    image[..., 2] = 40 * camera
    y = int((np.tanh(state[2 * camera]) + 1) / 2 * (height - 9))
    x = int((np.tanh(state[2 * camera + 1]) + 1) / 2 * (width - 9))
    image[y : y + 8, x : x + 8] = 255
    return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    args = parser.parse_args()
    make_synthetic_aloha(args.root, args.episodes, args.frames, cameras=args.cameras, image_shape=(args.height, args.width))


if __name__ == "__main__":
    main()
