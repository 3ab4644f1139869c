"""Benchmarks (``benchmarks/``): the runner's bookkeeping, and each benchmark command end to end at its
``smoke`` budget (real collection, lerobot-train and lerobot-eval; the numbers are meaningless)."""

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import mikasa_skip_reason, robosuite_skip_reason, tiny_config
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import baselines  # noqa: E402
import baselines_cue_recall  # noqa: E402
import checkpoints  # noqa: E402
import compressor_copy  # noqa: E402
import lerobot_cli  # noqa: E402
import long_square  # noqa: E402
import memory_probe  # noqa: E402
import memory_replay  # noqa: E402
import mikasa_memory  # noqa: E402
import mikasa_memory_probe  # noqa: E402
import mikasa_outcomes  # noqa: E402
import runner  # noqa: E402
import seed_sweep  # noqa: E402

from presets import (  # noqa: E402
    BN_ENCODER_GRAD,
    CUE_RECALL_CPU_FLAGS,
    PAPER_MEMORY_FLAGS,
    RECIPE_ENCODER,
    RECIPE_MEMORY_PATH,
)
from lerobot_vpwem.envs.collect import collect_dataset  # noqa: E402
from lerobot_vpwem.envs.configs import MikasaEnv  # noqa: E402
from lerobot_vpwem.envs.cue_recall import CueRecall  # noqa: E402
from lerobot_vpwem.envs.mikasa import parse_task  # noqa: E402
from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy  # noqa: E402


def _run(task: str, variant: str, seed: int, success: float, steps: int = 100) -> dict:
    return {"task": task, "variant": variant, "seed": seed, "steps": steps, "success": success,
            "eval_episodes": 50, "train_s": 10.0}


def test_summary_is_mean_and_sample_std_over_seeds_at_the_requested_steps():
    results = {"runs": [
        _run("stock", "A", 1, 0.9), _run("stock", "A", 2, 0.7), _run("stock", "A", 3, 0.8),
        _run("stock", "B", 1, 0.3), _run("stock", "A", 4, 0.0, steps=5),  # other budget: ignored
        _run("gap30", "A", 1, 0.5),
    ]}
    rows = {(r["task"], r["variant"]): r for r in runner.summarise(results, ["stock"], steps=100, seeds=(1, 2, 3, 4))}
    assert set(rows) == {("stock", "A"), ("stock", "B")}
    assert rows["stock", "A"]["success_mean"] == pytest.approx(0.8)
    assert rows["stock", "A"]["success_std"] == pytest.approx(0.1)
    assert rows["stock", "A"]["seeds"] == [1, 2, 3]
    assert rows["stock", "B"]["success_std"] == 0.0
    assert "| stock | A | 0.80 ± 0.10 | 0.90, 0.70, 0.80 |" in runner.table(list(rows.values()))
    assert "| stock | B | 0.30 (1 seed, no std) |" in runner.table(list(rows.values()))
    only_seed_2 = runner.summarise(results, ["stock"], steps=100, seeds=(2,))
    assert [(r["variant"], r["per_seed"]) for r in only_seed_2] == [("A", [0.7])]


def test_summary_rows_follow_the_requested_tasks_and_the_benchmarks_variants_not_the_finishing_order():
    results = {"runs": [  # as two side-by-side runners finished them
        _run("gap30", "off", 1, 0.2), _run("stock", "other", 1, 0.4), _run("stock", "off", 1, 0.3),
        _run("stock", "VPWEM", 1, 0.9), _run("gap30", "VPWEM", 1, 0.8),
    ]}
    order = {"stock": ["VPWEM", "off"], "gap30": ["VPWEM", "off"]}
    rows = runner.summarise(results, ["stock", "gap30"], steps=100, seeds=(1,), variants=order)
    assert [(r["task"], r["variant"]) for r in rows] == [
        ("stock", "VPWEM"), ("stock", "off"), ("stock", "other"), ("gap30", "VPWEM"), ("gap30", "off"),
    ]


def test_vpwem_family_variants_get_the_base_and_task_flags_their_config_has():
    task = runner.Task("t", "mikasa", {"cue_steps": 5}, ("--policy.max_history_frames=30",))
    assert task.env_flags() == ["--env.type=mikasa", "--env.cue_steps=5"]
    base = ("--policy.dim_model=128", "--policy.denoiser_layers=4")  # the second is the transformer's own field
    dp = runner.Variant("DP-VPWEM", ("--policy.memory_norm=batch",))
    mail = runner.Variant("MaIL", ("--policy.use_episodic_memory=false",), policy_type="mail_vpwem")
    theirs = runner.Variant("LeRobot diffusion", ("--policy.n_action_steps=4",), policy_type="diffusion")
    assert dp.all_flags(base, task) == [*base, *task.policy_flags, "--policy.memory_norm=batch"]
    assert mail.all_flags(base, task) == ["--policy.dim_model=128", *task.policy_flags, "--policy.use_episodic_memory=false"]
    assert theirs.all_flags(base, task) == ["--policy.n_action_steps=4"]
    assert mail.slug == "mail" and theirs.slug == "lerobot_diffusion"
    assert runner.Variant("DP (memory off)").slug == "dp_memory_off"


def _parse_policy_flags(flags, policy_type="vpwem"):
    """The policy config that a benchmark's ``--policy.*`` flags give ``lerobot-train``."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    config_class = PreTrainedConfig.get_choice_class(policy_type)
    return draccus.parse(config_class, args=["--" + f.removeprefix("--policy.") for f in flags])


def test_paper_memory_flags_select_the_paper_and_a_row_s_later_flags_override_them():
    paper = _parse_policy_flags(PAPER_MEMORY_FLAGS)
    row = _parse_policy_flags([*PAPER_MEMORY_FLAGS, *BN_ENCODER_GRAD])
    assert paper.memory_norm == "none" and not paper.trains_encoder_through_memory
    assert not paper.memory_gate and paper.compressor_bptt_pushes == 0 and paper.memory_fusion == "none"
    assert paper.observation_reconstruction_weight == 0
    assert row.memory_norm == "batch" and row.trains_encoder_through_memory


def test_the_recipe_presets_spell_out_dp_vpwem_s_default_memory_recipe():
    """The cost rows name "default recipe" what they pass explicitly on top of the paper's flags."""
    row, default = _parse_policy_flags([*PAPER_MEMORY_FLAGS, *RECIPE_MEMORY_PATH, *RECIPE_ENCODER]), _parse_policy_flags([])
    for name in ("memory_norm", "memory_gate", "memory_gate_first_write", "compressor_bptt_pushes", "memory_fusion"):
        assert getattr(row, name) == getattr(default, name), name
    assert row.trains_encoder_through_memory and default.trains_encoder_through_memory
    assert row.observation_reconstruction_weight == default.memory_recipe.reconstruction_weight > 0


@pytest.mark.parametrize("variant", seed_sweep.HYPOTHESES, ids=lambda variant: variant.slug)
def test_every_seed_sweep_hypothesis_parses_into_a_valid_policy_config_on_each_task(variant):
    """A row whose flags its policy type rejects (an unknown field, a combination the config refuses) would
    fail only after its dataset was collected; this catches it in a fraction of a second."""
    for task in seed_sweep.TASKS.values():
        config = _parse_policy_flags(variant.all_flags(seed_sweep.BENCHMARK.base_flags, task), variant.policy_type)
        assert config.max_history_frames == task.env["episode_length"]  # the task's flags reached it


def test_a_finished_training_is_reused_only_for_the_same_command_with_its_checkpoint(tmp_path, monkeypatch):
    trained = []

    def fake_run_logged(command, log, label=None, cwd=None, append=False, stop_when=None):
        assert not (tmp_path / "train").exists()  # a training starts from an empty output dir
        (tmp_path / "train" / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
        trained.append(command)
        return 12.5 * len(trained)

    monkeypatch.setattr(lerobot_cli, "run_logged", fake_run_logged)

    def train(flags, reuse=True):
        return lerobot_cli.lerobot_train(tmp_path / "data", tmp_path / "train", 10, 4, 1, flags, reuse_finished=reuse)

    checkpoint, seconds = train(["--policy.n_obs_steps=2"])
    assert checkpoint == tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" and seconds == 12.5
    assert train(["--policy.n_obs_steps=2"]) == (checkpoint, 12.5) and len(trained) == 1  # reused, its seconds
    assert train(["--policy.n_obs_steps=3"])[1] == 25.0  # another command trains again...
    assert train(["--policy.n_obs_steps=2"])[1] == 37.5  # ...and replaces the record of the first
    shutil.rmtree(checkpoint)  # e.g. a benchmark without --keep-checkpoints after its evaluation
    assert train(["--policy.n_obs_steps=2"])[1] == 50.0
    assert train(["--policy.n_obs_steps=2"], reuse=False)[1] == 62.5 and len(trained) == 5


def test_a_training_stopped_midway_resumes_from_its_last_checkpoint_and_counts_its_seconds_once(tmp_path, monkeypatch):
    out, calls = tmp_path / "run" / "train", []  # the run's folder does not exist yet

    def checkpoint_at(step: int, mtime: float) -> None:
        state = out / "checkpoints" / f"{step:06d}" / "training_state"
        state.mkdir(parents=True)
        (state / "training_step.json").write_text(json.dumps({"step": step}))
        (state.parent / "pretrained_model").mkdir()
        os.utime(state / "training_step.json", (mtime, mtime))
        last = out / "checkpoints" / "last"
        last.unlink(missing_ok=True)
        last.symlink_to(state.parent.name)

    def stopped(command, log, label=None, cwd=None, append=False, stop_when=None):  # saved step 4, then the session ended
        calls.append((command, append))
        started = json.loads(out.with_suffix(".started.json").read_text())
        checkpoint_at(4, started["segment_start"] + 30.0)
        raise KeyboardInterrupt

    def finishes(command, log, label=None, cwd=None, append=False, stop_when=None):
        calls.append((command, append))
        checkpoint_at(10, time.time())
        return 20.0

    def train(fake):
        monkeypatch.setattr(lerobot_cli, "run_logged", fake)
        return lerobot_cli.lerobot_train(tmp_path / "data", out, 10, 4, 1, ["--policy.n_obs_steps=2"], reuse_finished=True, save_freq=4)

    with pytest.raises(KeyboardInterrupt):
        train(stopped)
    assert "--save_freq=4" in calls[0][0] and not calls[0][1]
    checkpoint, seconds = train(finishes)
    resume, append = calls[1]
    assert resume[1:] == [f"--config_path={out / 'checkpoints/last/pretrained_model/train_config.json'}", "--resume=true"]
    assert append  # the log keeps the first segment's output
    assert seconds == pytest.approx(50.0)  # 30 s up to the step-4 checkpoint + the 20 s that finished it
    assert json.loads(out.with_suffix(".done.json").read_text())["resumes"] == 1
    assert not out.with_suffix(".started.json").exists()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000010", "last"]  # resume points dropped
    assert train(finishes) == (checkpoint, seconds) and len(calls) == 2  # finished: reused, not resumed
    (out.with_suffix(".done.json")).unlink()
    out.with_suffix(".started.json").write_text(json.dumps({"command": ["another"], "seconds": 5.0, "resumes": 0, "segment_start": 0.0}))
    assert train(finishes)[1] == 20.0 and "--resume=true" not in calls[2][0]  # another command starts over


def test_run_logged_terminates_a_command_once_stop_when_says_so_and_counts_it_a_success(tmp_path):
    marker = tmp_path / "enough"
    # Prints a counter every 0.1 s and writes the marker at 3; it would run for a minute.
    script = (
        "import sys, time, pathlib\n"
        "for i in range(600):\n"
        "    print(f'| {i}/600 [', flush=True)\n"
        f"    if i == 3: pathlib.Path({str(marker)!r}).write_text('x')\n"
        "    time.sleep(0.1)\n"
    )
    seconds = lerobot_cli.run_logged([sys.executable, "-c", script], tmp_path / "log", stop_when=marker.exists)
    assert seconds < 30 and "| 3/600 [" in (tmp_path / "log").read_text()
    with pytest.raises(SystemExit, match="command failed"):  # a command that fails by itself still fails
        lerobot_cli.run_logged([sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "log2", stop_when=lambda: False)


def test_a_training_stopped_at_an_early_checkpoint_returns_it_and_resumes_from_it_later(tmp_path, monkeypatch):
    out, calls = tmp_path / "run" / "train", []

    def checkpoint_at(step: int) -> None:
        state = out / "checkpoints" / f"{step:06d}" / "training_state"
        state.mkdir(parents=True)
        (state / "training_step.json").write_text(json.dumps({"step": step}))
        (state.parent / "pretrained_model").mkdir()
        last = out / "checkpoints" / "last"
        last.unlink(missing_ok=True)
        last.symlink_to(state.parent.name)

    def trains_until_stopped(command, log, label=None, cwd=None, append=False, stop_when=None):
        calls.append(command)
        for step in (4, 8):
            if stop_when is not None and stop_when():
                return 10.0
            checkpoint_at(step)
        raise AssertionError("not stopped at step 4")

    def finishes(command, log, label=None, cwd=None, append=False, stop_when=None):
        calls.append(command)
        assert stop_when is None
        for step in (8, 12):
            checkpoint_at(step)
        return 20.0

    def train(fake, stop_at=None):
        monkeypatch.setattr(lerobot_cli, "run_logged", fake)
        return lerobot_cli.lerobot_train(
            tmp_path / "data", out, 12, 4, 1, [], reuse_finished=True, save_freq=4, stop_at=stop_at
        )

    with pytest.raises(ValueError, match="multiple of save_freq"):
        train(trains_until_stopped, stop_at=6)
    checkpoint, seconds = train(trains_until_stopped, stop_at=4)
    assert checkpoint == out / "checkpoints" / "000004" / "pretrained_model" and seconds == 10.0
    assert out.with_suffix(".started.json").exists() and not out.with_suffix(".done.json").exists()
    assert train(trains_until_stopped, stop_at=4)[0] == checkpoint and len(calls) == 1  # there already: no training
    final, _ = train(finishes)  # the full run resumes from the early checkpoint
    assert "--resume=true" in calls[1] and final == out / "checkpoints" / "last" / "pretrained_model"
    with pytest.raises(SystemExit, match="screen it in another output directory"):  # pruned once finished
        train(trains_until_stopped, stop_at=4)


def test_mikasa_screen_reads_the_probe_at_the_frames_where_every_episode_shows_the_cubes():
    assert mikasa_memory.choice_frames(mikasa_memory.TASKS["rc9"]) == (10, 14, 20, 24)  # 25-step episodes
    assert mikasa_memory.choice_frames(mikasa_memory.TASKS["gap30"]) == (35, 39, 45, 54)  # 55 steps, cubes at 35
    with pytest.raises(SystemExit, match="no memory-probe screen"):
        mikasa_memory.choice_frames(mikasa_memory.TASKS["long"])
    read = {"what": "the memory-queried read", "head": 0, "argmax": 0.5, "peak": 0.5, "picks": {}}
    rows = [
        {"frame": 2, "what": "memory", "accuracy": 0.1},  # the cue phase: not a choice frame
        {"frame": 10, "what": "memory", "accuracy": 1.0},
        {"frame": 14, "what": "memory", "accuracy": 0.8},
        {"frame": 10, **read, "weight": 0.6, "unread_colours": [4]},
        {"frame": 14, **read, "weight": 0.4, "unread_colours": [0, 4]},
        {"frame": 10, "what": "the encoder's read (no memory)", "weight": 0.1, "unread_colours": [1]},
    ]
    assert mikasa_memory.screen_summary(rows, (10, 14)) == {
        "memory accuracy (worst frame)": 0.8,
        "memory-queried read on the cued cube": pytest.approx(0.5),
        "unread colours": [0, 4],
    }
    without_query = mikasa_memory.screen_summary(rows[:3], (10, 14))
    assert without_query["memory-queried read on the cued cube"] is None and without_query["unread colours"] is None


def test_a_resumed_run_trained_on_other_demos_is_reported_not_retrained(tmp_path, capsys):
    task, budget = long_square.TASKS["lhsq"], long_square.BUDGETS["quick"]
    root = runner._dataset_root(task, budget, tmp_path)
    assert budget.successful_demos_only and root.name == "lhsq_50_successes"
    assert runner._dataset_root(task, replace(budget, successful_demos_only=False), tmp_path).name == "lhsq_50"
    runner._warn_if_dataset_changed({"dataset": str(root)}, root, "DP seed 1", tmp_path)
    assert capsys.readouterr().out == ""
    for other in ("lhsq_50", "lhsq_200_successes"):  # every demo (failures included); another demo count
        runner._warn_if_dataset_changed({"dataset": f"/elsewhere/data/{other}"}, root, "DP seed 1", tmp_path)
        assert f"trained on {other}, not lhsq_50_successes" in capsys.readouterr().out


def test_a_successes_only_budget_collects_its_demos_with_successes_only(tmp_path, monkeypatch):
    calls = []

    def fake_collect(env_type, root, episodes, **kwargs):
        calls.append(kwargs)
        root.mkdir(parents=True)
        return root, 0.9

    monkeypatch.setattr(runner, "collect_dataset", fake_collect)
    results = {"datasets": {}}
    root = runner._dataset(long_square.TASKS["lhsq"], long_square.BUDGETS["quick"], tmp_path, results)
    assert root.name == "lhsq_50_successes" and calls[0]["successes_only"] is True
    assert results["datasets"][str(root)] == {
        "task": "lhsq", "episodes": 50, "expert_success": 0.9, "successes_only": True
    }


def test_a_recorded_dataset_is_found_from_any_spelling_of_out_and_collected_again_when_incomplete(
    tmp_path, monkeypatch, capsys
):
    collected = []

    def fake_collect(env_type, root, episodes, **kwargs):
        collected.append(root)
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes}))
        return root, 1.0

    monkeypatch.setattr(runner, "collect_dataset", fake_collect)
    monkeypatch.setattr(runner, "check_dataset_matches_env", lambda root, task: None)
    task, budget = mikasa_memory.TASKS["gap30"], mikasa_memory.BUDGETS["smoke"]
    (tmp_path / "bench").mkdir()
    results = {"datasets": {}}
    root = runner._dataset(task, budget, tmp_path / "bench", results)
    monkeypatch.chdir(tmp_path / "bench")
    assert runner._dataset(task, budget, Path("../bench"), results) == root and len(collected) == 1  # not deleted
    (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": budget.episodes - 1}))  # cut short
    assert runner._dataset(task, budget, Path("."), results) == root and len(collected) == 2
    assert f"holds {budget.episodes - 1} of its {budget.episodes} episodes" in capsys.readouterr().out


def test_runners_sharing_an_out_keep_each_others_runs_and_no_seed_twice(tmp_path, capsys):
    import fcntl

    first, second = runner.ResultsFile(tmp_path), runner.ResultsFile(tmp_path)  # two runners, one --out
    run = {"task": "t", "variant": "DP", "steps": 10}
    first.add_run({**run, "seed": 1, "success": 0.5})
    second.add_run({**run, "seed": 2, "success": 0.7})  # made to what is on disk: seed 1 stays
    with first.update() as results:
        results["datasets"]["data/t_60"] = {"task": "t"}
    second.add_run({**run, "seed": 1, "success": 0.9})  # the same run finished by both: the first one stays
    assert "already holds ('t', 'DP', 1, 10)" in capsys.readouterr().out
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert [(r["seed"], r["success"]) for r in on_disk["runs"]] == [(1, 0.5), (2, 0.7)]
    assert on_disk["datasets"] == {"data/t_60": {"task": "t"}}
    assert second.find_run(("t", "DP", 2, 10))["success"] == 0.7 and first.find_run(("t", "DP", 3, 10)) is None
    with first.update(), open(tmp_path / ".results.lock") as other:  # the lock is held while a change is made
        with pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with pytest.raises(KeyboardInterrupt), first.update() as results:  # interrupted mid-change: nothing written
        results["runs"].clear()
        raise KeyboardInterrupt
    assert len(json.loads((tmp_path / "results.json").read_text())["runs"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".results.lock", "results.json"]  # no partial file left


def test_a_resumed_run_with_other_flags_is_reported_not_retrained(tmp_path, capsys):
    recorded = {"flags": ["--policy.dim_model=64", "--policy.frozen_encoder_path=/stage1"]}
    runner._warn_if_flags_changed(recorded, ["--policy.dim_model=64"], "DP-VPWEM seed 1", tmp_path)
    assert capsys.readouterr().out == ""  # the stage-1 path a two-stage run appended is not a change
    runner._warn_if_flags_changed(recorded, ["--policy.dim_model=64", *PAPER_MEMORY_FLAGS], "DP-VPWEM seed 1", tmp_path)
    out = capsys.readouterr().out
    assert "DP-VPWEM seed 1 trained with other flags" in out and "--policy.memory_norm=none" in out


def test_cue_recall_baselines_task_puts_the_cue_out_of_every_window():
    """No working-memory window of the table (L <= 32) reaches back from the go step to the cue."""
    cue_recall = baselines_cue_recall.TASK
    longest_window = max(int(f.split("=")[1]) for v in baselines.ROWS for f in v.flags if f.startswith("--policy.n_obs_steps="))
    assert longest_window == 32 and cue_recall.env["go_step"] - longest_window >= cue_recall.env["cue_steps"]


def test_gap30_baselines_reuse_the_mikasa_benchmarks_runs():
    """On gap30 the baselines table extends the MIKASA benchmark: a row both define (DP at L = 2 is the memory-off
    row, the headline recipe, the paper's DP-VPWEM) is the same run, found by name in the shared ``--out``, so it
    must build the same flags with the same trainer, or the table would report a run trained another way."""
    task = baselines.TASKS["gap30"]
    assert task is mikasa_memory.TASKS["gap30"]
    mikasa_rows = {v.name: v for v in mikasa_memory.VARIANTS["gap30"]}
    shared = [v for v in baselines.VARIANTS["gap30"] if v.name in mikasa_rows]
    assert {v.name for v in shared} >= {
        "DP (memory off)", "DP-VPWEM", mikasa_memory.VPWEM_ENCODER_GRAD_GATE_RECON.name,
        mikasa_memory.VPWEM_RECIPE_MEMORY_IN_QUERY.name,
    }
    for row in shared:
        mikasa_row = mikasa_rows[row.name]
        assert row.policy_type == mikasa_row.policy_type
        assert row.all_flags(baselines.BASE_FLAGS, task) == mikasa_row.all_flags(mikasa_memory.BASE_FLAGS, task)
    assert "DP (L=2)" not in {v.name for v in baselines.VARIANTS["gap30"]}  # it is the memory-off row there
    for field in ("default_out", "trainer"):
        assert getattr(baselines.BENCHMARK, field) == getattr(mikasa_memory.BENCHMARK, field)


def _benchmark(script: str, out: Path, *args: str) -> dict:
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / script), "--budget", "smoke", "--out", str(out), *args],
        capture_output=True, text=True, timeout=900,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    for name in ("results.md", "summary.json", "success.png", "results.json"):
        assert (out / name).is_file(), name
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.skipif(mikasa_skip_reason() is not None, reason=str(mikasa_skip_reason()))
def test_mikasa_benchmark_runs_end_to_end_and_resumes(tmp_path):
    variants = ("--tasks", "stock", "--variants", "DP-VPWEM,DP (memory off)")
    summary = _benchmark("mikasa_memory.py", tmp_path, *variants)
    assert [(r["task"], r["variant"]) for r in summary["rows"]] == [("stock", "DP-VPWEM"), ("stock", "DP (memory off)")]
    assert all(r["eval_episodes"] == 2 and 0.0 <= r["success_mean"] <= 1.0 for r in summary["rows"])
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert runs[0]["flags"][: len(mikasa_memory.BASE_FLAGS)] == list(mikasa_memory.BASE_FLAGS)
    assert runs[0]["trainer"] == "lerobot-vpwem-train" and "--policy.n_action_steps=1" in runs[0]["flags"]
    assert not (tmp_path / "stock" / "dp_vpwem_seed1_steps4" / "train" / "checkpoints").exists()  # logs only
    # A rerun finds every run done: nothing is retrained.
    _benchmark("mikasa_memory.py", tmp_path, *variants)
    assert json.loads((tmp_path / "results.json").read_text())["runs"] == runs


@pytest.mark.slow
@pytest.mark.skipif(mikasa_skip_reason() is not None, reason=str(mikasa_skip_reason()))
def test_mikasa_screen_stops_a_run_at_its_early_checkpoint_probes_it_and_the_full_run_resumes_from_it(tmp_path):
    row = mikasa_memory.VPWEM_RECIPE_MEMORY_IN_QUERY.name  # the entity read queried by the memory: every column
    command = [sys.executable, str(REPO / "benchmarks" / "mikasa_memory.py"), "--budget", "smoke", "--out", str(tmp_path),
               "--tasks", "stock", "--variants", row, "--save-freq", "2", "--episodes", "12"]  # 2+ demos per colour
    screened = subprocess.run([*command, "--stop-at", "2"], capture_output=True, text=True, timeout=900)
    assert screened.returncode == 0, screened.stdout[-3000:] + screened.stderr[-5000:]
    (record,) = json.loads((tmp_path / "screen_step2.json").read_text())
    assert (record["variant"], record["seed"], record["stop_at"], record["steps"]) == (row, 1, 2, 4)
    assert 0.0 <= record["memory accuracy (worst frame)"] <= 1.0
    assert 0.0 <= record["memory-queried read on the cued cube"] <= 1.0 and isinstance(record["unread colours"], list)
    assert row in (tmp_path / "screen_step2.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text())["runs"] == []  # a screen is not a result
    full = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert full.returncode == 0, full.stdout[-3000:] + full.stderr[-5000:]
    assert "resuming the stopped training" in full.stdout
    (run,) = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert run["variant"] == row and run["steps"] == 4


@pytest.mark.slow
@pytest.mark.skipif(mikasa_skip_reason() is not None, reason=str(mikasa_skip_reason()))
def test_baselines_benchmark_trains_lerobot_diffusion_and_long_context_dp_on_the_same_data(tmp_path):
    # MaIL's CLI path is covered by test_mail_vpwem.py; its CPU eval (mambapy) is too slow for this smoke run.
    summary = _benchmark("baselines.py", tmp_path, "--tasks", "gap30", "--variants", "LeRobot diffusion,DP (L=8)")
    assert {r["variant"] for r in summary["rows"]} == {"LeRobot diffusion", "DP (L=8)"}
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert {r["policy_type"] for r in runs} == {"diffusion", "vpwem"}
    assert len({r["dataset"] for r in runs}) == 1


@pytest.mark.slow
@pytest.mark.skipif(robosuite_skip_reason() is not None, reason=str(robosuite_skip_reason()))
def test_long_square_benchmark_runs_end_to_end_on_short_episodes(tmp_path):
    assert [v.name for v in long_square.VARIANTS["lhsq"]] == ["DP-VPWEM", "DP (memory off)", "DP-PTP (L=8)"]
    summary = _benchmark("long_square.py", tmp_path, "--variants", "DP-PTP (L=8)")
    # The default task: absolute end-effector poses, through lerobot-train and lerobot-eval.
    assert [(r["task"], r["variant"]) for r in summary["rows"]] == [("lhsq_absolute", "DP-PTP (L=8)")]
    (run,) = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert run["trainer"] == "lerobot-vpwem-train" and "--policy.ptp_num_samples=4" in run["flags"]
    assert "--policy.n_action_steps=8" in run["flags"] and "--policy.n_action_steps=1" not in run["flags"]
    (dataset,) = json.loads((tmp_path / "results.json").read_text())["datasets"].values()
    assert dataset["episodes"] == 2 and dataset["expert_success"] == 0.0  # 30-step smoke episodes: too short


@pytest.mark.slow
def test_cue_recall_baselines_benchmark_runs_end_to_end(tmp_path):
    # One row keeps it short; MaIL's CLI path is covered by test_mail_vpwem.py, PTP selection by test_policy.py.
    summary = _benchmark("baselines_cue_recall.py", tmp_path, "--variants", "DP-PTP (L=8)", "--keep-checkpoints")
    assert [(r["task"], r["variant"]) for r in summary["rows"]] == [("cue_recall_delay38", "DP-PTP (L=8)")]
    (run,) = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert run["flags"][: len(CUE_RECALL_CPU_FLAGS)] == list(CUE_RECALL_CPU_FLAGS)
    assert "--policy.ptp_num_samples=4" in run["flags"]
    run_dir = tmp_path / "cue_recall_delay38" / "dp_ptp_l_8_seed1_steps4"
    assert (run_dir / "eval.log").is_file()
    assert (run_dir / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_gap30_s_upper_bound_shows_the_cue_and_stays_off_the_delay_plot(tmp_path):
    gap30, upper = mikasa_memory.TASKS["gap30"], mikasa_memory.TASKS["gap30_cue_visible"]
    assert upper.env == {**gap30.env, "cue_visible": True} and upper.policy_flags == gap30.policy_flags
    run = {"variant": "DP (memory off)", "success_mean": 0.5, "success_std": 0.0}
    mikasa_memory.delay_plot([{**run, "task": "gap30"}, {**run, "task": "gap30_cue_visible"}], tmp_path / "delay.png")
    assert (tmp_path / "delay.png").is_file()  # a delay read from "gap30_cue_visible" would raise


def test_every_mikasa_task_plots_one_over_its_number_of_cubes_as_chance():
    chances = mikasa_memory.BENCHMARK.chances()
    for name, task in mikasa_memory.TASKS.items():
        n_colours, _ = parse_task(task.env.get("task", MikasaEnv().task))
        assert chances[name] == pytest.approx(1 / n_colours), name
    assert chances["rc9"] == pytest.approx(1 / 9) and chances["stock"] == pytest.approx(1 / 3)


def test_every_mikasa_state_task_declares_its_cube_records_and_the_entity_row_hands_them_to_the_policy():
    from lerobot_vpwem.envs.mikasa import env_state_names

    variant = mikasa_memory.MEMORY_OFF_ENTITIES
    for name, task in mikasa_memory.TASKS.items():
        if task.env.get("obs_type", "agent_pos") != "agent_pos":  # rgb: no environment state, no entity row
            assert task.state_entities is None and variant not in mikasa_memory.VARIANTS[name]
            with pytest.raises(ValueError, match="declares none"):
                variant.all_flags(mikasa_memory.BASE_FLAGS, task)
            continue
        n_colours, _ = parse_task(task.env.get("task", MikasaEnv().task))
        objects, size = task.state_entities
        names = env_state_names(n_colours, task.env.get("cue_visible", False), task.env.get("cube_frame", "world"))
        assert objects == n_colours and names[objects * size - 1] == f"cube{n_colours - 1}_visible", name
        assert variant in mikasa_memory.VARIANTS[name]
        config = _parse_policy_flags(variant.all_flags(mikasa_memory.BASE_FLAGS, task))
        assert (config.state_entities, config.state_entity_size) == task.state_entities
        assert not config.use_episodic_memory


def test_the_one_frame_rows_train_on_one_frame_and_one_action_without_weight_decay_on_top_of_their_base_rows():
    task = mikasa_memory.TASKS["rc9"]
    rows = {
        mikasa_memory.MEMORY_OFF_ONE_FRAME: mikasa_memory.MEMORY_OFF,
        mikasa_memory.MEMORY_OFF_ENTITIES_ONE_FRAME: mikasa_memory.MEMORY_OFF_ENTITIES,
        mikasa_memory.VPWEM_RECIPE_ENTITIES_ONE_FRAME: mikasa_memory.VPWEM_ENCODER_GRAD_GATE_RECON,
        mikasa_memory.VPWEM_RECIPE_ONE_FRAME: mikasa_memory.VPWEM_ENCODER_GRAD_GATE_RECON,
    }
    for row, base in rows.items():
        assert row in mikasa_memory.VARIANTS["rc9"] and row.name.startswith(base.name)
        config, base_config = (_parse_policy_flags(v.all_flags(mikasa_memory.BASE_FLAGS, task)) for v in (row, base))
        assert (config.n_obs_steps, config.chunk_size, config.optimizer_weight_decay) == (1, 1, 0)
        assert (base_config.n_obs_steps, base_config.chunk_size, base_config.optimizer_weight_decay) == (2, 8, 1e-2)
        for field in ("use_episodic_memory", "memory_gate", "memory_recall_weight", "compressor_bptt_pushes"):
            assert getattr(config, field) == getattr(base_config, field), (row.name, field)
    recipe = mikasa_memory.VPWEM_RECIPE_ENTITIES_ONE_FRAME
    entities = _parse_policy_flags(recipe.all_flags(mikasa_memory.BASE_FLAGS, task))
    assert (entities.state_entities, entities.state_entity_slots) == (9, "keys")
    assert entities.state_entity_memory_query == "none"
    for row, mode in ((mikasa_memory.VPWEM_RECIPE_MEMORY_QUERY, "second_read"),
                      (mikasa_memory.VPWEM_RECIPE_MEMORY_IN_QUERY, "encoder")):
        config = _parse_policy_flags(row.all_flags(mikasa_memory.BASE_FLAGS, task))
        assert row in mikasa_memory.VARIANTS["rc9"] and (config.state_entity_memory_query, config.n_obs_steps) == (mode, 1)
    one_head = mikasa_memory.VPWEM_RECIPE_MEMORY_IN_QUERY_ONE_HEAD
    config = _parse_policy_flags(one_head.all_flags(mikasa_memory.BASE_FLAGS, task))
    assert one_head in mikasa_memory.VARIANTS["rc9"] and one_head.name.startswith(mikasa_memory.VPWEM_RECIPE_MEMORY_IN_QUERY.name)
    assert (config.state_entity_heads, config.state_entity_memory_query, config.n_obs_steps) == (1, "encoder", 1)


def test_the_success_plot_lays_out_the_memory_fix_rows_long_names(tmp_path):
    """The headline row's 130-character name once made matplotlib give up laying out the panels (a warning)."""
    rows = [
        {"task": task, "variant": variant.name, "success_mean": 0.5, "success_std": 0.1}
        for task in ("rc5", "rc9", "rc9_cue_visible")
        for variant in (mikasa_memory.VPWEM_ENCODER_GRAD_GATE_RECON, mikasa_memory.MEMORY_OFF)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        runner.bar_plot(rows, tmp_path / "success.png", "t", chance=mikasa_memory.BENCHMARK.chances())
    assert (tmp_path / "success.png").stat().st_size > 0


def test_an_unknown_variant_name_is_refused_before_any_work(tmp_path):
    args = runner.argparse.Namespace(
        budget_spec=mikasa_memory.BUDGETS["smoke"], out=tmp_path, tasks="stock", variants="DP-VPWEM,DP (memroy off)",
        report_only=False,
    )
    with pytest.raises(SystemExit, match=r"unknown variant\(s\) \['DP \(memroy off\)'\]"):
        runner.run(args, mikasa_memory.TASKS, mikasa_memory.VARIANTS, mikasa_memory.BASE_FLAGS, "t")
    assert not (tmp_path / "data").exists()


def test_report_only_reports_the_recorded_runs_and_trains_nothing(tmp_path, monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise AssertionError("--report-only collected or trained")

    monkeypatch.setattr(runner, "collect_dataset", refuse)
    monkeypatch.setattr(runner, "lerobot_train", refuse)
    argv = ["mikasa_memory.py", "--budget", "smoke", "--tasks", "stock", "--out", str(tmp_path / "bench"),
            "--variants", "DP-VPWEM,DP (memory off)", "--seeds", "1,2", "--report-only"]
    monkeypatch.setattr(runner.sys, "argv", argv)
    with pytest.raises(SystemExit, match="results.json does not exist"):  # e.g. a mistyped --out
        runner.main(mikasa_memory.BENCHMARK)
    assert not (tmp_path / "bench").exists()

    budget = mikasa_memory.BUDGETS["smoke"]
    dataset = str(runner._dataset_root(mikasa_memory.TASKS["stock"], budget, tmp_path / "bench"))
    for seed, success in ((1, 0.5), (2, 0.7)):  # recorded by a runner that has not written its setup yet
        runner.ResultsFile(tmp_path / "bench").add_run(
            {"task": "stock", "variant": "DP (memory off)", "seed": seed, "steps": budget.steps, "success": success,
             "successes": [success > 0.6], "dataset": dataset, "eval_episodes": 2, "train_s": 1.0, "eval_s": 1.0,
             "max_reward_mean": success}
        )
    on_disk = (tmp_path / "bench" / "results.json").read_text()
    _, summary = runner.main(mikasa_memory.BENCHMARK)
    assert (tmp_path / "bench" / "results.json").read_text() == on_disk  # nothing recorded changed
    assert [(row["variant"], row["per_seed"]) for row in summary] == [("DP (memory off)", [0.5, 0.7])]
    printed = capsys.readouterr().out
    assert f"stock DP-VPWEM seed 1 at {budget.steps} steps is not recorded" in printed
    assert "training seeds [1, 2]" in printed and "--report-only" not in (tmp_path / "bench" / "results.md").read_text()
    quoted = (tmp_path / "bench" / "results.md").read_text().split("`")[1]  # the command the report quotes
    assert shlex.split(quoted) == ["python", *argv[:-1]]  # it pastes back as it ran: "DP (memory off)" is one word
    assert not (tmp_path / "bench" / "data").exists()


def test_a_variant_name_that_variants_could_not_select_is_refused():
    with pytest.raises(ValueError, match="has a comma"):
        runner.Variant("DP-VPWEM recall, no dropout")


def test_a_cached_dataset_with_other_observation_shapes_than_the_env_is_refused(tmp_path):
    """E.g. an env that gained observation features since its dataset was collected into the same --out."""
    task = baselines_cue_recall.TASK
    features = {
        key: {"shape": list(feature.shape)}
        for key, feature in runner.env_to_policy_features(runner.make_env_config(task.env_type, **task.env)).items()
    }
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"features": features}))
    runner.check_dataset_matches_env(tmp_path, task)  # what the env gives now: reused
    features["observation.state"]["shape"][0] -= 1
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"features": features}))
    with pytest.raises(SystemExit, match=r"observation.state.*Pass a fresh --out"):
        runner.check_dataset_matches_env(tmp_path, task)


def test_memory_probe_separation_is_leave_one_out_nearest_centroid_and_relative_shift():
    labels = torch.tensor([0, 0, 1, 1, 2, 2])
    centres = torch.tensor([[0.0, 10.0], [10.0, 0.0], [0.0, -10.0]])
    accuracy, shift = memory_probe.separation(centres[labels] + 0.1 * torch.randn(6, 2), labels)
    assert accuracy == 1.0 and shift > 1.0
    # A memory the cue does not move: no shift, and the tied centroids give chance accuracy.
    assert memory_probe.separation(torch.ones(6, 3), labels) == (pytest.approx(1 / 3), 0.0)
    with pytest.raises(ValueError, match="at least 2 episodes"):
        memory_probe.separation(centres[labels][:5], labels[:5])


def _save_cue_recall_policy(path: Path, **overrides) -> None:
    """An untrained VPWEM for CueRecall (5-D state, 1-D action) with its processors, as lerobot-train saves it."""
    config = tiny_config(output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))}, **overrides)
    stats = {
        "observation.state": {"min": -torch.ones(5), "max": torch.ones(5)},
        "action": {"min": -torch.ones(1), "max": torch.ones(1)},
    }
    torch.manual_seed(0)
    for part in (VpwemPolicy(config), *make_pre_post_processors(config, dataset_stats=stats)):
        part.save_pretrained(path)


def test_compressor_copy_puts_the_cue_in_the_first_frames_and_the_loss_past_the_go_push():
    variant = compressor_copy.Variant(pushes=6, go=4)
    task = compressor_copy.CopyTask(variant, torch.Generator().manual_seed(0))
    frames, timesteps, valid, cue, in_loss = task.batch(64, torch.Generator().manual_seed(1))
    lengths = valid.sum(1)
    assert torch.equal(in_loss, lengths >= 4) and not bool((valid[:, :-1] & ~valid[:, 1:]).any())  # right-aligned
    first = frames[torch.arange(64), 6 - lengths]  # each row's frame 0
    distance = (first[:, None] - (task.trajectory[0] + task.cues)[None]).norm(dim=-1)  # (64, cues)
    assert torch.equal(distance.argmin(1), cue)  # frame 0 carries the row's cue (jitter is far smaller)
    assert timesteps[valid].max() == 5 * compressor_copy.FRAME_STRIDE
    result = compressor_copy.run(compressor_copy.VARIANTS["22 pushes + gate (full first write) + BPTT 20"], seed=0, steps=2)
    assert set(result["after"]) == {"cue_accuracy", "cue_shift"} and result["steps"] == 2
    assert not [name for name in compressor_copy.VARIANTS if "," in name]  # --variants splits on commas


def test_the_probe_says_where_each_cue_s_episodes_ended_and_how_the_cues_lie_in_the_embedding():
    targets = np.array([[-0.75], [0.0], [0.75]])
    labels = np.array([0, 0, 0, 0, 1, 1, 2, 2])
    finals = np.array([[-0.7], [0.7], [0.74], [-0.2], [0.1], [0.0], [0.75], [0.3]])  # cue 0 sent to 0, 2, 2, 1
    assert memory_probe.ended_nearest(finals, targets, labels) == [[0.25, 0.25, 0.5], [0.0, 1.0, 0.0], [0.0, 0.5, 0.5]]
    # Cue 0 embedded half-way between cues 1 and 2: its distances to them add up to theirs (collinear).
    centres = torch.tensor([[1.0, 0.0], [0.0, 0.0], [2.0, 0.0]])
    distances = memory_probe.centroid_distances(centres[torch.tensor(labels)] + 0.0, torch.tensor(labels))
    assert distances == [[0.0, 1.0, 1.0], [1.0, 0.0, 2.0], [1.0, 2.0, 0.0]]


def test_memory_probe_runs_on_a_saved_checkpoint(tmp_path):
    # CueRecall's benchmarks train dense + first: frame 0, the only cue frame here, is in every memory after step 2
    _save_cue_recall_policy(tmp_path / "model", history_sampling="dense", memory_frame_choice="first")
    args = ["--policy-path", str(tmp_path / "model"), "--cue-steps", "1", "--go-step", "8", "--episode-length", "10",
            "--episodes-per-target", "2", "--every", "3", "--hold-still", "--out", str(tmp_path / "probe")]
    assert memory_probe.main(args) == 0
    result = json.loads((tmp_path / "probe" / "probe.json").read_text())
    # L = 2, one push per 3 frames: frame 0 is pushed at step 2.
    assert [(r["step"], r["frames_pushed"]) for r in result["rows"]] == [(0, 0), (3, 1), (6, 2), (7, 2), (9, 3)]
    assert result["rows"][0]["cue_shift"] == 0.0  # nothing pushed yet: the memory is the same learned constant
    assert result["rows"][1]["cue_shift"] > 0.0  # the pushed cue frame moves even an untrained memory
    assert len(result["success_per_target"]) == 3 and result["setup"]["hold_still"] is True
    assert result["moved_before_go"] is None and len(result["success"]) == 6  # the expert held the pointer
    report = (tmp_path / "probe" / "probe.md").read_text()
    assert "| 9 | 3 |" in report and "pointer left 0" not in report
    assert [sum(row) for row in result["ended_nearest"]] == pytest.approx([1.0] * 3)  # each cue's episodes, once
    for key in ("cue_frame_distances", "memory_distances_before_go"):
        matrix = np.array(result[key])
        assert matrix.shape == (3, 3) and np.allclose(matrix, matrix.T) and not matrix.diagonal().any()
    assert np.array(result["cue_frame_distances"])[~np.eye(3, dtype=bool)].min() > 0  # the cue frames differ
    assert "ended nearest target" in report and "cue-frame embeddings" in report
    # The untrained policy's own actions (noise through the denoiser) leave 0 within the 8 delay steps.
    assert memory_probe.main([arg for arg in args if arg != "--hold-still"]) == 0
    result = json.loads((tmp_path / "probe" / "probe.json").read_text())
    assert result["moved_before_go"] == [True] * 6
    assert "pointer left 0 before the go step in 1.00 of the episodes (success there" in (
        tmp_path / "probe" / "probe.md").read_text()


def test_early_moves_counts_the_episodes_that_left_0_before_the_go_step_and_their_success():
    result = {"moved_before_go": [True, True, False, False, True], "success": [True, False, True, True, False]}
    assert memory_probe.early_moves(result) == {"moved_before_go": 0.6, "success_when_moved": 0.333}
    result = {"moved_before_go": [False, False], "success": [True, False]}
    assert memory_probe.early_moves(result) == {"moved_before_go": 0.0, "success_when_moved": None}


def test_memory_probe_refuses_a_policy_without_episodic_memory(tmp_path):
    _save_cue_recall_policy(tmp_path / "model", use_episodic_memory=False)
    with pytest.raises(SystemExit, match="without episodic memory"):
        memory_probe.load_memory_policy(tmp_path / "model")


def _mikasa_shaped_dataset(
    root: Path, cue_frames: int = 1, length: int = 10, cue_visible: bool = False, cube_frame: str = "world"
) -> None:
    """Six episodes, two per cued colour: the cued cube alone visible at the centre for ``cue_frames``, then
    all three at random places (MIKASA's state layout: per cube x, y, z, visible; with ``cue_visible`` the cued
    colour one-hot after them, as in the Markovian upper bound)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_vpwem.envs.mikasa import env_state_names

    names = env_state_names(3, cue_visible, cube_frame)
    features = {
        "observation.state": {"dtype": "float32", "shape": (5,), "names": ["s0", "s1", "s2", "tcp_x", "tcp_y"]},
        "observation.environment_state": {"dtype": "float32", "shape": (len(names),), "names": names},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a0", "a1"]},
    }
    dataset = LeRobotDataset.create("local/mikasa_shaped", 10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode in range(6):
        cued = episode % 3
        for t in range(length):
            cubes = np.zeros((3, 4), np.float32)
            if t < cue_frames:  # the cued cube alone, at the centre
                cubes[cued] = (0.0, 0.0, 0.5, 1.0)
            else:
                cubes[:, :3], cubes[:, 3] = rng.uniform(-1, 1, (3, 3)), 1.0
            cue = np.eye(3, dtype=np.float32)[cued] if cue_visible else np.zeros(0, np.float32)
            dataset.add_frame({
                "observation.state": 0.01 * rng.normal(size=5).astype(np.float32),
                "observation.environment_state": np.concatenate([cubes.reshape(-1), cue]),
                "action": rng.normal(size=2).astype(np.float32),
                "task": "remember the colour",
            })
        dataset.save_episode()
    dataset.finalize()


def _save_mikasa_shaped_policy(path: Path, dataset_root: Path, **overrides) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/mikasa_shaped", root=dataset_root)
    env_dim = meta.features["observation.environment_state"]["shape"][0]
    config = tiny_config(**overrides)
    config.input_features["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (env_dim,))
    stats = {key: {"min": -torch.ones(n), "max": torch.ones(n)} for key, n in (
        ("observation.state", 5), ("observation.environment_state", env_dim), ("action", 2))}
    torch.manual_seed(0)
    for part in (VpwemPolicy(config, dataset_meta=meta), *make_pre_post_processors(config, dataset_stats=stats)):
        part.save_pretrained(path)


def test_mikasa_memory_probe_reads_the_cue_from_the_demos(tmp_path):
    _mikasa_shaped_dataset(tmp_path / "data")
    _save_mikasa_shaped_policy(
        tmp_path / "model", tmp_path / "data", condition_layers=1, condition_heads=2, history_sampling="dense",
        memory_frame_choice="first",  # training pushes exactly the frames inference pushes, as MIKASA's flags do
    )
    args = ["--policy-path", str(tmp_path / "model"), "--dataset", str(tmp_path / "data"), "--frames", "1,3",
            "--out", str(tmp_path / "probe")]
    assert mikasa_memory_probe.main(args) == 0
    rows = {(r["frame"], r["what"]): r for r in json.loads((tmp_path / "probe" / "probe.json").read_text())["rows"]}
    assert set(rows) == {(0, "frame 0 embedding"), *((t, w) for t in (1, 3) for w in ("working", "memory", "condition"))}
    assert rows[0, "frame 0 embedding"]["accuracy"] == 1.0  # the cued cube alone is visible in frame 0
    # L = 2, one push per 3 frames: nothing pushed at frame 1 (the memory is the same learned constant for all
    # episodes), frame 0 pushed at frame 2 (it moves even an untrained memory).
    assert rows[1, "memory"]["pushed"] == 0.0 and rows[1, "memory"]["cue_shift"] == pytest.approx(0.0, abs=1e-6)
    assert rows[3, "memory"]["pushed"] == 1.0 and rows[3, "memory"]["cue_shift"] > 0.0
    assert "| 3 | memory | 1.0 |" in (tmp_path / "probe" / "probe.md").read_text()
    # The demos replayed through select_action build the memory that training computes.
    assert json.loads((tmp_path / "probe" / "probe.json").read_text())["replay_max_relative_difference"] < 1e-4


@pytest.mark.parametrize("mode", ["second_read", "encoder"])
def test_mikasa_memory_probe_scores_how_the_memory_reads_the_cubes(tmp_path, mode):
    _mikasa_shaped_dataset(tmp_path / "data")
    _save_mikasa_shaped_policy(
        tmp_path / "model", tmp_path / "data", state_entities=3, state_entity_size=4, state_entity_memory_query=mode,
        history_sampling="dense", memory_frame_choice="first",
    )
    args = ["--policy-path", str(tmp_path / "model"), "--dataset", str(tmp_path / "data"), "--frames", "1,3",
            "--replay", "0", "--out", str(tmp_path / "probe")]
    assert mikasa_memory_probe.main(args) == 0
    reads = [r for r in json.loads((tmp_path / "probe" / "probe.json").read_text())["rows"] if "weight" in r]
    assert [(r["frame"], r["what"]) for r in reads] == [
        (t, what) for t in (1, 3) for what in ("the encoder's read (no memory)", "the memory-queried read")
    ]
    assert all(1 / 3 - 0.2 < r["weight"] <= 1 and 0 <= r["argmax"] <= 1 and 1 / 3 - 1e-6 <= r["peak"] <= 1 for r in reads)
    with pytest.raises(SystemExit, match=r"--frames \[10\] lie past every probed episode \(the longest has 10"):
        mikasa_memory_probe.main([*args[:4], "--frames", "3,10"])
    assert "| 3 | the memory-queried read |" in (tmp_path / "probe" / "probe.md").read_text()


def test_the_cued_cube_score_names_the_head_that_reads_it_and_how_peaked_the_heads_are():
    weights = torch.tensor([[[0.1, 0.8, 0.1], [1.0, 0.0, 0.0]], [[0.6, 0.2, 0.2], [0.3, 0.0, 0.7]]])  # (F=2, H=2, 3)
    score = mikasa_memory_probe.attention_on_cued(weights, torch.tensor([1, 1]))
    assert score["head"] == 0 and score["weight"] == pytest.approx(0.5) and score["argmax"] == pytest.approx(0.5)
    assert score["peak"] == pytest.approx((0.8 + 1.0 + 0.6 + 0.7) / 4)
    assert mikasa_memory_probe.attention_on_cued(weights, torch.tensor([0, 0]))["head"] == 1  # 0.65 against 0.35
    assert score["unread_colours"] == []  # head 0 picks cube 1 in one of its two frames: half


def test_the_cued_cube_score_names_the_colours_that_no_head_picks():
    """Two heads that split the colours read every colour between them, though neither does alone; a colour whose
    cube no head picks in most of its frames is named."""
    one_hot = torch.eye(3)
    cued = torch.tensor([0, 0, 1, 1, 2, 2])
    split = torch.stack([one_hot[[0, 0, 1, 1, 0, 0]], one_hot[[1, 1, 0, 0, 0, 0]]], dim=1)  # (F=6, H=2, 3)
    unread = mikasa_memory_probe.attention_on_cued(split, cued)
    assert unread["unread_colours"] == [2]
    assert unread["picks"]["2"] == [[0, 1.0], [0, 1.0]]  # colour 2: both heads read cube 0 instead
    assert unread["picks"]["0"] == [[0, 1.0], [1, 1.0]]
    assert "| 2: 0, 0 |" in mikasa_memory_probe.table([{"frame": 10, "what": "read", **unread}])
    split[4:, 1] = one_hot[2]
    score = mikasa_memory_probe.attention_on_cued(split, cued)
    assert score["unread_colours"] == [] and score["argmax"] == pytest.approx(2 / 3)


@pytest.mark.parametrize(
    "training_frames, matches",
    [({"history_sampling": "dense", "memory_frame_choice": "first"}, True),  # the frames inference pushes
     ({"history_sampling": "dense", "memory_frame_choice": "random"}, False)],  # other frames of each segment
)
def test_the_replay_check_tells_a_training_memory_that_matches_inference_from_one_that_does_not(
    tmp_path, capsys, training_frames, matches
):
    _mikasa_shaped_dataset(tmp_path / "data", length=14)
    _save_mikasa_shaped_policy(
        tmp_path / "model", tmp_path / "data", memory_gate=True, compressor_bptt_pushes=2, **training_frames
    )
    args = ["--policy-path", str(tmp_path / "model"), "--dataset", str(tmp_path / "data"), "--episodes", "2"]
    assert memory_replay.main(args) == 0
    gap = float(capsys.readouterr().out.split("at most ")[1].split(" relative")[0])
    assert (gap < 1e-4) == matches


@pytest.mark.parametrize("memory", [True, False])
def test_mikasa_memory_probe_measures_the_loss_at_every_frame_with_the_same_draws(tmp_path, memory):
    _mikasa_shaped_dataset(tmp_path / "data")
    _save_mikasa_shaped_policy(tmp_path / "model", tmp_path / "data", use_episodic_memory=memory)
    args = ["--policy-path", str(tmp_path / "model"), "--dataset", str(tmp_path / "data"), "--frames", "3",
            "--replay", "0", "--frame-loss-episodes", "4", "--noise-draws", "2"]
    losses = []
    for run in ("a", "b"):
        assert mikasa_memory_probe.main([*args, "--out", str(tmp_path / run)]) == 0
        result = json.loads((tmp_path / run / "probe.json").read_text())
        assert bool(result["rows"]) is memory  # the memory probe needs a memory, the loss does not
        losses.append([row["loss"] for row in result["frame_loss"]])
        assert [row["frame"] for row in result["frame_loss"]] == list(range(10))
        assert all(row["episodes"] == 4 for row in result["frame_loss"])
    assert losses[0] == losses[1] and all(loss > 0 for loss in losses[0])  # seeded by frame: comparable runs
    if not memory:  # without --frame-loss-episodes there is nothing to measure
        with pytest.raises(SystemExit, match="no episodic memory"):
            mikasa_memory_probe.main(args[:6])


def test_mikasa_memory_probe_refuses_a_dataset_without_cube_flags():
    with pytest.raises(SystemExit, match="cube\\*_visible"):
        mikasa_memory_probe.cued_colour_column(["nut_x", "nut_y"])


def test_state_encoder_probe_takes_a_tcp_frame_dataset_s_cued_record_as_the_direction_from_the_gripper(tmp_path):
    import state_encoder_probe
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for frame in ("world", "tcp"):  # the same numbers, read as world positions or as cube - TCP
        _mikasa_shaped_dataset(tmp_path / frame, cue_visible=True, cube_frame=frame)
        target = state_encoder_probe.load_frames(tmp_path / frame, heldout_every=3)["train"][1]
        table = LeRobotDataset(frame, root=tmp_path / frame).hf_dataset.with_format("torch")[:]
        env, state = table["observation.environment_state"], table["observation.state"]
        train = (env[:, 3:12:4].amin(1) > 0.5) & (table["episode_index"] % 3 != 0)
        picked = env[:, :12].unflatten(1, (3, 4))[torch.arange(len(env)), env[:, 12:].argmax(1), :2]  # (F, 2)
        expected = (picked - state[:, 3:5] if frame == "world" else picked)[train]
        torch.testing.assert_close(target, (expected - expected.mean(0)) / expected.std(0))


def test_state_encoder_probe_regresses_the_cued_cube_from_the_gripper_on_held_out_episodes(tmp_path):
    import state_encoder_probe

    _mikasa_shaped_dataset(tmp_path / "data", cue_visible=True)
    frames = state_encoder_probe.load_frames(tmp_path / "data", heldout_every=3)  # episodes 0 and 3 held out
    (train_inputs, train_target), (_, heldout_target) = frames["train"], frames["heldout"]
    assert (len(train_target), len(heldout_target)) == (4 * 9, 2 * 9)  # the cue frame of each episode is left out
    torch.testing.assert_close(train_target.mean(0), torch.zeros(2), atol=1e-5, rtol=0)
    # The cued cube's position (the gripper barely moves here) read from the normalised inputs: not another cube's.
    env = train_inputs["observation.environment_state"]
    picked = env[:, :12].unflatten(1, (3, 4))[torch.arange(len(env)), env[:, 12:].argmax(1), :2]  # (F, 2)
    for axis in range(2):
        assert torch.corrcoef(torch.stack([train_target[:, axis], picked[:, axis]]))[0, 1] > 0.99
    assert state_encoder_probe.main(
        ["--dataset", str(tmp_path / "data"), "--steps", "20", "--eval-every", "10", "--seeds", "1,2",
         "--heldout-every", "3", "--dim", "16", "--out", str(tmp_path / "out")]
    ) is None
    runs = json.loads((tmp_path / "out" / "probe.json").read_text())["runs"]
    assert [(run["encoder"], run["seed"]) for run in runs] == [
        (encoder, seed) for encoder in state_encoder_probe.ENCODERS for seed in (1, 2)
    ]
    assert all(len(run["curve"]) == 2 and run["heldout"] == run["curve"][-1]["heldout"] for run in runs)
    assert "| entity state (slot in keys) |" in (tmp_path / "out" / "probe.md").read_text()
    with pytest.raises(SystemExit):
        state_encoder_probe.main(["--dataset", str(tmp_path / "data"), "--encoders", "entity state"])
    # The linear read-out of a trained encoder: exact from features that hold the cued cube and the gripper,
    # the mean's error from features that hold nothing.
    def holds_the_answer(inputs):  # each cube's normalised (x, y) gated by its cue flag, the cue, the gripper
        env, state = inputs["observation.environment_state"], inputs["observation.state"]
        cue = (env[:, 12:] > 0).float()  # (F, 3) one-hot (normalised to -1 / 1)
        gated = env[:, :12].unflatten(1, (3, 4))[..., :2] * cue[..., None]  # (F, 3, 2)
        return torch.cat([gated.flatten(1), cue, state[:, 3:5]], dim=1)

    frames = state_encoder_probe.load_frames(tmp_path / "data", heldout_every=5)  # every colour cued in training
    assert state_encoder_probe.linear_readout(frames, holds_the_answer)["heldout"] < 1e-6
    constant = state_encoder_probe.linear_readout(frames, lambda inputs: torch.zeros(len(inputs["observation.state"]), 4))
    assert constant["train"] == pytest.approx(1.0, abs=0.05)
    _save_mikasa_shaped_policy(tmp_path / "model", tmp_path / "data")
    assert state_encoder_probe.main(
        ["--dataset", str(tmp_path / "data"), "--steps", "0", "--heldout-every", "3", "--policy-path",
         str(tmp_path / "model"), "--out", str(tmp_path / "readout")]
    ) is None
    (readout,) = json.loads((tmp_path / "readout" / "probe.json").read_text())["readouts"]
    assert readout["policy"] == str(tmp_path / "model") and 0 <= readout["train"] <= readout["heldout"] + 1
    _mikasa_shaped_dataset(tmp_path / "hidden_cue")
    with pytest.raises(SystemExit, match="cue_visible"):
        state_encoder_probe.load_frames(tmp_path / "hidden_cue", heldout_every=3)


def test_cue_attention_probe_scores_the_head_that_reads_the_cued_cube(tmp_path):
    import types

    import cue_attention_probe
    import state_encoder_probe

    cued = torch.tensor([0, 2, 1, 2])
    weights = torch.full((4, 2, 3), 1 / 3)  # head 0 uniform
    weights[:, 1] = torch.nn.functional.one_hot(cued, 3).float()  # head 1 reads the cued cube
    weights[0, 1] = torch.tensor([0.2, 0.7, 0.1])  # except once, where it mostly reads cube 1
    encoder = types.SimpleNamespace(entity_state=types.SimpleNamespace(attention_weights=lambda robot, env: weights))
    inputs = {"observation.state": torch.zeros(4, 1), "observation.environment_state": torch.zeros(4, 1)}
    score = cue_attention_probe.encoder_attention_on_cued(encoder, inputs, cued)
    assert score["head"] == 1 and score["weight"] == pytest.approx((0.2 + 3) / 4) and score["argmax"] == 0.75

    _mikasa_shaped_dataset(tmp_path / "data", cue_visible=True)
    frames = state_encoder_probe.load_frames(tmp_path / "data", heldout_every=3)  # episodes 0 and 3 held out
    assert frames["cued"]["train"].tolist() == [1] * 9 + [2] * 9 + [1] * 9 + [2] * 9  # episodes 1, 2, 4, 5
    assert frames["train"][0]["action"].shape == (36, 2)
    every_phase = state_encoder_probe.load_frames(tmp_path / "data", heldout_every=3, train_all_phases=True)
    assert every_phase["cued"]["train"].tolist() == [1] * 10 + [2] * 10 + [1] * 10 + [2] * 10  # the cue frames too
    for key, value in frames["heldout"][0].items():  # held out: still the frames with every cube visible
        torch.testing.assert_close(every_phase["heldout"][0][key], value, rtol=0, atol=0)
    assert cue_attention_probe.main(
        ["--dataset", str(tmp_path / "data"), "--steps", "4", "--eval-every", "2", "--dim", "16", "--denoiser-layers",
         "1", "--heldout-every", "3", "--objectives", "diffusion (transformer denoiser)", "--phases", "all",
         "--optimizer", "policy", "--out", str(tmp_path / "policy_optimiser")]
    ) is None
    assert "all phases, policy optimiser" in (tmp_path / "policy_optimiser" / "probe.md").read_text()
    assert cue_attention_probe.main(
        ["--dataset", str(tmp_path / "data"), "--steps", "4", "--eval-every", "2", "--seeds", "1,2", "--dim", "16",
         "--denoiser-layers", "1", "--heldout-every", "3", "--out", str(tmp_path / "out")]
    ) is None
    runs = json.loads((tmp_path / "out" / "probe.json").read_text())["runs"]
    assert [(run["objective"], run["seed"]) for run in runs] == [
        (objective, seed) for objective in cue_attention_probe.OBJECTIVES for seed in (1, 2)
    ]
    assert all(len(run["curve"]) == 2 and 0 <= run["weight"] <= 1 and 0 <= run["argmax"] <= 1 for run in runs)
    assert "| diffusion (transformer denoiser + frame-conditioned actions) | 2 |" in (tmp_path / "out" / "probe.md").read_text()
    with pytest.raises(SystemExit):
        cue_attention_probe.main(["--dataset", str(tmp_path / "data"), "--objectives", "diffusion"])
    # A trained policy's entity encoder, scored on the same held-out frames; a flat-MLP policy is refused.
    _save_mikasa_shaped_policy(tmp_path / "entity", tmp_path / "data", state_entities=3, state_entity_size=4)
    args = ["--dataset", str(tmp_path / "data"), "--objectives", "", "--heldout-every", "3", "--out", str(tmp_path / "p")]
    assert cue_attention_probe.main([*args, "--policy-path", str(tmp_path / "entity")]) is None
    probe = json.loads((tmp_path / "p" / "probe.json").read_text())
    assert probe["runs"] == [] and [p["policy"] for p in probe["policies"]] == [str(tmp_path / "entity")]
    assert 1 / 3 - 0.2 < probe["policies"][0]["weight"] <= 1
    _save_mikasa_shaped_policy(tmp_path / "flat", tmp_path / "data")
    with pytest.raises(SystemExit, match="state_entities"):
        cue_attention_probe.main([*args, "--policy-path", str(tmp_path / "flat")])


@pytest.mark.slow
def test_seed_sweep_trains_a_two_stage_run_in_memory_and_probes_it(tmp_path):
    summary = _benchmark(
        "seed_sweep.py", tmp_path, "--tasks", "cue_recall_delay38", "--variants", "DP (memory off),DP-VPWEM two-stage"
    )
    assert [r["variant"] for r in summary["rows"]] == ["DP (memory off)", "DP-VPWEM two-stage"]
    memory_off, run = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert "cue_shift" not in memory_off  # nothing to probe without episodic memory
    assert run["trainer"] == "lerobot-vpwem-train"
    stage1 = tmp_path / "cue_recall_delay38" / "dp_vpwem_two_stage_seed1_steps4" / "stage1"
    assert any(flag == f"--policy.frozen_encoder_path={stage1}/checkpoints/last/pretrained_model" for flag in run["flags"])
    assert 0.0 <= run["probe_accuracy"] <= 1.0 and run["cue_shift"] >= 0.0
    assert 0.0 <= run["hold_still_success"] <= 1.0
    assert np.array(run["hold_still_ended_nearest"]).shape == np.array(run["cue_frame_distances"]).shape == (3, 3)
    go_step = seed_sweep.TASKS["cue_recall_delay38"].env["go_step"]
    assert list(run["cue_shift_by_step"]) == [*map(str, range(0, go_step, seed_sweep.PROBE_EVERY)), str(go_step - 1)]
    assert run["cue_shift_by_step"][str(go_step - 1)] == run["cue_shift"]
    assert not (stage1 / "checkpoints").exists()  # weights of both stages deleted after the probe
    hypotheses = (tmp_path / "hypotheses.md").read_text()  # every run: per hypothesis, then per run
    assert "| cue_recall_delay38 | DP-VPWEM two-stage | 4 | 1 | " in hypotheses
    summary_row, run_row = (line for line in hypotheses.splitlines() if line.startswith("| cue_recall_delay38 | DP (memory off) | 4 | 1 | "))
    assert summary_row.endswith("| - |")  # no cue shift without episodic memory
    assert run_row.endswith("| - | - | - | - |")  # nothing probed: accuracy, shift, hold-still, shift over the delay
    (tmp_path / "hypotheses.md").unlink()
    recorded = (tmp_path / "results.json").read_text()
    again = _benchmark(  # the reports again from what is recorded: nothing trained, nothing recorded changes
        "seed_sweep.py", tmp_path, "--tasks", "cue_recall_delay38", "--variants", "DP (memory off),DP-VPWEM two-stage",
        "--report-only",
    )
    assert again["rows"] == summary["rows"] and (tmp_path / "hypotheses.md").read_text() == hypotheses
    assert (tmp_path / "results.json").read_text() == recorded


# --- mikasa_outcomes.py: how MIKASA episodes end ----------------------------------------------------------

@pytest.mark.parametrize(
    "distances, info, expected",
    [
        ([0.03, 0.20, 0.30], {"is_success": True, "rested_on_other": False}, "success"),
        ([0.03, 0.20, 0.30], {"is_success": False, "rested_on_other": True}, "rested on another cube"),
        ([0.20, 0.04, 0.30], {"is_success": False, "rested_on_other": False}, "ended nearest a wrong cube"),
        ([0.07, 0.20, 0.30], {"is_success": False, "rested_on_other": False}, "stopped short"),
        ([0.03, 0.20, 0.30], {"is_success": False, "rested_on_other": False}, "moving at the end"),
    ],
)
def test_mikasa_outcome_sorts_a_failed_episode_by_how_it_ended(distances, info, expected):
    assert mikasa_outcomes.outcome(np.array(distances), 0, info) == expected


def test_first_heading_is_the_cube_the_end_effector_moves_toward_in_the_table_plane():
    cubes = np.array([[0.3, 0.0, 0.02], [0.0, 0.3, 0.02], [-0.3, 0.0, 0.02]])
    start = np.array([0.0, 0.0, 0.2])
    assert mikasa_outcomes.first_heading(start, np.array([0.05, 0.01, 0.05]), cubes) == 0
    assert mikasa_outcomes.first_heading(start, np.array([-0.01, 0.04, 0.2]), cubes) == 1
    assert mikasa_outcomes.first_heading(start, np.array([-0.02, -0.01, 0.1]), cubes) == 2
    assert mikasa_outcomes.first_heading(start, np.array([0.005, 0.0, 0.0]), cubes) is None  # only went down


def test_shortfall_is_the_distance_left_along_the_way_to_the_cube():
    start, cube = np.array([0.0, 0.0, 0.1]), np.array([0.0, 0.3, 0.02])
    assert mikasa_outcomes.shortfall(start, np.array([0.0, 0.25, 0.05]), cube) == pytest.approx(0.05)
    assert mikasa_outcomes.shortfall(start, np.array([0.02, 0.32, 0.05]), cube) == pytest.approx(-0.02)  # overshot
    assert mikasa_outcomes.shortfall(start, np.array([0.04, 0.3, 0.05]), cube) == pytest.approx(0.0)  # beside it


def test_outcome_summary_averages_stopping_short_and_overshooting_apart():
    base = {"moved_before_cubes_appeared": False, "first_heading": "cued cube", "cued_cube": 0}
    episodes = [{**base, "outcome": "stopped short", "shortfall": value} for value in (0.072, -0.070, 0.03, None)]
    summary = mikasa_outcomes.summarise([*episodes, {**base, "outcome": "success", "shortfall": 0.01}])
    assert summary["mean_stopped_short"]["stopped short"] == pytest.approx(0.051)
    assert summary["mean_overshoot"]["stopped short"] == pytest.approx(0.070)
    assert summary["mean_overshoot"]["success"] is None and summary["mean_stopped_short"]["moving at the end"] is None
    row = next(line for line in mikasa_outcomes.table(summary).splitlines() if line.startswith("| stopped short |"))
    assert row.endswith("| 5.1 | 7.0 |")


def test_outcome_summary_splits_success_by_the_cued_cube():
    """A memory that reads some colours and not others fails on those only: the split shows what the mean hides."""
    base = {"moved_before_cubes_appeared": False, "shortfall": 0.0}
    episodes = [
        {**base, "cued_cube": 2, "outcome": "success", "first_heading": "cued cube"},
        {**base, "cued_cube": 2, "outcome": "success", "first_heading": "cued cube"},
        {**base, "cued_cube": 0, "outcome": "rested on another cube", "first_heading": "wrong cube"},
        {**base, "cued_cube": 0, "outcome": "success", "first_heading": "wrong cube"},
    ]
    summary = mikasa_outcomes.summarise(episodes)
    assert summary["by_cued_cube"] == {
        "0": {"episodes": 2, "success": 0.5, "first_heading_cued": 0.0},
        "2": {"episodes": 2, "success": 1.0, "first_heading_cued": 1.0},
    }
    assert "| 0 | 2 | 0.50 | 0.00 |" in mikasa_outcomes.table(summary)


@pytest.mark.skipif(mikasa_skip_reason() is not None, reason=str(mikasa_skip_reason()))
def test_mikasa_outcomes_rolls_a_saved_checkpoint_and_overrides_its_inference_settings(tmp_path):
    shapes = {"observation.state": (25,), "observation.environment_state": (15,), "action": (4,)}  # cue visible
    config = tiny_config(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, shapes["observation.state"]),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, shapes["observation.environment_state"]),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, shapes["action"])},
        max_history_frames=25, n_action_steps=4,
    )
    stats = {key: {"min": -torch.ones(shape), "max": torch.ones(shape)} for key, shape in shapes.items()}
    for part in (VpwemPolicy(config), *make_pre_post_processors(config, dataset_stats=stats)):
        part.save_pretrained(tmp_path / "model")
    out = tmp_path / "outcomes"
    args = ["--policy-path", str(tmp_path / "model"), "--task", "stock_cue_visible", "--episodes", "2",
            "--n-action-steps", "1", "--noise-scheduler-type", "DDIM", "--num-inference-steps", "5", "--out", str(out)]
    assert mikasa_outcomes.main(args) == 0
    result = json.loads((out / "outcomes.json").read_text())
    assert result["setup"]["n_action_steps"] == 1  # the override, not the saved 4
    assert (result["setup"]["noise_scheduler_type"], result["setup"]["num_inference_steps"]) == ("DDIM", 5)
    for episode in result["per_episode"]:
        assert 1 <= episode["cubes_appeared_at_step"] < 25 and isinstance(episode["at_rest_at_end"], bool)
        assert isinstance(episode["shortfall"], float)
        cubes, tcp = np.array(episode["cube_positions"]), np.array(episode["final_tcp_position"])
        assert cubes.shape == (3, 3) and episode["cued_cube"] in range(3)
        assert np.linalg.norm(cubes[episode["cued_cube"]] - tcp) == pytest.approx(episode["distance_to_cued_cube"], abs=2e-4)
    assert [e["seed"] for e in result["per_episode"]] == [10_000, 10_001]
    assert sum(result["rates"].values()) == pytest.approx(1.0)
    assert all(e["outcome"] in mikasa_outcomes.OUTCOMES for e in result["per_episode"])
    assert all(e["first_heading"] in mikasa_outcomes.HEADINGS for e in result["per_episode"])
    for name, rate in result["rates"].items():
        assert sum(result["first_heading"][name].values()) == pytest.approx(rate)
    assert "| stopped short |" in (out / "outcomes.md").read_text()
    with pytest.raises(ValueError, match="no field 'n_action_stepz'"):
        checkpoints.load_policy(tmp_path / "model", n_action_stepz=1)
    with pytest.raises(ValueError, match="n_action_steps"):  # overrides are validated with the saved fields
        checkpoints.load_policy(tmp_path / "model", n_action_steps=1000)
    with pytest.raises(SystemExit, match="camera task"):
        mikasa_outcomes.main(["--policy-path", str(tmp_path / "model"), "--task", "rgb"])


def test_a_checkpoint_path_that_is_no_folder_is_refused_with_what_to_pass(tmp_path):
    with pytest.raises(SystemExit, match=r"not a checkpoint folder \(no config.json there; relative paths start at "):
        checkpoints.load_policy(tmp_path / "runs/train/checkpoints/012000/pretrained_model")


def test_the_per_run_sweep_table_shows_early_moves_where_they_were_probed():
    run = {"task": "t", "variant": "v", "steps": 10, "success": 0.8}
    old = {**run, "seed": 1}  # recorded before the probe counted early moves
    new = {**run, "seed": 2, "hold_still_success": 0.9, "moved_before_go": 0.25, "success_when_moved": 0.5}
    never = {**run, "seed": 3, "moved_before_go": 0.0, "success_when_moved": None}
    rows = seed_sweep.per_run_table([new, never, old]).splitlines()[2:]
    assert [row.split(" | ")[3] for row in rows] == ["1", "2", "3"]
    assert [row.split(" | ")[8] for row in rows] == ["-", "0.25 (0.50)", "0.00 (-)"]


def test_the_sweep_report_counts_the_demos_and_evaluation_episodes_of_each_target(tmp_path):
    task = seed_sweep.TASKS["cue_recall_delay38"]
    root = tmp_path / "data" / "cue_recall_delay38_6"
    collect_dataset("cue_recall", root, n_episodes=6, seed=0, progress=False, **task.env)
    env = CueRecall(**task.env)

    def targets(seeds) -> list[int]:
        counts = [0, 0, 0]
        for seed in seeds:
            env.reset(seed=seed)
            counts[env.target_index] += 1
        return counts

    expected_demos = targets(range(6))  # the collector's env seeds
    assert seed_sweep.demo_targets(root) == expected_demos
    evaluation = seed_sweep.eval_targets(task, 50)
    assert evaluation == targets(range(lerobot_cli.EVAL_SEED, lerobot_cli.EVAL_SEED + 50))
    run = {"task": task.name, "dataset": str(root), "eval_episodes": 50}
    moved = {**run, "dataset": str(tmp_path / "elsewhere" / root.name)}  # the same demos recorded under another --out
    rows = seed_sweep.targets_table([run, moved]).splitlines()[2:]
    demos = " / ".join(map(str, expected_demos))
    assert rows == [f"| cue_recall_delay38 (cue_recall_delay38_6, 50 evaluation episodes) | {demos} | "
                    f"{' / '.join(map(str, evaluation))} |"]


def test_profile_step_reads_the_flags_of_a_recorded_run_and_names_the_recorded_ones(tmp_path):
    import profile_step

    def run(seed, steps, flags):
        return {"task": "lhsq", "variant": "MaIL-VPWEM", "policy_type": "mail_vpwem", "dataset": "/data/lhsq_50",
                "flags": flags, "batch_size": 32, "seed": seed, "steps": steps}

    results = tmp_path / "results.json"
    results.write_text(json.dumps({"runs": [run(1, 100, ["--policy.dim_model=128"]), run(2, 100, ["--policy.dim_model=128"])]}))
    flags, batch_size = profile_step.recorded_run(results, "lhsq/MaIL-VPWEM")
    assert flags == ["--policy.type=mail_vpwem", "--dataset.repo_id=local/lhsq_50", "--dataset.root=/data/lhsq_50",
                     "--policy.dim_model=128"]
    assert batch_size == 32
    with pytest.raises(SystemExit, match=r"pass --run as one of \['lhsq/MaIL-VPWEM@100'\]"):
        profile_step.recorded_run(results, "lhsq/DP (memory off)")
    # a budget with other flags trained the same variant: the step count picks one
    results.write_text(json.dumps({"runs": [run(1, 100, []), run(1, 200, ["--policy.num_train_timesteps=10"])]}))
    with pytest.raises(SystemExit, match=r"steps \[100, 200\]\): add @STEPS"):
        profile_step.recorded_run(results, "lhsq/MaIL-VPWEM")
    assert profile_step.recorded_run(results, "lhsq/MaIL-VPWEM@200")[0][-1] == "--policy.num_train_timesteps=10"


def test_evaluations_sharing_a_lock_file_take_turns(tmp_path, monkeypatch, capsys):
    import fcntl
    import threading

    lock = tmp_path / "eval.lock"
    monkeypatch.delenv(lerobot_cli.EVAL_LOCK_VARIABLE, raising=False)
    with lerobot_cli.eval_turn():  # unset: nothing is locked or created
        assert not lock.exists()
    monkeypatch.setenv(lerobot_cli.EVAL_LOCK_VARIABLE, str(lock))
    with lerobot_cli.eval_turn(), lock.open() as other:  # another evaluation's attempt while this one holds it
        with pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with lock.open() as other:  # an evaluation that finds the lock held says so and waits
        fcntl.flock(other, fcntl.LOCK_EX)
        threading.Timer(0.5, lambda: fcntl.flock(other, fcntl.LOCK_UN)).start()
        with lerobot_cli.eval_turn():
            assert "waiting for it" in capsys.readouterr().out
    with lock.open() as other:  # released after the evaluation
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
