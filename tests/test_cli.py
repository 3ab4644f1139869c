"""Contract tests through LeRobot's real, unmodified entry points (subprocesses, offline, tiny datasets)."""

from __future__ import annotations

import json
import sys

import pytest
import torch

from lerobot_vpwem.envs.collect import collect_dataset

from helpers import BIN, cli_eval, cli_train, run_cli


def test_plugin_is_discovered_without_flags_in_a_fresh_process(tmp_path):
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "register_third_party_plugins()\n"
        "known = PreTrainedConfig.get_known_choices()\n"
        "assert {'vpwem', 'mail_vpwem'} <= set(known), known\n"
        "assert 'cue_recall' in EnvConfig.get_known_choices()\n"
        "print('discovered')\n"
    )
    assert "discovered" in run_cli([sys.executable, "-c", code], tmp_path).stdout


@pytest.mark.slow
@pytest.mark.parametrize("obs_type", ["agent_pos", "pixels_agent_pos"])
def test_train_resume_and_eval_through_the_cli(tmp_path, obs_type):
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=4, seed=0, obs_type=obs_type, progress=False)
    out = cli_train(tmp_path, dataset, "train")
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "vpwem"
    assert (checkpoint / "model.safetensors").exists()
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").exists()

    if obs_type == "agent_pos":  # resume continues from step 4 to 6, restoring the EMA counter too
        run_cli(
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

    # an inference-only override on the saved config, as a user would pass it (agent_pos only: one is enough)
    guidance = ["--policy.memory_guidance_scale=2"] if obs_type == "agent_pos" else []
    info = cli_eval(tmp_path, checkpoint, f"--env.obs_type={obs_type}", "--eval.n_episodes=3", *guidance)
    metrics = info["per_task"][0]["metrics"]
    assert info["overall"]["n_episodes"] == 3 and len(metrics["successes"]) == 3
    # CueRecall pays 1 only at a success: the returns must agree with the success flags.
    assert [r > 0 for r in metrics["sum_rewards"]] == metrics["successes"]


@pytest.mark.slow
def test_memory_off_baseline_trains_with_a_two_frame_history(tmp_path):
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=3, seed=0, progress=False)
    out = cli_train(tmp_path, dataset, "train", "--policy.use_episodic_memory=false")
    config = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["use_episodic_memory"] is False
    from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

    policy = VpwemPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert policy.model.compressor is None
    action = policy.select_action({"observation.state": torch.zeros(1, 5)})
    assert action.shape == (1, 1)
