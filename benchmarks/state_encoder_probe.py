"""Can the observation encoder pick the cued cube out of a MIKASA layout it has not seen? Offline, no simulator.

With the cue visible (a ``*_cue_visible`` dataset: the cued colour one-hot in every observation), the direction
from the gripper to the cued cube is a function of one frame. This probe trains the policy's own
``ObservationEncoder`` (the flat state MLP, or the entity encoder with ``state_entities``, its slot embedding
in the attention's keys and values or in the keys only: ``ENCODERS``) plus one linear layer
to regress it, (x, y) of the cued cube minus (x, y) of the gripper (a ``--env.cube_frame=tcp`` dataset's cube
records are that difference already), standardised, from single normalised frames (min-max to [-1, 1] with the
dataset's stats, as the policy's preprocessor does) of the frames after the cubes reappear, and reports the mean
squared error on training episodes and on held-out episodes (every ``--heldout-every``-th episode, whose layouts
training never saw). 1.0 is the error of predicting the mean.

``--policy-path`` (repeatable) also reads the target out of a trained policy's frozen encoder (its EMA weights,
as inference runs them) with a least-squares linear map fitted on the training episodes: whether the policy's
encoder learned to carry the cued cube at all, or its denoiser failed to use it. The checkpoint must come from
this dataset (the inputs are normalised with the dataset's stats, which its preprocessor also uses).

    python benchmarks/state_encoder_probe.py --dataset outputs/bench_mikasa/data/rc9_cue_visible_500
    python benchmarks/state_encoder_probe.py --dataset ... --steps 0 --policy-path RUN/train/checkpoints/last/pretrained_model

Prints a table and writes ``--out``/probe.json and probe.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from checkpoints import load_policy
from lerobot_cli import command_line
from mikasa_memory_probe import cued_colour_column
from torch import Tensor, nn

from lerobot_vpwem.envs.mikasa import CUBE_FEATURES, CUBE_FRAMES
from lerobot_vpwem.nn.encoder import ObservationEncoder
from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig

def load_frames(root: Path, heldout_every: int, train_all_phases: bool = False) -> dict:
    """Normalised inputs (the demo's action among them) and standardised targets of every frame with all cubes
    visible, split by episode, and each frame's cued colour (``cued``). ``train_all_phases``: the training split
    holds every frame of its episodes (cue and empty phases too, as the policy trains; their targets mean
    nothing), the held-out split still the frames with all cubes visible."""
    dataset = LeRobotDataset(root.name, root=root)
    names = {key: dataset.meta.features[key]["names"] for key in (OBS_STATE, OBS_ENV_STATE)}
    n_cubes = len(cued_colour_column(names[OBS_ENV_STATE]))
    cue_columns = [names[OBS_ENV_STATE].index(f"cue_{k}") for k in range(n_cubes) if f"cue_{k}" in names[OBS_ENV_STATE]]
    if len(cue_columns) != n_cubes:
        raise SystemExit(f"{root} has no cue one-hot (cue_0..cue_{n_cubes - 1}): pass a `*_cue_visible` dataset.")
    table = dataset.hf_dataset.with_format("torch")[:]  # every frame, column -> tensor
    raw = {key: table[key].float() for key in (OBS_STATE, OBS_ENV_STATE, ACTION)}  # (F, d)
    env = raw[OBS_ENV_STATE]
    cubes = env[:, : n_cubes * len(CUBE_FEATURES)].unflatten(1, (n_cubes, len(CUBE_FEATURES)))  # (F, n, 4)
    cued = env[:, cue_columns].argmax(1)  # (F,)
    target = cubes[torch.arange(len(env)), cued, :2]  # (F, 2)
    if names[OBS_ENV_STATE][0] == f"cube0_{CUBE_FRAMES['world'][0]}":  # world frame (else already cube - TCP)
        target = target - raw[OBS_STATE][:, [names[OBS_STATE].index("tcp_x"), names[OBS_STATE].index("tcp_y")]]
    keep = cubes[:, :, 3].amin(1) > 0.5  # the manipulation phase: every cube is back
    heldout = table["episode_index"] % heldout_every == 0
    inputs = {}
    for key, value in raw.items():
        low, high = (torch.tensor(dataset.meta.stats[key][s], dtype=torch.float32) for s in ("min", "max"))
        inputs[key] = (value - low) / (high - low).clamp(min=1e-8) * 2 - 1
    mean, std = target[keep & ~heldout].mean(0), target[keep & ~heldout].std(0)
    split = {"train": ~heldout if train_all_phases else keep & ~heldout, "heldout": keep & heldout}
    return {
        "features": {key: value.shape[1] for key, value in raw.items()},
        "n_cubes": n_cubes,
        "cued": {name: cued[mask] for name, mask in split.items()},
        **{
            name: ({key: value[mask] for key, value in inputs.items()}, (target[mask] - mean) / std)
            for name, mask in split.items()
        },
    }


# encoder name -> how it reads the state (None: the flat MLP; else `state_entity_slots`)
ENCODERS = {
    "flat MLP": None,
    "entity state (slot in keys and values)": "keys_values",
    "entity state (slot in keys)": "keys",
}


def make_model(features: dict[str, int], n_cubes: int, entity_slots: str | None, dim: int) -> nn.Module:
    entities = entity_slots is not None
    config = VpwemConfig(
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (features[OBS_STATE],)),
            OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (features[OBS_ENV_STATE],)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (4,))},
        device="cpu",
        dim_model=dim,
        state_entities=n_cubes if entities else 0,
        state_entity_size=len(CUBE_FEATURES) if entities else 0,
        **({"state_entity_slots": entity_slots} if entities else {}),
    )
    return nn.Sequential(ObservationEncoder(config), nn.Linear(dim, 2))  # frames -> (N, D) -> (N, 2)


def mse(model: nn.Module, split: tuple[dict, Tensor]) -> float:
    inputs, target = split
    with torch.no_grad():
        return float(((model(inputs) - target) ** 2).mean())


def fit(frames: dict, encoder: str, seed: int, args) -> dict:
    torch.manual_seed(seed)
    model = make_model(frames["features"], frames["n_cubes"], ENCODERS[encoder], args.dim)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    inputs, target = frames["train"]
    curve = []
    for step in range(1, args.steps + 1):
        rows = torch.randint(len(target), (args.batch_size,))
        loss = ((model({key: value[rows] for key, value in inputs.items()}) - target[rows]) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % args.eval_every == 0 or step == args.steps:
            curve.append({"step": step, "train": mse(model, frames["train"]), "heldout": mse(model, frames["heldout"])})
    return {"encoder": encoder, "seed": seed, "curve": curve, **curve[-1]}


def linear_readout(frames: dict, encoder: nn.Module) -> dict:
    """Least-squares linear map (with bias) from the frozen encoder's embeddings of the training frames to the
    target; its MSE on training and held-out frames.

    Embeddings are often rank-deficient (dead units, features that sum to the constant): the fit is the SVD's
    minimum-norm solution in float64, so a direction the training frames do not determine gets no weight
    rather than one of ~1/eps that turns float32 rounding of held-out frames into error."""
    with torch.no_grad():
        # (F, D + 1): the embedding and a constant
        features = {
            name: nn.functional.pad(encoder(frames[name][0]).double(), (0, 1), value=1.0)
            for name in ("train", "heldout")
        }
        targets = {name: frames[name][1].double() for name in features}
        weights = torch.linalg.lstsq(features["train"], targets["train"], driver="gelsd").solution  # (D + 1, 2)
        return {name: float(((features[name] @ weights - targets[name]) ** 2).mean()) for name in features}


def markdown(runs: list[dict], frames: dict, args, command: str) -> str:
    lines = [
        f"`{command}`: {len(frames['train'][1])} training / {len(frames['heldout'][1])} held-out frames "
        f"({frames['n_cubes']} cubes), {args.steps} steps x batch {args.batch_size}, width {args.dim}. "
        "MSE of the standardised (cued cube - gripper) (x, y); 1.0 = predicting the mean.",
        "",
        "| encoder | held-out MSE (mean ± std) | per seed (held-out) | per seed (train) |",
        "|---|---|---|---|",
    ]
    for encoder in dict.fromkeys(run["encoder"] for run in runs):
        rows = [run for run in runs if run["encoder"] == encoder]
        heldout = [run["heldout"] for run in rows]
        spread = f" ± {statistics.stdev(heldout):.3f}" if len(heldout) > 1 else ""
        lines.append(
            f"| {encoder} | {statistics.mean(heldout):.3f}{spread} | "
            f"{', '.join(f'{h:.3f}' for h in heldout)} | {', '.join(f'{run['train']:.3f}' for run in rows)} |"
        )
    return "\n".join(lines) + "\n"


def readout_markdown(readouts: list[dict]) -> str:
    lines = [
        "",
        "A trained policy's frozen encoder (EMA weights), least-squares linear read-out fitted on the training frames:",
        "",
        "| policy | held-out MSE | training MSE |",
        "|---|---|---|",
    ]
    lines += [f"| `{r['policy']}` | {r['heldout']:.3f} | {r['train']:.3f} |" for r in readouts]
    return "\n".join(lines) + "\n"


def probe_parser(description: str, steps: int, seeds: str, eval_every: int, out: str) -> argparse.ArgumentParser:
    """The arguments the offline probes of a ``*_cue_visible`` dataset share, with this probe's defaults."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, required=True, help="a MIKASA `*_cue_visible` dataset folder")
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--dim", type=int, default=128, help="dim_model (the MIKASA benchmark's width)")
    parser.add_argument("--seeds", default=seeds)
    parser.add_argument("--eval-every", type=int, default=eval_every)
    parser.add_argument("--heldout-every", type=int, default=5, help="every k-th episode is held out")
    parser.add_argument(
        "--policy-path", type=Path, action="append", default=[], help="a pretrained_model folder trained on --dataset"
    )
    parser.add_argument("--out", type=Path, default=Path(out))
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__, steps=4000, seeds="1,2,3", eval_every=1000, out="outputs/state_encoder_probe")
    parser.add_argument("--encoders", default=",".join(ENCODERS), help=f"comma-separated, of {list(ENCODERS)}")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.encoders.split(",")) - set(ENCODERS))
    if unknown:
        parser.error(f"unknown --encoders {unknown}; choose from {list(ENCODERS)}")
    torch.set_num_threads(1)
    frames = load_frames(args.dataset, args.heldout_every)
    seeds = list(map(int, args.seeds.split(","))) if args.steps > 0 else []
    runs = [fit(frames, encoder, seed, args) for encoder in args.encoders.split(",") for seed in seeds]
    readouts = []
    for path in args.policy_path:
        policy, _, _ = load_policy(path)
        readouts.append({"policy": str(path), **linear_readout(frames, policy.inference_model.encoder)})
    command = command_line(["benchmarks/state_encoder_probe.py", *(sys.argv[1:] if argv is None else argv)])
    table = (markdown(runs, frames, args, command) if runs else f"`{command}`\n") + (
        readout_markdown(readouts) if readouts else ""
    )
    write_report(args.out, table, {"command": command, "runs": runs, "readouts": readouts})


def write_report(out: Path, table: str, record: dict) -> None:
    """Print a probe's table and write it (``probe.md``) and its record (``probe.json``) to ``out``."""
    print(table)
    out.mkdir(parents=True, exist_ok=True)
    (out / "probe.json").write_text(json.dumps(record, indent=1))
    (out / "probe.md").write_text(table)


if __name__ == "__main__":
    main()
