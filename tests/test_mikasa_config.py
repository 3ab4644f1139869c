"""``--env.type=mikasa`` checks that need neither ManiSkill nor Vulkan (the env itself: test_mikasa.py)."""

import subprocess
import sys

import pytest

from lerobot_vpwem.envs import MikasaEnv
from lerobot_vpwem.envs.mikasa import TASKS, env_state_names, resolve_phases
from lerobot_vpwem.envs.vulkan import read_env_file


def test_config_features_and_gym_kwargs():
    cfg = MikasaEnv()
    assert cfg.gym_id == "gym_mikasa/RememberColor3-VLA-v0" and cfg.fps == 20 and cfg.episode_length == 25
    assert {k: v.shape for k, v in cfg.features.items()} == {
        "action": (4,),
        "agent_pos": (25,),
        "environment_state": (12,),
    }
    assert cfg.features_map["environment_state"] == "observation.environment_state"
    assert cfg.gym_kwargs["max_episode_steps"] == 25
    pixels = MikasaEnv(obs_type="pixels_agent_pos", observation_height=64, observation_width=48)
    assert {k: v.shape for k, v in pixels.features.items()} == {
        "action": (4,),
        "agent_pos": (25,),
        "pixels": (64, 48, 3),
    }
    assert MikasaEnv(task="RememberColor9-VLA-v0").features["environment_state"].shape == (36,)


def test_cue_visible_upper_bound_adds_the_one_hot_cue_in_state_mode_only():
    cfg = MikasaEnv(cue_visible=True)
    assert cfg.features["environment_state"].shape == (15,) and cfg.gym_kwargs["cue_visible"] is True
    with pytest.raises(ValueError, match="obs_type='agent_pos'"):
        MikasaEnv(cue_visible=True, obs_type="pixels_agent_pos")


def test_tcp_cube_frame_renames_the_cube_records_keeps_their_shape_and_refuses_bad_input():
    cfg = MikasaEnv(task="RememberColor9-VLA-v0", cue_visible=True, cube_frame="tcp")
    assert cfg.features["environment_state"].shape == (45,) and cfg.gym_kwargs["cube_frame"] == "tcp"
    names = env_state_names(9, True, "tcp")
    assert names[:4] == ["cube0_dx_tcp", "cube0_dy_tcp", "cube0_dz_tcp", "cube0_visible"] and names[-1] == "cue_8"
    with pytest.raises(ValueError, match=r"choose one of \['tcp', 'world'\]"):
        MikasaEnv(cube_frame="gripper")
    with pytest.raises(ValueError, match="obs_type='agent_pos'"):
        MikasaEnv(cube_frame="tcp", obs_type="pixels_agent_pos")


def test_phase_lengths():
    assert MikasaEnv(task="RememberColor3-Long-VLA-v0").episode_length == 600
    assert resolve_phases("RememberColor3-VLA-v0") == ((1, 5), (1, 5), 25)
    assert resolve_phases("RememberColor3-VLA-v0", cue_steps=3, empty_steps=30) == ((3, 3), (30, 30), 53)
    assert resolve_phases("RememberColor3-Long-VLA-v0", empty_steps=300) == ((10, 100), (300, 300), 420)
    assert MikasaEnv(cue_steps=3, empty_steps=100).episode_length == 123
    assert MikasaEnv(cue_steps=3, empty_steps=100, episode_length=130).gym_kwargs["max_episode_steps"] == 130
    with pytest.raises(ValueError, match="leaves no step"):
        MikasaEnv(cue_steps=3, empty_steps=30, episode_length=30)
    with pytest.raises(ValueError):
        MikasaEnv(cue_steps=0)


def test_broken_rl_variant_is_refused_with_a_pointer_to_the_vla_one():
    with pytest.raises(ValueError, match=r"RememberColor3-VLA-v0"):
        MikasaEnv(task="RememberColor3-v0")
    with pytest.raises(ValueError, match="unsupported"):
        MikasaEnv(task="ShellGameTouch-v0")
    with pytest.raises(ValueError, match="obs_type"):
        MikasaEnv(obs_type="state")


def test_gym_ids_are_registered_without_importing_maniskill():
    code = (
        "import sys, gymnasium as gym, lerobot_vpwem.envs\n"
        f"assert all(f'gym_mikasa/{{t}}' in gym.registry for t in {TASKS!r})\n"
        "heavy = [m for m in ('mani_skill', 'sapien', 'mikasa_robo_suite') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_read_vulkan_env_file(tmp_path):
    path = tmp_path / "vulkan.env"
    path.write_text(
        "# comment\n"
        "export VK_ICD_FILENAMES=/opt/lvp/lvp_icd.json\n"
        "export LD_LIBRARY_PATH=/opt/lvp/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}\n"
    )
    assert read_env_file(path) == {"VK_ICD_FILENAMES": "/opt/lvp/lvp_icd.json", "LD_LIBRARY_PATH": "/opt/lvp/lib"}
