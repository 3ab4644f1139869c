"""Pushing to the hub through lerobot-train, with the hub client intercepted (tests/fake_hub): the exact files
uploaded, inference-only weights, the model card's memory section, and a load round trip with identical actions."""

import json
import os
import shutil
from pathlib import Path

import pytest
from helpers import cli_eval, cli_train, frame
from lerobot.policies.factory import make_pre_post_processors
from safetensors import safe_open

from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

FAKE_HUB = Path(__file__).parent / "fake_hub"
REPO_ID = "tester/vpwem-cue-recall"


@pytest.fixture(scope="module")
def pushed(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("hub")
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=3, seed=0, progress=False)
    hub = tmp_path / "hub"
    env = {"PYTHONPATH": os.pathsep.join([str(FAKE_HUB), os.environ.get("PYTHONPATH", "")]), "FAKE_HUB_DIR": str(hub)}
    out = cli_train(tmp_path, dataset, "train", "--policy.push_to_hub=true", f"--policy.repo_id={REPO_ID}", extra_env=env)
    return tmp_path, out / "checkpoints" / "last" / "pretrained_model", hub / REPO_ID


@pytest.mark.slow
def test_push_uploads_config_inference_weights_processors_and_a_memory_model_card(pushed):
    _, local, uploaded = pushed
    files = {p.relative_to(uploaded).as_posix() for p in uploaded.rglob("*") if p.is_file()}
    assert files == {
        "README.md", "config.json", "model.safetensors", "train_config.json",
        "policy_preprocessor.json", "policy_preprocessor_step_3_normalizer_processor.safetensors",
        "policy_postprocessor.json", "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
    }
    assert json.loads((uploaded / "config.json").read_text())["type"] == "vpwem"
    with safe_open(uploaded / "model.safetensors", "pt") as f:
        keys = set(f.keys())
    assert keys and all(k.startswith("model.") for k in keys - {"ema.num_updates"})  # no online/EMA duplicate
    assert (uploaded / "model.safetensors").stat().st_size < 0.55 * (local / "model.safetensors").stat().st_size
    card = (uploaded / "README.md").read_text()
    assert "## Memory (VPWEM)" in card and "| subsample ratio r (one memory frame per r frames) | 5 |" in card
    assert "| training history | 20 frames |" in card and "| training dataset fps | 10 |" in card
    assert "| memory normalisation (`memory_norm`) | batch |" in card and "| encoder trained through the memory | yes |" in card


@pytest.mark.slow
def test_an_upload_loads_back_with_the_local_checkpoints_actions(pushed):
    tmp_path, local, uploaded = pushed
    from helpers import assert_same_actions

    assert_same_actions(VpwemPolicy.from_pretrained(local), VpwemPolicy.from_pretrained(uploaded), [frame() for _ in range(9)])
    info = cli_eval(tmp_path, uploaded, "--eval.n_episodes=2")  # lerobot-eval takes the uploaded folder as is
    assert info["overall"]["n_episodes"] == 2


@pytest.mark.slow
def test_a_missing_processor_file_is_named_in_the_error(pushed, tmp_path):
    _, _, uploaded = pushed
    broken = tmp_path / "broken"
    shutil.copytree(uploaded, broken)
    (broken / "policy_preprocessor.json").unlink()
    config = VpwemPolicy.from_pretrained(broken).config
    with pytest.raises(Exception, match="policy_preprocessor.json"):
        make_pre_post_processors(config, pretrained_path=str(broken))
