"""Contract tests through LeRobot's real, unmodified entry points (subprocesses, offline, tiny datasets)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_vpwem.envs.collect import collect_dataset

BIN = Path(sys.executable).parent
TINY_POLICY = [
    "--policy.device=cpu",
    "--policy.dim_model=32",
    "--policy.denoiser_layers=1",
    "--policy.denoiser_heads=2",
    "--policy.compressor_heads=2",
    "--policy.spatial_softmax_num_keypoints=8",
    "--policy.max_history_frames=20",
    "--policy.num_train_timesteps=5",
]


def run(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{' '.join(command)}\n--- stdout\n{result.stdout[-4000:]}\n--- stderr\n{result.stderr[-6000:]}"
    return result


def train(tmp_path: Path, dataset: Path, out: str, *extra: str) -> Path:
    run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=vpwem",
            "--dataset.repo_id=local/cue_recall",
            f"--dataset.root={dataset}",
            f"--output_dir={tmp_path / out}",
            "--steps=4",
            "--save_freq=2",
            "--batch_size=4",
            "--num_workers=0",
            "--log_freq=1",
            *TINY_POLICY,
            *extra,
        ],
        tmp_path,
    )
    return tmp_path / out


def test_plugin_is_discovered_without_flags_in_a_fresh_process(tmp_path):
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "register_third_party_plugins()\n"
        "assert 'vpwem' in PreTrainedConfig.get_known_choices(), PreTrainedConfig.get_known_choices()\n"
        "assert 'cue_recall' in EnvConfig.get_known_choices()\n"
        "print('discovered')\n"
    )
    assert "discovered" in run([sys.executable, "-c", code], tmp_path).stdout


@pytest.mark.parametrize("obs_type", ["agent_pos", "pixels_agent_pos"])
def test_train_resume_and_eval_through_the_cli(tmp_path, obs_type):
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=4, seed=0, obs_type=obs_type, progress=False)
    out = train(tmp_path, dataset, "train")
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "vpwem"
    assert (checkpoint / "model.safetensors").exists()
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").exists()

    if obs_type == "agent_pos":  # resume continues from step 4 to 6, restoring the EMA counter too
        run(
            [
                str(BIN / "lerobot-train"),
                f"--config_path={checkpoint / 'train_config.json'}",
                "--resume=true",
                "--steps=6",
            ],
            tmp_path,
        )
        step = json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
        assert step["step"] == 6
        from safetensors.torch import load_file

        weights = load_file(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
        assert int(weights["ema.num_updates"]) == 6

    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=cue_recall",
            f"--env.obs_type={obs_type}",
            "--eval.n_episodes=3",
            "--eval.batch_size=2",
            "--policy.device=cpu",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    text = json.dumps(info)
    assert "pc_success" in text


def test_memory_off_baseline_trains_with_a_two_frame_history(tmp_path):
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=3, seed=0, progress=False)
    out = train(tmp_path, dataset, "train", "--policy.use_episodic_memory=false")
    config = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["use_episodic_memory"] is False
    from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

    policy = VpwemPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert policy.model.compressor is None
    action = policy.select_action({"observation.state": torch.zeros(1, 5)})
    assert action.shape == (1, 1)
