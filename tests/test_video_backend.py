"""A broken torchcodec (installed, but its FFmpeg libraries missing) must not print its loader traceback on
every LeRobot command: with the plugin imported, LeRobot's pyav fallback is one line."""

import os
import subprocess
import sys

PROBE = (
    "import lerobot_vpwem\n"
    "from lerobot.utils.import_utils import get_safe_default_video_backend\n"
    "print('backend', get_safe_default_video_backend())\n"
)


def probe_with_fake_torchcodec(tmp_path, init_source: str) -> subprocess.CompletedProcess:
    """LeRobot's decoder choice in a fresh process whose `torchcodec` package runs ``init_source``."""
    fake = tmp_path / "torchcodec"
    fake.mkdir()
    (fake / "__init__.py").write_text(init_source)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_broken_torchcodec_gives_pyav_without_its_traceback(tmp_path):
    result = probe_with_fake_torchcodec(tmp_path, "raise OSError('Could not load libtorchcodec: FAKE LOADER TRACEBACK')\n")
    assert "backend pyav" in result.stdout
    assert "FAKE LOADER TRACEBACK" not in result.stderr and "Traceback" not in result.stderr
    notice = [line for line in result.stderr.splitlines() if "torchcodec" in line]
    assert len(notice) == 1 and "decoded with pyav" in notice[0]


def test_a_working_torchcodec_is_left_alone(tmp_path):
    assert "backend torchcodec" in probe_with_fake_torchcodec(tmp_path, "").stdout
