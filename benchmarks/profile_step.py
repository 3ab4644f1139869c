"""Where a VPWEM training step's time goes: data, encoder, compressor, denoiser, backward, optimiser + EMA.

The step is LeRobot's: the dataset, policy, processors, optimiser and scheduler come from LeRobot's factories
with the same ``--policy.*`` / ``--dataset.*`` flags as ``lerobot-train``, the batch from its
``EpisodeAwareSampler``, and the update is ``lerobot_train.update_policy``. The step runs under
``torch.profiler``; the policy's own regions (``record_function("vpwem.*")``: window encoder, memory-frame
encoder, compressor prefix and last pass, denoiser) are summed per step, and the rest of the forward, the
backward, clipping, the optimiser step and the EMA update are what ``update_policy`` spends besides them.

    python benchmarks/profile_step.py --config mikasa_stock            # presets: see CONFIGS
    python benchmarks/profile_step.py --config aloha_end_to_end --steps 3
    python benchmarks/profile_step.py --in-memory --config mikasa_stock  # batches from InMemoryLeRobotDataset
    python benchmarks/profile_step.py --config mikasa_stock --flags "--policy.compressor_bptt_pushes=20"
    python benchmarks/profile_step.py --in-memory --results outputs/bench_long_square_abs/results.json \
        --run "lhsq_absolute/DP-VPWEM"                                   # a run a benchmark recorded

Prints a table and writes ``--out`` (default ``outputs/profile_step``)/<``--name``, default the config>.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import statistics
import sys
import time
from pathlib import Path

import draccus
import torch
from torch.profiler import ProfilerActivity, profile

import cost
import train_speed
from runner import ResultsFile, _dataset

from lerobot_vpwem.data.in_memory import InMemoryLeRobotDataset
from lerobot_cli import command_line, machine

REGIONS = (
    "vpwem.encode_window",
    "vpwem.encode_memory_frames",
    "vpwem.compressor_prefix",
    "vpwem.compressor_bptt_pushes",
    "vpwem.compressor_last_pass",
    "vpwem.denoiser",
)


def preset(name: str, out: Path) -> tuple[list[str], int]:
    """lerobot-train flags (dataset + policy) and batch size of a preset configuration."""
    if name in train_speed.CONFIGS:
        task, budget, base = train_speed.CONFIGS[name]
        with ResultsFile(out).update() as results:  # reuses the demos it collected before, as the runner does
            dataset = _dataset(task, budget, out, results)
        return [f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}", *base, *task.policy_flags], budget.batch_size
    if name == "aloha_end_to_end":
        from lerobot_vpwem.data.synthetic_aloha import make_synthetic_aloha

        root = out / "data" / "aloha_1500_48x64"
        if not (root / "meta" / "info.json").exists():
            make_synthetic_aloha(root, 3, 1500, cameras=3, image_shape=(48, 64))
        return [f"--dataset.repo_id=local/{root.name}", f"--dataset.root={root}", *cost.BASE, "--policy.max_history_frames=1500"], 8
    raise SystemExit(f"unknown --config {name!r}; presets: {[*train_speed.CONFIGS, 'aloha_end_to_end']}")


def recorded_run(results: Path, run: str) -> tuple[list[str], int]:
    """lerobot-train flags (policy type, dataset, policy) and batch size of the run ``TASK/VARIANT`` (or
    ``TASK/VARIANT@STEPS`` when it was trained for several step counts) a benchmark's ``results.json`` recorded;
    its seeds share them."""
    spec, _, steps = run.partition("@")
    task, _, variant = spec.partition("/")
    recorded = json.loads(results.read_text())["runs"]
    runs = [r for r in recorded if r["task"] == task and r["variant"] == variant and (not steps or str(r["steps"]) == steps)]
    if not runs:
        names = sorted({f"{r['task']}/{r['variant']}@{r['steps']}" for r in recorded})
        raise SystemExit(f"{results} records no run {run!r}; pass --run as one of {names} (@STEPS may be left out)")
    setups = {(r["policy_type"], r["dataset"], tuple(r["flags"]), r["batch_size"]) for r in runs}
    if len(setups) > 1:
        raise SystemExit(f"{run!r} matches runs of other setups (steps {sorted({r['steps'] for r in runs})}): add @STEPS")
    policy_type, dataset, flags, batch_size = setups.pop()
    return [f"--policy.type={policy_type}", f"--dataset.repo_id=local/{Path(dataset).name}", f"--dataset.root={dataset}",
            *flags], batch_size


def main() -> None:
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets import EpisodeAwareSampler
    from lerobot.datasets.factory import make_dataset
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="mikasa_stock")
    parser.add_argument("--results", type=Path, help="a benchmark's results.json: profile one of its runs, not a preset")
    parser.add_argument("--run", help="TASK/VARIANT[@STEPS] of the --results run to profile")
    parser.add_argument("--steps", type=int, default=10, help="profiled steps (after 2 warm-up steps)")
    parser.add_argument("--in-memory", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/profile_step"))
    parser.add_argument("--flags", default="", help="lerobot-train flags added after the preset's (later ones win)")
    parser.add_argument("--name", help="file stem of the outputs (default: the config, with _in_memory)")
    parser.add_argument("--top", type=int, default=0, help="also print the N operators with most self CPU time")
    args = parser.parse_args()
    register_third_party_plugins()
    if (args.results is None) != (args.run is None):
        raise SystemExit("--results and --run go together: the results.json and the TASK/VARIANT of one of its runs")
    if args.results:
        flags, batch_size = recorded_run(args.results, args.run)
    else:
        flags, batch_size = preset(args.config, args.out)
        flags = ["--policy.type=vpwem", *flags]
    flags = [*flags, *shlex.split(args.flags)]
    cfg = draccus.parse(
        TrainPipelineConfig,
        args=["--policy.device=cpu", "--policy.push_to_hub=false", f"--batch_size={batch_size}",
              f"--output_dir={args.out / 'run'}", *flags],
    )
    cfg.validate()
    torch.manual_seed(1)
    dataset = make_dataset(cfg)
    source = InMemoryLeRobotDataset(dataset) if args.in_memory else dataset
    policy = make_policy(cfg.policy, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, scheduler = make_optimizer_and_scheduler(cfg, policy)
    sampler = EpisodeAwareSampler(dataset.meta.episodes["dataset_from_index"], dataset.meta.episodes["dataset_to_index"],
                                  drop_n_last_frames=0, shuffle=True, seed=1)
    loader = iter(torch.utils.data.DataLoader(source, batch_size=batch_size, sampler=sampler, num_workers=0))
    from accelerate import Accelerator

    accelerator = Accelerator(cpu=True)
    meters = {k: AverageMeter(k, ":.3f") for k in ("loss", "grad_norm", "lr", "update_s", "dataloading_s")}
    tracker = MetricsTracker(batch_size, dataset.num_frames, dataset.num_episodes, meters)
    rows = []
    for step in range(args.steps + 2):
        start = time.perf_counter()
        batch = next(loader)
        for key in dataset.meta.camera_keys:
            if key in batch and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].float() / 255.0
        batch = preprocessor(batch)
        data_s = time.perf_counter() - start
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            start = time.perf_counter()
            update_policy(tracker, policy, batch, optimizer, cfg.optimizer.grad_clip_norm, accelerator, scheduler)
            update_s = time.perf_counter() - start
        if step < 2:
            continue
        regions = {e.key: e.cpu_time_total / 1e6 for e in prof.key_averages() if e.key in REGIONS}
        rows.append({"data_s": data_s, "update_s": update_s, **{r: regions.get(r, 0.0) for r in REGIONS}})
    mean = {k: statistics.fmean(r[k] for r in rows) for k in rows[0]}
    forward_regions = sum(mean[r] for r in REGIONS)
    mean["backward + optimiser + EMA + rest"] = mean["update_s"] - forward_regions
    total = mean["data_s"] + mean["update_s"]
    order = ["data_s", *REGIONS, "backward + optimiser + EMA + rest"]
    lines = [
        f"`{command_line(['benchmarks/profile_step.py', *sys.argv[1:]])}`: batch {batch_size}, mean over {len(rows)} "
        f"profiled steps (profiler overhead included); {machine()}.",
        "",
        "| part of the step | s/step | share |",
        "|---|---|---|",
        *(f"| {name.removeprefix('vpwem.')} | {mean[name]:.4f} | {mean[name] / total:.0%} |" for name in order),
        f"| total | {total:.4f} | 100% |",
    ]
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    config = args.run or args.config
    slug = args.name or re.sub(r"[^A-Za-z0-9]+", "_", config).strip("_").lower() + ("_in_memory" if args.in_memory else "")
    (args.out / f"{slug}.md").write_text(text + "\n")
    (args.out / f"{slug}.json").write_text(json.dumps({"config": config, "flags": flags, "mean": mean, "steps": rows}, indent=1))
    print(text)
    if args.top:  # the last profiled step's operators: what the regions above spend their time on
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top))


if __name__ == "__main__":
    main()
