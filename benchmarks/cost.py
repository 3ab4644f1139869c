"""Training and inference cost on ALOHA-shaped data (the analogue of the paper's Table II), on this machine.

Dataset: the synthetic ALOHA / AgileX layout (``lerobot_vpwem.data.synthetic_aloha``): 3 video cameras, 14-D
state and action, 50 fps, episodes of 150 and of 1500 frames. Rows:

* ``DP L=2/8/32/128``: the memory-off policy (same encoder and denoiser) with an L-frame window;
* ``DP-VPWEM end-to-end``: whole-episode history through LeRobot's delta windows (r = 20), encoder trained;
* ``DP-VPWEM two-stage``: stage 2 on the embedding store of a frozen stage-1 encoder (whole episodes, r = 20),
  at 150- and 1500-frame episodes, through stock ``lerobot-train`` and through ``lerobot-vpwem-train``;
* both with the paper's memory recipe (``PAPER_MEMORY_FLAGS``) and, as ``default recipe`` rows, with
  DP-VPWEM's defaults (write gate, BPTT through 20 pushes, memory fusion; end to end also the encoder gradient
  through the memory and the observation reconstruction loss).

Columns: parameters, trainable parameters, peak RSS of the training process, s/step (LeRobot's ``data_s`` +
``updt_s``, one loader-free process so they add up), the store's build time, and inference seconds per
decision at episode steps 10, 100 and 1000 (batch 1, raw frames, ``select_action``).

    python benchmarks/cost.py                      # default sizes (48x64 images, batch 8, D = 128)
    python benchmarks/cost.py --image 96x128 --steps 8

Writes ``--out`` (default ``outputs/bench_cost``): results.json, results.md and cost.png.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from train_speed import step_times

from lerobot_cli import BIN, command_line, machine
from presets import PAPER_MEMORY_FLAGS, RECIPE_ENCODER, RECIPE_MEMORY_PATH

RATIO = 20
BASE = (
    "--policy.dim_model=128",
    "--policy.denoiser_layers=4",
    "--policy.num_train_timesteps=50",
    "--policy.n_action_steps=8",
    f"--policy.subsample_ratio={RATIO}",
    *PAPER_MEMORY_FLAGS,
)
MEMORY_OFF = ("--policy.use_episodic_memory=false",)


def rows(frames_long: int, frames_short: int) -> list[dict]:
    dp = [
        {"name": f"DP L={n}", "data": frames_long, "flags": (*MEMORY_OFF, f"--policy.n_obs_steps={n}")}
        for n in (2, 8, 32, 128)
    ]
    # Cheapest first, so that an interrupted run (results.json resumes) has the headline ratios.
    return [
        *dp[:3],
        {"name": f"DP-VPWEM two-stage ({frames_short}-frame episodes)", "data": frames_short, "stage2": True},
        {"name": "DP-VPWEM two-stage", "data": frames_long, "stage2": True},
        {"name": "DP-VPWEM two-stage, lerobot-vpwem-train", "data": frames_long, "stage2": True, "entry": "lerobot-vpwem-train"},
        # The paper's recipe above; DP-VPWEM's defaults (gate, BPTT 20, fusion; end to end also the encoder
        # gradient through the memory and the reconstruction loss) here.
        {"name": "DP-VPWEM two-stage, default recipe", "data": frames_long, "stage2": True, "flags": RECIPE_MEMORY_PATH},
        dp[3],
        {"name": "DP-VPWEM end-to-end", "data": frames_long, "flags": (f"--policy.max_history_frames={frames_long}",), "slow": True},
        {
            "name": "DP-VPWEM end-to-end, default recipe",
            "data": frames_long,
            "flags": (f"--policy.max_history_frames={frames_long}", *RECIPE_MEMORY_PATH, *RECIPE_ENCODER),
            "slow": True,
        },
    ]


def peak_rss_of(command: list[str], log: Path) -> tuple[float, float]:
    """Run ``command`` (logged) in a fresh child; returns (wall seconds, peak RSS in MiB of that child)."""
    code = (
        "import resource, subprocess, sys\n"
        f"with open({str(log)!r}, 'w') as f: rc = subprocess.run(sys.argv[1:], stdout=f, stderr=subprocess.STDOUT).returncode\n"
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
        "sys.exit(rc)\n"
    )
    start = time.time()
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run([sys.executable, "-c", code, *command], capture_output=True, text=True, env=env)
    if result.returncode != 0:
        raise SystemExit(f"failed: {' '.join(command)}\n" + "\n".join(log.read_text().splitlines()[-30:]))
    return time.time() - start, int(result.stdout.strip().splitlines()[-1]) / 1024


INFERENCE_ROWS = ("DP L=2", "DP-VPWEM two-stage")  # same encoder and denoiser, with and without memory
INFERENCE_STEPS = (10, 100, 1000)


def random_frame(policy) -> dict:
    """One raw frame (batch 1) of every input the policy reads: latency does not depend on the values."""
    return {key: torch.rand(1, *ft.shape) for key, ft in policy.config.input_features.items()}


def paired_inference_latency(checkpoints: dict[str, Path], steps: tuple[int, ...] = INFERENCE_STEPS) -> dict:
    """Seconds per decision (a select_action call that denoises) at the given episode steps, batch 1, raw
    frames. The policies run interleaved, one call each per env step, so machine noise hits them alike."""
    from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

    policies = {name: VpwemPolicy.from_pretrained(path).eval() for name, path in checkpoints.items()}
    frames = {name: random_frame(policy) for name, policy in policies.items()}
    times = {name: {} for name in policies}
    with torch.inference_mode():
        for name, policy in policies.items():  # warm-up (first calls allocate and pick kernels), then fresh episodes
            for _ in range(4 * policy.config.n_action_steps):
                policy.select_action(frames[name])
            policy.reset()
        for t in range(max(steps) + 16):
            for name, policy in policies.items():
                start = time.perf_counter()
                policy.select_action(frames[name])
                if t % policy.config.n_action_steps == 0:
                    times[name][t] = time.perf_counter() - start
    out = {}
    for name, policy in policies.items():
        window = 2 * policy.config.n_action_steps
        out[name] = {str(s): round(statistics.median(v for t, v in times[name].items() if abs(t - s) <= window), 4) for s in steps}
    return out


def episode_age_latency(checkpoint: Path, old_step: int = 1000, decisions: int = 20) -> dict:
    """Seconds per decision of one checkpoint at episode step ~10 and at ~``old_step``, measured interleaved
    on two instances (a young one reset every few decisions, an old one advanced to ``old_step`` first), so
    the ratio is free of the machine's drift over the run."""
    from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

    young, old = (VpwemPolicy.from_pretrained(checkpoint).eval() for _ in range(2))
    frame = random_frame(young)
    period = young.config.n_action_steps
    times = {"young": [], "old": []}
    with torch.inference_mode():
        for _ in range(old_step):
            old.select_action(frame)
        while len(times["old"]) < decisions:
            young.reset()
            for t in range(3 * period):  # decisions at steps 0, period, 2 * period: around step 10
                for name, policy in (("young", young), ("old", old)):
                    start = time.perf_counter()
                    policy.select_action(frame)
                    if t % period == 0 and t > 0:
                        times[name].append(time.perf_counter() - start)
    young_s, old_s = statistics.median(times["young"]), statistics.median(times["old"])
    return {"young_s": round(young_s, 4), "old_s": round(old_s, 4), "old_step": old_step, "ratio": round(old_s / young_s, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", default="48x64")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--frames", default="150,1500", help="short,long episode lengths")
    parser.add_argument("--steps", type=int, default=6, help="training steps per row (first log window skipped)")
    parser.add_argument("--slow-steps", type=int, default=4, help="steps for the end-to-end row")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_cost"))
    parser.add_argument("--report-only", action="store_true", help="write the report of the rows measured so far")
    args = parser.parse_args()
    height, width = (int(v) for v in args.image.split("x"))
    short, long_ = (int(v) for v in args.frames.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    if args.report_only:
        return report(results, args, machine())

    from lerobot_vpwem.data.synthetic_aloha import make_synthetic_aloha

    data = {}
    for frames in (short, long_):
        root = args.out / "data" / f"aloha_{frames}_{height}x{width}"
        if not (root / "meta" / "info.json").exists():
            shutil.rmtree(root, ignore_errors=True)
            make_synthetic_aloha(root, args.episodes, frames, cameras=3, image_shape=(height, width), video=True)
        data[frames] = root

    def train(name: str, entry: str, root: Path, steps: int, flags: tuple[str, ...]) -> dict:
        out = args.out / "runs" / name.replace(" ", "_").replace(",", "").replace("(", "").replace(")", "").replace("=", "")
        shutil.rmtree(out, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        command = [
            str(BIN / entry), "--policy.type=vpwem", f"--dataset.repo_id=local/{root.name}", f"--dataset.root={root}",
            f"--output_dir={out}", f"--steps={steps}", f"--batch_size={args.batch_size}", f"--save_freq={steps}",
            f"--log_freq={max(steps // 3, 1)}", "--num_workers=0", "--seed=1", "--policy.device=cpu",
            f"--policy.embedding_store_dir={args.out / 'store'}", *BASE, *flags,
        ]
        wall, rss = peak_rss_of(command, out.with_suffix(".log"))
        return {"command": " ".join(command), "wall_s": round(wall, 1), "peak_rss_mib": round(rss), **step_times(out.with_suffix(".log")),
                "checkpoint": str(out / "checkpoints" / "last" / "pretrained_model")}

    stage1 = {}
    for frames, root in data.items():  # a stage-1 checkpoint per dataset (2 steps: cost, not quality)
        stage1[frames] = train(f"stage1_{frames}", "lerobot-train", root, 2, MEMORY_OFF)["checkpoint"]

    for row in rows(long_, short):
        if row["name"] in results:
            continue
        flags = tuple(row.get("flags", ()))
        if row.get("stage2"):
            flags = (*flags, f"--policy.frozen_encoder_path={stage1[row['data']]}")
            store_s = build_store(stage1[row["data"]], data[row["data"]], args.out / "store", args.batch_size)
        steps = args.slow_steps if row.get("slow") else args.steps
        measured = train(row["name"], row.get("entry", "lerobot-train"), data[row["data"]], steps, flags)
        measured["store_build_s"] = store_s if row.get("stage2") else None
        from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

        policy = VpwemPolicy.from_pretrained(measured["checkpoint"])
        measured["params"] = sum(p.numel() for p in policy.model.parameters())
        measured["trainable_params"] = sum(p.numel() for p in policy.trainable_parameters())
        results[row["name"]] = {**row, **measured}
        results_path.write_text(json.dumps(results, indent=2, default=str))
    if all(name in results for name in INFERENCE_ROWS) and not results[INFERENCE_ROWS[0]].get("inference_s"):
        latency = paired_inference_latency({name: Path(results[name]["checkpoint"]) for name in INFERENCE_ROWS})
        for name, values in latency.items():
            results[name]["inference_s"] = values
        results[INFERENCE_ROWS[1]]["episode_age"] = episode_age_latency(Path(results[INFERENCE_ROWS[1]]["checkpoint"]))
        results_path.write_text(json.dumps(results, indent=2, default=str))
    report(results, args, machine())


def build_store(stage1: str, root: Path, store_dir: Path, batch_size: int) -> float | None:
    """Build (or find) the store of ``root`` for the stage-1 encoder, in-process; returns its build seconds
    (None when it already existed)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig
    from lerobot_vpwem.policies.vpwem.modeling_vpwem import VpwemPolicy

    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    features = dataset_to_policy_features(meta.features)
    stage1_config = VpwemConfig.from_pretrained(stage1)
    fields = {k: getattr(stage1_config, k) for k in ("dim_model", "denoiser_layers", "num_train_timesteps", "n_action_steps", "subsample_ratio")}
    config = VpwemConfig(
        input_features={k: v for k, v in features.items() if k != "action"}, output_features={"action": features["action"]},
        device="cpu", frozen_encoder_path=stage1, embedding_store_dir=str(store_dir), **fields,
    )
    policy = VpwemPolicy(config, dataset_meta=meta)
    existing = set(store_dir.glob("*/embeddings.npy")) if store_dir.exists() else set()
    start = time.time()
    store = policy.embedding_store()
    return None if store.directory / "embeddings.npy" in existing else round(time.time() - start, 1)


def report(results: dict, args, hardware: str) -> None:
    base = results.get("DP L=2")
    lines = [
        f"`{command_line(sys.argv)}`: synthetic ALOHA layout, 3 video cameras at {args.image}, 14-D, 50 fps, "
        f"{args.episodes} episodes per length, batch {args.batch_size}, D = 128, denoiser depth 4, r = {RATIO}, one "
        f"process (no loader workers); {hardware}. Ratios are against DP L=2 in the same run.",
        "",
        "| row | episode frames | params (trainable) | peak RSS MiB (x DP L=2) | data_s + updt_s = s/step (x DP L=2) | store build s | inference s/decision at step 10 / 100 / 1000 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        step = r["data_s"] + r["updt_s"]
        ratio_step = step / (base["data_s"] + base["updt_s"]) if base else float("nan")
        ratio_rss = r["peak_rss_mib"] / base["peak_rss_mib"] if base else float("nan")
        inference = " / ".join(f"{v:.3f}" for v in r["inference_s"].values()) if r.get("inference_s") else "-"
        store = f"{r['store_build_s']:.1f}" if r.get("store_build_s") else "-"
        lines.append(
            f"| {name} | {r['data']} | {r['params'] / 1e6:.2f}M ({r['trainable_params'] / 1e6:.2f}M) | {r['peak_rss_mib']} "
            f"({ratio_rss:.2f}x) | {r['data_s']:.3f} + {r['updt_s']:.3f} = {step:.3f} ({ratio_step:.2f}x) | {store} | {inference} |"
        )
    for name, r in results.items():
        if r.get("episode_age"):
            age = r["episode_age"]
            lines += ["", f"{name}, one decision at episode step ~{age['old_step']} vs ~10, the same checkpoint on two "
                      f"instances interleaved (drift-free): {age['old_s']:.3f} s vs {age['young_s']:.3f} s = {age['ratio']:.2f}x."]
    text = "\n".join(lines)
    (args.out / "results.md").write_text(text + "\n")
    print(text)
    plot(results, args.out / "cost.png")


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, (label, value) in zip(axes, (("s/step", lambda r: r["data_s"] + r["updt_s"]), ("peak RSS (MiB)", lambda r: r["peak_rss_mib"])), strict=True):
        ax.barh(names, [value(results[n]) for n in names])
        ax.set_xlabel(label)
        ax.invert_yaxis()
    axes[1].set_yticklabels([])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
