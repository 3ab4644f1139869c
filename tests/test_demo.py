"""The main demo (benchmarks/demo.py) end to end at its smoke budget: collection, lerobot-train and
lerobot-eval of both policies, and the report files it promises."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_demo_trains_and_evaluates_both_policies_and_writes_its_report(tmp_path):
    command = [sys.executable, str(REPO / "benchmarks" / "demo.py"), "--budget", "smoke", "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert [(r["variant"], r["seed"], r["steps"]) for r in runs] == [("DP-VPWEM", 1000, 4), ("DP (memory off)", 1000, 4)]
    assert all(r["eval_episodes"] == 2 and r["train_s"] > 0 for r in runs)
    assert "--policy.use_episodic_memory=false" in runs[1]["flags"] and "--policy.use_episodic_memory=false" not in runs[0]["flags"]
    report = (tmp_path / "results.md").read_text()
    assert "| cue_recall | DP-VPWEM |" in report and "| cue_recall | DP (memory off) |" in report
    assert (tmp_path / "success.png").stat().st_size > 0
    # Each training ran LeRobot's loop to the end, and each evaluation its episodes.
    for run_dir in (tmp_path / "cue_recall").iterdir():
        assert "End of training" in (run_dir / "train.log").read_text()
        assert json.loads((run_dir / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 2
