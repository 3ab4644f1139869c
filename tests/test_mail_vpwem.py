"""MailVpwemPolicy: the Mamba denoiser's sequence layout and causality, backend choice, the reused VPWEM
policy machinery (training, stateful inference, save/load), and LeRobot's CLI."""

import json
import math
import sys
import types

import pytest
import torch
from mambapy.mamba import MambaBlock

from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_vpwem.nn.mamba_backend import make_mamba_mixer, select_mamba_backend
from lerobot_vpwem.nn.mamba_denoiser import MambaDenoiser
from lerobot_vpwem.policies.mail_vpwem.configuration_mail_vpwem import MailVpwemConfig
from lerobot_vpwem.policies.mail_vpwem.modeling_mail_vpwem import MailVpwemPolicy

from helpers import ACTION_DIM, assert_same_actions, cli_eval, cli_train, frame, tiny_config, tiny_policy, train_batch

TINY_MAMBA = dict(mamba_layers=2, mamba_d_state=4)


def mail_policy(**overrides) -> MailVpwemPolicy:
    return tiny_policy(policy_cls=MailVpwemPolicy, **{**TINY_MAMBA, **overrides})


def denoiser(n_memory_tokens=2, backend="mambapy") -> MambaDenoiser:
    torch.manual_seed(0)
    return MambaDenoiser(
        action_dim=ACTION_DIM, n_action_tokens=9, n_obs_tokens=2, n_memory_tokens=n_memory_tokens, dim=16,
        n_layers=2, d_state=4, d_conv=4, expand=2, dropout=0.1, backend=backend,
    )


@pytest.fixture
def no_mamba_ssm(monkeypatch):
    monkeypatch.setitem(sys.modules, "mamba_ssm", None)  # `import mamba_ssm` now raises ImportError


@pytest.fixture
def fake_mamba_ssm(monkeypatch):
    """An importable `mamba_ssm` whose `Mamba` records its constructor arguments (the real one needs CUDA)."""
    calls = []

    def mamba(**kwargs):
        calls.append(kwargs)
        return torch.nn.Identity()

    monkeypatch.setitem(sys.modules, "mamba_ssm", types.SimpleNamespace(Mamba=mamba))
    return calls


def test_config_defaults_and_validation():
    config = MailVpwemConfig()
    assert config.type == "mail_vpwem"
    assert (config.mamba_layers, config.mamba_d_state, config.mamba_d_conv, config.mamba_expand) == (4, 16, 4, 2)
    assert config.mamba_backend == "auto"
    with pytest.raises(ValueError, match="mamba_backend"):
        tiny_config(config_cls=MailVpwemConfig, mamba_backend="cuda")
    with pytest.raises(ValueError, match="mamba_d_state"):
        tiny_config(config_cls=MailVpwemConfig, mamba_d_state=0)


@pytest.mark.parametrize("memory", [True, False])
def test_forward_backward_shapes(memory):
    policy = mail_policy(use_episodic_memory=memory)
    assert isinstance(policy.model.denoiser, MambaDenoiser)
    assert (policy.model.compressor is None) is not memory
    batch = train_batch(policy)
    loss, info = policy(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    mixer_grads = [p.grad for block in policy.model.denoiser.blocks for p in block.mixer.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in mixer_grads)
    assert ("memory_frames" in info) is memory
    per_sample, _ = policy(batch, reduction="none")
    assert per_sample.shape == (4,)


def test_sequence_layout_step_memory_working_actions():
    with_memory, plain_mail = denoiser(n_memory_tokens=2), denoiser(n_memory_tokens=0)
    assert with_memory.pos.shape == (1, 1 + 2 + 2 + 9, 16)
    assert plain_mail.pos.shape == (1, 1 + 0 + 2 + 9, 16) and plain_mail.memory_in is None
    condition = with_memory.encode_condition(torch.randn(3, 2, 16), torch.randn(3, 2, 16))
    assert condition.shape == (3, 2 + 2, 16)
    assert with_memory(torch.randn(3, 9, ACTION_DIM), torch.tensor([0, 4, 9]), condition).shape == (3, 9, ACTION_DIM)


def test_outputs_depend_only_on_earlier_tokens():
    """The scan is causal: action output i sees the condition and actions <= i, never later actions."""
    model = denoiser().eval()
    condition = torch.randn(2, 4, 16)
    actions, steps = torch.randn(2, 9, ACTION_DIM), torch.tensor([3, 7])
    with torch.no_grad():
        base = model(actions, steps, condition)
        changed = actions.clone()
        changed[:, 5] += torch.randn(2, ACTION_DIM)
        after = model(changed, steps, condition)
        memory_changed = condition.clone()
        memory_changed[:, 0] += torch.randn(2, 16)  # not a constant shift: LayerNorm would erase that
        after_memory = model(actions, steps, memory_changed)
    torch.testing.assert_close(after[:, :5], base[:, :5], rtol=0, atol=0)
    assert (after[:, 5:] - base[:, 5:]).abs().amax(dim=-1).min() > 0
    assert (after_memory - base).abs().amax(dim=-1).min() > 0  # every action token follows the memory tokens


def test_mixer_parameters_have_mamba_ssm_names_and_shapes():
    """The layout of mamba-ssm 2.3.2.post1 `Mamba` (see `mamba_backend`), so checkpoints move between backends."""
    d_model, d_state, d_conv, expand = 16, 4, 4, 2
    inner, rank = expand * d_model, math.ceil(d_model / 16)
    expected = {
        "in_proj.weight": (2 * inner, d_model),
        "conv1d.weight": (inner, 1, d_conv),
        "conv1d.bias": (inner,),
        "x_proj.weight": (rank + 2 * d_state, inner),
        "dt_proj.weight": (inner, rank),
        "dt_proj.bias": (inner,),
        "A_log": (inner, d_state),
        "D": (inner,),
        "out_proj.weight": (d_model, inner),
    }
    for block in denoiser().blocks:
        assert isinstance(block.mixer, MambaBlock)
        assert {k: tuple(v.shape) for k, v in block.mixer.state_dict().items()} == expected


def test_backend_auto_is_mambapy_on_cpu():
    assert select_mamba_backend() == "mambapy"
    assert select_mamba_backend("auto", "cpu") == "mambapy"
    assert select_mamba_backend("mambapy", "cuda") == "mambapy"
    with pytest.raises(ValueError, match="mamba_backend"):
        select_mamba_backend("triton")


def test_backend_mamba_ssm_without_the_package_names_the_fix(no_mamba_ssm):
    assert select_mamba_backend("auto", "cuda") == "mambapy"  # falls back, with a warning
    with pytest.raises(ImportError, match=r"pip install mamba-ssm.*mamba_backend=auto"):
        select_mamba_backend("mamba_ssm", "cuda")
    with pytest.raises(ImportError, match="mamba-ssm"):
        mail_policy(mamba_backend="mamba_ssm")


def test_backend_mamba_ssm_when_importable(fake_mamba_ssm):
    assert select_mamba_backend("auto", "cuda") == "mamba_ssm"
    assert select_mamba_backend("auto", "cpu") == "mambapy"
    with pytest.raises(ValueError, match="only on CUDA"):
        select_mamba_backend("mamba_ssm", "cpu")
    make_mamba_mixer("mamba_ssm", d_model=16, d_state=4, d_conv=3, expand=2)
    assert fake_mamba_ssm == [dict(d_model=16, d_state=4, d_conv=3, expand=2)]
    model = denoiser(backend="mamba_ssm")
    with pytest.raises(RuntimeError, match="need CUDA tensors"):
        model(torch.randn(1, 9, ACTION_DIM), torch.tensor([1]), torch.randn(1, 4, 16))


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    policy = mail_policy()
    loss, _ = policy(train_batch(policy))
    loss.backward()
    policy.update()
    policy.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["type"] == "mail_vpwem"
    loaded = MailVpwemPolicy.from_pretrained(tmp_path)
    assert loaded.config.mamba_layers == 2 and int(loaded.ema.num_updates) == 1
    torch.manual_seed(0)
    assert_same_actions(policy, loaded, [frame() for _ in range(12)])


@pytest.mark.slow
def test_train_and_eval_through_the_cli(tmp_path):
    dataset, _ = collect_dataset("cue_recall", tmp_path / "data", n_episodes=3, seed=0, progress=False)
    out = cli_train(
        tmp_path, dataset, "train", "--policy.mamba_layers=1", "--policy.mamba_d_state=4", policy_type="mail_vpwem"
    )
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "mail_vpwem" and config["mamba_layers"] == 1
    info = cli_eval(tmp_path, checkpoint, "--eval.n_episodes=2")
    metrics = info["per_task"][0]["metrics"]
    assert info["overall"]["n_episodes"] == 2 and [r > 0 for r in metrics["sum_rewards"]] == metrics["successes"]
