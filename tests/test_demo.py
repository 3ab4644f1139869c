"""The main demo (examples/memory_demo.py) end to end at a tiny size: collection, lerobot-train and
lerobot-eval through ``lerobot_vpwem.experiment``, and the report files it promises."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_demo_trains_and_evaluates_both_policies_and_writes_its_report(tmp_path):
    command = [sys.executable, str(REPO / "examples" / "memory_demo.py"), "--out", str(tmp_path),
               "--episodes", "4", "--steps", "4", "--batch-size", "4", "--eval-episodes", "2"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600,
                            env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [r["policy"] for r in rows] == ["DP-VPWEM", "DP (memory off)"]
    assert all(0.0 <= r["success"] <= 1.0 and r["train_s"] > 0 for r in rows)
    assert (tmp_path / "success.png").stat().st_size > 0
    assert "| DP-VPWEM |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "train_dp_vpwem.log").is_file() and (tmp_path / "eval_dp_off.log").is_file()
