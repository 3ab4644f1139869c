"""Shared benchmark runner: one dataset per task, every (variant, seed) trained by lerobot-train and
evaluated by lerobot-eval, then a table (mean ± std over seeds), a JSON file and a PNG bar plot.

A benchmark module declares its ``Task``s and ``Variant``s and calls :func:`main`. Results are written
incrementally (``results.json`` after every run), and a rerun with the same ``--out`` skips the runs whose
results are already there, so a long benchmark can be resumed (a run stopped during its evaluation resumes at the
evaluation: its finished training is reused; one stopped during its training resumes from its last checkpoint,
``--save-freq`` steps apart; see :func:`lerobot_cli.lerobot_train`). Runners may share one ``--out`` side by side
(e.g. two with ``OMP_NUM_THREADS=1`` and different ``--seeds``, which on small models gets nearly twice the
throughput of one with two threads): see :class:`ResultsFile`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.envs.factory import make_env_config
from lerobot.envs.utils import env_to_policy_features
from tqdm import tqdm

from lerobot_vpwem.envs.collect import collect_dataset
from lerobot_cli import EVAL_SEED, command_line, exclusive_lock, lerobot_eval, lerobot_train, machine, mean_std


@dataclass(frozen=True)
class Task:
    """One dataset + one eval env: ``env`` kwargs are fields of the env's EnvConfig (``--env.<k>=<v>``)."""

    name: str
    env_type: str
    env: dict = field(default_factory=dict)
    policy_flags: tuple[str, ...] = ()  # task-specific VPWEM-family flags (history length, ...)
    chance: float | None = None  # this task's chance success, over the benchmark's (e.g. 1/9 with nine choices)
    # The environment state's object records (objects, features per object), for variants that read it as a set.
    state_entities: tuple[int, int] | None = None

    def env_flags(self) -> list[str]:
        return [f"--env.type={self.env_type}", *(f"--env.{k}={v}" for k, v in self.env.items())]


VPWEM_FAMILY = ("vpwem", "mail_vpwem")


@dataclass(frozen=True)
class Variant:
    """A policy to compare. VPWEM-family variants get the benchmark's base flags and the task's flags
    before their own; other policy types (LeRobot's ``diffusion``) get only their own."""

    name: str
    flags: tuple[str, ...] = ()
    policy_type: str = "vpwem"
    # Two-stage variants: flags of the stage-1 run (same seed, data and budget, trained first); its final
    # checkpoint is passed to this variant as `--policy.frozen_encoder_path`.
    stage1_flags: tuple[str, ...] | None = None
    # Read the environment state as the task's object records (`--policy.state_entities`, nn/entity_state.py).
    entity_state: bool = False

    def __post_init__(self):
        if "," in self.name:  # --variants is a comma-separated list of names
            raise ValueError(f"variant name {self.name!r} has a comma, so --variants could not select it")

    @property
    def slug(self) -> str:
        return re.sub(r"[^a-z0-9]+", "_", self.name.lower()).strip("_")

    def all_flags(self, base_flags: tuple[str, ...], task: Task) -> list[str]:
        """The benchmark's and the task's flags that this policy type has a field for, then the variant's own
        (e.g. a transformer-denoiser width does not go to ``mail_vpwem``, whose config has no such field)."""
        if self.policy_type not in VPWEM_FAMILY:
            return list(self.flags)
        fields = {f.name for f in dataclasses.fields(PreTrainedConfig.get_choice_class(self.policy_type))}
        shared = [flag for flag in (*base_flags, *task.policy_flags) if _policy_field(flag) in fields]
        return [*shared, *self._entity_flags(task), *self.flags]

    def _entity_flags(self, task: Task) -> list[str]:
        if not self.entity_state:
            return []
        if task.state_entities is None:
            raise ValueError(f"variant {self.name!r} reads object records, but task {task.name!r} declares none")
        objects, size = task.state_entities
        return [f"--policy.state_entities={objects}", f"--policy.state_entity_size={size}"]


def _policy_field(flag: str) -> str:
    """``--policy.dim_model=64`` -> ``dim_model``."""
    return flag.removeprefix("--policy.").split("=", 1)[0].split(".", 1)[0]


@dataclass(frozen=True)
class Budget:
    episodes: int
    steps: int
    batch_size: int
    seeds: tuple[int, ...]
    eval_episodes: int
    flags: tuple[str, ...] = ()  # policy flags for every run of this budget, after the variant's
    env: dict = field(default_factory=dict)  # env knobs for this budget's data and evals, over the task's
    successful_demos_only: bool = False  # demos = the expert's successes only (``collect_dataset(successes_only=)``)


def parse_args(
    description: str,
    budgets: dict[str, Budget],
    tasks: dict[str, Task],
    default_out: str,
    trainer: str = "lerobot-train",
    default_tasks: tuple[str, ...] | None = None,
):
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", choices=sorted(budgets), default="quick")
    parser.add_argument(
        "--tasks", default=",".join(default_tasks or tasks), help=f"comma-separated subset of {','.join(tasks)}"
    )
    parser.add_argument("--variants", default=None, help="comma-separated variant names (default: all)")
    parser.add_argument("--seeds", default=None, help="comma-separated training seeds (default: the budget's)")
    parser.add_argument("--steps", type=int, default=None, help="override the budget's training steps")
    parser.add_argument("--episodes", type=int, default=None, help="override the budget's demo count")
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--out", type=Path, default=Path(default_out))
    parser.add_argument(
        "--keep-checkpoints", action="store_true", help="keep each run's final checkpoint (e.g. for memory_probe.py)"
    )
    parser.add_argument(
        "--save-freq",
        type=int,
        default=1000,
        help="checkpoint every this many training steps: a rerun resumes a stopped training from its last one",
    )
    parser.add_argument(
        "--stop-at",
        type=int,
        default=None,
        help="screen: train each selected run only to its checkpoint at this step (of the full --steps schedule; a "
        "later run without it resumes from there), measure it with the benchmark's screen, evaluate nothing",
    )
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="write the report of the recorded runs among the selected ones; collect and train nothing",
    )
    parser.add_argument("--device", default="cpu", help="torch device of every training and evaluation (cpu, cuda, ...)")
    parser.add_argument(
        "--trainer",
        choices=("lerobot-train", "lerobot-vpwem-train"),
        default=trainer,
        help="training entry point (same flags; lerobot-vpwem-train holds the dataset in memory, same losses)",
    )
    args = parser.parse_args()
    budget = budgets[args.budget]
    args.budget_spec = replace(
        budget,
        episodes=args.episodes or budget.episodes,
        steps=args.steps or budget.steps,
        seeds=tuple(int(s) for s in args.seeds.split(",")) if args.seeds else budget.seeds,
        eval_episodes=args.eval_episodes or budget.eval_episodes,
    )
    unknown = set(args.tasks.split(",")) - set(tasks)
    if unknown:
        parser.error(f"unknown task(s) {sorted(unknown)}; choose from {sorted(tasks)}")
    return args


def run(
    args,
    tasks: dict[str, Task],
    variants: dict[str, list[Variant]],
    base_flags: tuple[str, ...],
    title: str,
    after_eval: Callable[[Path, Task], dict] | None = None,
) -> dict:
    """Train + evaluate every selected (task, variant, seed); returns the results dict (also on disk).
    ``after_eval(checkpoint, task)`` adds its entries to each run's record (e.g. a memory probe)."""
    budget: Budget = args.budget_spec
    out: Path = args.out
    results_file = ResultsFile(out)
    if args.report_only and not results_file.path.exists():
        raise SystemExit(f"{results_file.path} does not exist: no recorded run to report (drop --report-only to run them)")
    out.mkdir(parents=True, exist_ok=True)
    plan = _plan(args, tasks, variants)
    start = time.time()
    for task, variant, seed in tqdm(plan, desc=title, unit="run"):
        label = f"{variant.name} seed {seed}"
        flags = [*variant.all_flags(base_flags, task), *budget.flags]
        recorded = results_file.find_run((task.name, variant.name, seed, budget.steps))  # also another runner's
        if recorded is not None:
            _warn_if_flags_changed(recorded, flags, label, out)
            _warn_if_dataset_changed(recorded, _dataset_root(task, budget, out), label, out)
            continue
        if args.report_only:
            print(f"[runner] {task.name} {label} at {budget.steps} steps is not recorded: not trained (--report-only)")
            continue
        with results_file.update() as results:  # a side-by-side runner waits instead of collecting the same data
            dataset = _dataset(task, budget, out, results)
        run_dir = _run_dir(out, task, variant, seed, budget)
        checkpoint, train_s = _train(args, dataset, run_dir, variant, seed, flags, base_flags, task, label)
        evaluation = lerobot_eval(
            checkpoint, run_dir / "eval", task.env_flags(), budget.eval_episodes, device=args.device,
            label=f"eval {label}",
        )
        extra = after_eval(checkpoint, task) if after_eval is not None else {}
        results_file.add_run(
            {
                "task": task.name,
                "variant": variant.name,
                "policy_type": variant.policy_type,
                "flags": flags,
                "seed": seed,
                "dataset": str(dataset),
                "steps": budget.steps,
                "batch_size": budget.batch_size,
                "success": evaluation["success"],
                "eval_episodes": len(evaluation["successes"]),
                "max_reward_mean": round(mean_std(evaluation["max_rewards"])[0], 4),
                "train_s": round(train_s, 1),
                "eval_s": evaluation["eval_s"],
                "trainer": args.trainer,
                "device": args.device,
                **extra,
            }
        )
        if not args.keep_checkpoints:
            for stage in ("stage1", "train"):  # keep logs, not weights
                shutil.rmtree(run_dir / stage / "checkpoints", ignore_errors=True)
    # The report's setup is this command's selection; a report-only command is spelled as the one that runs
    # (or finds finished) the reported runs, and changes nothing on disk.
    setup = {
        "command": command_line([arg for arg in sys.argv if arg != "--report-only"]),
        "budget": asdict(budget),
        "machine": machine(),
        "eval_env_seeds": f"{EVAL_SEED}..{EVAL_SEED + budget.eval_episodes - 1}",
    }
    if args.report_only:
        return {**results_file.read(), "setup": setup}
    with results_file.update() as results:
        results["setup"] = {**setup, "wall_s_last_invocation": round(time.time() - start, 1)}
    return results


def _plan(args, tasks: dict[str, Task], variants: dict[str, list[Variant]]) -> list[tuple[Task, Variant, int]]:
    """The selected (task, variant, seed) runs, seed-major: an interrupted benchmark has every variant at the
    seeds it finished, so they compare."""
    selected = [replace(tasks[name], env={**tasks[name].env, **args.budget_spec.env}) for name in args.tasks.split(",")]
    wanted = set(args.variants.split(",")) if args.variants else None
    known = {variant.name for task in selected for variant in variants[task.name]}
    if wanted is not None and wanted - known:
        raise SystemExit(f"unknown variant(s) {sorted(wanted - known)} for these tasks; choose from {sorted(known)}")
    return [
        (task, variant, seed)
        for seed in args.budget_spec.seeds
        for task in selected
        for variant in variants[task.name]
        if wanted is None or variant.name in wanted
    ]


def _run_dir(out: Path, task: Task, variant: Variant, seed: int, budget: Budget) -> Path:
    return out / task.name / f"{variant.slug}_seed{seed}_steps{budget.steps}"  # --steps runs do not clash


def _train(args, dataset, run_dir, variant, seed, flags, base_flags, task, label, stop_at=None) -> tuple[Path, float]:
    """Train one run (its stage 1 first, for a two-stage variant, to the end, whose checkpoint joins ``flags``);
    returns (checkpoint, seconds)."""
    budget: Budget = args.budget_spec
    train_s = 0.0
    if variant.stage1_flags is not None:
        stage1_flags = [*base_flags, *task.policy_flags, *variant.stage1_flags, *budget.flags]
        stage1, train_s = lerobot_train(
            dataset, run_dir / "stage1", budget.steps, budget.batch_size, seed, stage1_flags,
            policy_type=variant.policy_type, entry_point=args.trainer, device=args.device,
            label=f"train stage 1 {label}", reuse_finished=True, save_freq=args.save_freq,
        )
        flags.append(f"--policy.frozen_encoder_path={stage1}")
    checkpoint, seconds = lerobot_train(
        dataset, run_dir / "train", budget.steps, budget.batch_size, seed, flags, policy_type=variant.policy_type,
        entry_point=args.trainer, device=args.device, label=f"train {label}", reuse_finished=True,
        save_freq=args.save_freq, stop_at=stop_at,
    )
    return checkpoint, train_s + seconds


def screen(args, benchmark: Benchmark) -> list[dict]:
    """``--stop-at``: train each selected run to that step of its schedule (in the run directory the full run
    uses, so that run later resumes from there) and measure the checkpoint with ``benchmark.screen``. Cheap
    early evidence on many seeds, not a result: nothing is evaluated or added to results.json. Writes
    ``<out>/screen_step<N>.json`` (every screened run so far, this command's added; side-by-side screens on one
    ``--out`` update it under a lock, as results.json) and ``.md``."""
    if benchmark.screen is None:
        raise SystemExit(f"{benchmark.title!r} has no screen for --stop-at")
    budget: Budget = args.budget_spec
    path = args.out / f"screen_step{args.stop_at}.json"
    results_file = ResultsFile(args.out)
    for task, variant, seed in _plan(args, benchmark.tasks, benchmark.variants):
        label = f"{variant.name} seed {seed}"
        if results_file.find_run((task.name, variant.name, seed, budget.steps)) is not None:
            print(f"[screen] {label} is trained and recorded in {results_file.path}: its step-{args.stop_at} "
                  "checkpoint is gone; screen it in another --out")
            continue
        with results_file.update() as results:
            dataset = _dataset(task, budget, args.out, results)
        flags = [*variant.all_flags(benchmark.base_flags, task), *budget.flags]
        run_dir = _run_dir(args.out, task, variant, seed, budget)
        checkpoint, seconds = _train(
            args, dataset, run_dir, variant, seed, flags, benchmark.base_flags, task, label, stop_at=args.stop_at
        )
        record = {"task": task.name, "variant": variant.name, "seed": seed, "steps": budget.steps,
                  "stop_at": args.stop_at, "train_s": round(seconds, 1), **benchmark.screen(checkpoint, task, dataset)}
        with exclusive_lock(args.out / ".screen.lock"):
            screened = {run_key(r): r for r in (json.loads(path.read_text()) if path.exists() else [])}
            screened[run_key(record)] = record
            path.write_text(json.dumps(list(screened.values()), indent=2))
    rows = json.loads(path.read_text()) if path.exists() else []
    text = f"`{command_line(sys.argv)}` ({machine()}):\n\n" + screen_table(rows)
    path.with_suffix(".md").write_text(f"# {benchmark.title}: screen at step {args.stop_at}\n\n{text}")
    print(text)
    return rows


def screen_table(rows: list[dict]) -> str:
    """A Markdown table of screened runs: their identity, then every measured field (as the screen names it)."""
    fixed = ("task", "variant", "seed", "steps", "stop_at")
    measured = list(dict.fromkeys(k for r in rows for k in r if k not in fixed))
    lines = ["| task | policy | seed | step | " + " | ".join(measured) + " |", "|---" * (4 + len(measured)) + "|"]
    for r in rows:
        cells = [_cell(r.get(k)) for k in measured]
        lines.append(f"| {r['task']} | {r['variant']} | {r['seed']} | {r['stop_at']} of {r['steps']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    if isinstance(value, list):
        return ", ".join(map(str, value)) or "none"
    return "-" if value is None else str(value)


def run_key(run: dict) -> tuple[str, str, int, int]:
    """What identifies a finished run in results.json (a rerun skips it): task, variant, seed, steps."""
    return run["task"], run["variant"], run["seed"], run["steps"]


class ResultsFile:
    """``<out>/results.json`` (``{"runs": [...], "datasets": {...}, "setup": {...}}``), shared safely by
    runners working side by side on one ``--out``: every change re-reads the file under an exclusive lock
    (``<out>/.results.lock``) and is made to what is on disk, so no runner overwrites another's runs. The
    runners must train different runs (other ``--seeds`` or variants): a run in progress is not claimed, and
    two runners on the same run would share its run directory."""

    def __init__(self, out: Path):
        self.path = out / "results.json"
        self.lock_path = out / ".results.lock"

    def read(self) -> dict:
        return json.loads(self.path.read_text()) if self.path.exists() else {"runs": [], "datasets": {}}

    @contextmanager
    def update(self) -> Iterator[dict]:
        """The file's current content, to change in place; written back on exit, the lock held throughout."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with exclusive_lock(self.lock_path):
            results = self.read()
            yield results
            # Written whole, then renamed: a reader never sees a half-written file, nor does an interrupt leave one.
            partial = self.path.with_name(self.path.name + ".partial")
            partial.write_text(json.dumps(results, indent=2))
            os.replace(partial, self.path)

    def find_run(self, key: tuple[str, str, int, int]) -> dict | None:
        return next((r for r in self.read()["runs"] if run_key(r) == key), None)

    def add_run(self, run: dict) -> None:
        """Record a finished run, unless the file already holds it (a guard: a seed never counts twice in a
        summary; two runners given the same run would also have shared its run directory)."""
        with self.update() as results:
            if any(run_key(r) == run_key(run) for r in results["runs"]):
                print(f"[runner] {self.path} already holds {run_key(run)} from another runner; keeping that one.")
            else:
                results["runs"].append(run)


def _warn_if_flags_changed(recorded: dict, flags: list[str], label: str, out: Path) -> None:
    """A finished run is reused by name; say so when the benchmark now builds other flags for it (e.g. after
    a default or preset changed), since its number then describes the recorded flags, not the current ones."""
    old = recorded.get("flags", [])
    added = [f for f in flags if f not in old]
    # A two-stage run's recorded flags end with its stage-1 checkpoint, which the run itself appended.
    dropped = [f for f in old if f not in flags and not f.startswith("--policy.frozen_encoder_path=")]
    if added or dropped:
        print(
            f"[runner] {out / 'results.json'} holds {label} trained with other flags (now added: {added}, "
            f"dropped: {dropped}); reporting it as recorded. Pass another --out to train it with the current flags."
        )


def _warn_if_dataset_changed(recorded: dict, root: Path, label: str, out: Path) -> None:
    """Like ``_warn_if_flags_changed`` for the demos: a run is reused by (task, variant, seed, steps), so a
    run trained on another demo count or selection (``--episodes``, ``successful_demos_only``) says so."""
    if Path(recorded["dataset"]).name != root.name:
        print(
            f"[runner] {out / 'results.json'} holds {label} trained on {Path(recorded['dataset']).name}, not "
            f"{root.name}; reporting it as recorded. Pass another --out to train it on {root.name}."
        )


def _dataset_root(task: Task, budget: Budget, out: Path) -> Path:
    suffix = "_successes" if budget.successful_demos_only else ""
    return out / "data" / f"{task.name}_{budget.episodes}{suffix}"


def _dataset(task: Task, budget: Budget, out: Path, results: dict) -> Path:
    # Recorded by absolute path: the same --out spelled relative to another directory is the same dataset,
    # not an unrecorded (interrupted) collection to delete and collect again.
    root = _dataset_root(task, budget, out).resolve()
    if root.exists() and str(root) in {str(Path(key).resolve()) for key in results["datasets"]}:
        check_dataset_matches_env(root, task)
        held = json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
        if held == budget.episodes:
            return root
        print(f"[runner] {root} holds {held} of its {budget.episodes} episodes: collecting it again")
    shutil.rmtree(root, ignore_errors=True)
    root, expert_success = collect_dataset(
        task.env_type, root, budget.episodes, seed=0, successes_only=budget.successful_demos_only, **task.env
    )
    results["datasets"][str(root)] = {
        "task": task.name,
        "episodes": budget.episodes,
        "expert_success": expert_success,
        "successes_only": budget.successful_demos_only,
    }
    return root


def check_dataset_matches_env(root: Path, task: Task) -> None:
    """A cached dataset must hold the state and action shapes that the task's env gives now: an env that
    gained observation features since the dataset was collected would otherwise train on the old ones and
    fail (or worse) in ``lerobot-eval``. Images are not compared (the env reports them channel-first)."""
    recorded = json.loads((root / "meta" / "info.json").read_text())["features"]
    wanted = {
        key: tuple(feature.shape)
        for key, feature in env_to_policy_features(make_env_config(task.env_type, **task.env)).items()
        if feature.type is not FeatureType.VISUAL
    }
    stale = {key: (recorded.get(key, {}).get("shape"), list(shape)) for key, shape in wanted.items()
             if tuple(recorded.get(key, {}).get("shape", ())) != shape}
    if stale:
        raise SystemExit(
            f"{root} was collected with other observation or action shapes than the {task.env_type!r} env gives now "
            f"(feature: [recorded, now]: {stale}); its finished runs were measured on them too. "
            "Pass a fresh --out to collect and train anew."
        )


def summarise(
    results: dict, tasks: list[str], steps: int, seeds: tuple[int, ...], variants: dict[str, list[str]] | None = None
) -> list[dict]:
    """One row per (task, variant): mean ± std over the runs measured at ``steps`` with one of ``seeds``
    (so ``--seeds 1`` reports seed 1 even when results.json holds more). Rows follow ``tasks`` and, within a
    task, its ``variants`` (the benchmark's order; a variant not listed comes last, in the order recorded),
    not the order in which side-by-side runners happened to finish."""
    rows = {}
    for r in results["runs"]:
        if r["task"] in tasks and r["steps"] == steps and r["seed"] in seeds:
            rows.setdefault((r["task"], r["variant"]), []).append(r)

    def position(key: tuple[str, str]) -> tuple[int, int]:
        task, variant = key
        names = (variants or {}).get(task, [])
        return tasks.index(task), names.index(variant) if variant in names else len(names)

    summary = []
    for (task, variant), runs in sorted(rows.items(), key=lambda item: position(item[0])):
        mean, std = mean_std([r["success"] for r in runs])
        summary.append(
            {
                "task": task,
                "variant": variant,
                "seeds": [r["seed"] for r in runs],
                "success_mean": round(mean, 3),
                "success_std": round(std, 3),
                "per_seed": [r["success"] for r in runs],
                "eval_episodes": runs[0]["eval_episodes"],
                "train_s_mean": round(sum(r["train_s"] for r in runs) / len(runs), 1),
            }
        )
    return summary


def table(summary: list[dict]) -> str:
    lines = [
        "| task | policy | success (mean ± std) | per seed | eval eps/seed | train s/seed |",
        "|---|---|---|---|---|---|",
    ]
    for row in summary:
        per_seed = ", ".join(f"{s:.2f}" for s in row["per_seed"])
        spread = f"± {row['success_std']:.2f}" if len(row["per_seed"]) > 1 else "(1 seed, no std)"
        lines.append(
            f"| {row['task']} | {row['variant']} | {row['success_mean']:.2f} {spread} | {per_seed} "
            f"| {row['eval_episodes']} | {row['train_s_mean']} |"
        )
    return "\n".join(lines) + "\n"


def bar_plot(summary: list[dict], path: Path, title: str, chance: dict[str, float | None] | None = None) -> None:
    """One panel per task; ``chance`` maps a task to the dashed chance line drawn on its panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[str, list[dict]] = {}  # task -> its rows, in the summary's order
    for row in summary:
        panels.setdefault(row["task"], []).append(row)
    bars = [len(rows) for rows in panels.values()]
    fig, axes = plt.subplots(
        1, len(panels), figsize=(max(5.5, 0.6 + 1.3 * sum(bars)), 5.0), squeeze=False, layout="constrained",
        gridspec_kw={"width_ratios": bars},  # every bar as wide, whatever the panel's number of rows
    )
    for ax, (task, rows) in zip(axes[0], panels.items(), strict=True):
        ax.bar(
            range(len(rows)), [r["success_mean"] for r in rows], yerr=[r["success_std"] for r in rows], capsize=3
        )
        labels = [textwrap.fill(r["variant"], 18) for r in rows]  # the memory-fix rows' names run to 130 characters
        ax.set_xticks(range(len(rows)), labels, fontsize=6)
        ax.set_xlim(-0.6, len(rows) - 0.4)
        task_chance = (chance or {}).get(task)
        if task_chance is not None:
            ax.axhline(task_chance, ls="--", c="k", lw=0.8)
            ax.text(len(rows) - 0.45, task_chance + 0.01, f"chance {task_chance:.2f}", ha="right", va="bottom", fontsize=6)
        ax.set_ylim(0, 1)
        ax.set_title(task, fontsize=9)
    axes[0][0].set_ylabel("success rate")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(results: dict, summary: list[dict], out: Path, title: str) -> str:
    setup = results["setup"]
    budget = setup["budget"]
    text = (
        f"`{setup['command']}`: {budget['episodes']} expert demos per task, {budget['steps']} training steps x batch "
        f"{budget['batch_size']} per run, training seeds {list(budget['seeds'])}, {budget['eval_episodes']} eval "
        f"episodes per run (env seeds {setup['eval_env_seeds']}); {setup['machine']}. Expert success on the demos: "
        + ", ".join(
            f"{d['task']} {d['expert_success']:.2f}" + (" (its successes kept)" if d.get("successes_only") else "")
            for d in results["datasets"].values()
            if d["task"] in {row["task"] for row in summary} and d["episodes"] == budget["episodes"]
            and d.get("successes_only", False) == budget.get("successful_demos_only", False)
        )
        + ".\n\n"
        + table(summary)
    )
    (out / "results.md").write_text(f"# {title}\n\n{text}")
    (out / "summary.json").write_text(json.dumps({"setup": setup, "rows": summary}, indent=2))
    return text


@dataclass(frozen=True)
class Benchmark:
    """Everything a benchmark module declares; :func:`main` runs it from the command line."""

    title: str
    description: str
    default_out: str
    budgets: dict[str, Budget]
    tasks: dict[str, Task]
    variants: dict[str, list[Variant]]
    base_flags: tuple[str, ...]
    chance: float | None = None  # of every task whose own ``Task.chance`` is None
    after_eval: Callable[[Path, Task], dict] | None = None  # see run()
    # ``--stop-at``: (early checkpoint, task, dataset) -> the measurements that screen reports (see screen()).
    screen: Callable[[Path, Task, Path], dict] | None = None
    trainer: str = "lerobot-train"  # default of --trainer
    default_tasks: tuple[str, ...] | None = None  # default of --tasks (None: every task)

    def chances(self) -> dict[str, float | None]:
        """Each task's chance success: the task's own, else the benchmark's."""
        return {name: self.chance if task.chance is None else task.chance for name, task in self.tasks.items()}


def main(benchmark: Benchmark) -> tuple[argparse.Namespace, list[dict]]:
    """Parse the command line, run what is missing, write and print the report. Returns (args, summary)."""
    args = parse_args(
        benchmark.description, benchmark.budgets, benchmark.tasks, benchmark.default_out, benchmark.trainer,
        benchmark.default_tasks,
    )
    if args.stop_at is not None:
        screen(args, benchmark)
        return args, []
    results = run(
        args, benchmark.tasks, benchmark.variants, benchmark.base_flags, benchmark.title, benchmark.after_eval
    )
    tasks = args.tasks.split(",")
    order = {task: [variant.name for variant in benchmark.variants[task]] for task in tasks}
    summary = summarise(results, tasks, args.budget_spec.steps, args.budget_spec.seeds, order)
    print(report(results, summary, args.out, benchmark.title))
    bar_plot(summary, args.out / "success.png", benchmark.title, chance=benchmark.chances())
    print(f"results: {args.out}/results.md, summary.json, success.png")
    return args, summary

