"""Which training signal teaches the entity state encoder to read the cued cube? Offline, no simulator.

On MIKASA RememberColor9 with the cue visible, the policy's entity state encoder (``--policy.state_entities``)
never learned to attend to the cued cube (its attention settled on fixed slots), though the same encoder picks it
within 2000 steps when it regresses the cube's direction (``state_encoder_probe.py``). This probe trains the same
encoder on the demos' own actions, from single frames of a ``*_cue_visible`` dataset (the frames after the cubes
reappear; one episode in ``--heldout-every`` held out), under each ``OBJECTIVES`` entry:

- ``regression``: one linear layer regresses the (normalised) action;
- ``diffusion (MLP denoiser)``: the benchmark's diffusion loss (DDPM, 50 steps, squared-cosine schedule, predicting
  the clean action) through an MLP of [frame embedding, noisy action, step embedding];
- ``diffusion (transformer denoiser)``: the same loss through the policy's own ``CausalTransformerDenoiser`` (one
  frame token, one action token), which reads the frame by cross-attention only, beside the step token;
- ``diffusion (transformer denoiser + frame-conditioned actions)``: the same with ``frame_conditioned_actions``
  (the frame's condition token also added to the action token's input).

``--phases all`` trains on every frame of the training episodes (the cue and empty phases too, as the policy
does) and ``--optimizer policy`` with the policy's optimiser (AdamW, weight decay 1e-2, gradient clipping at 10,
cosine schedule after 100 warm-up steps) instead of Adam at a constant rate: the differences from the policy's
training that remain.

It reports, on the held-out frames, the attention of the encoder's best head (the one that reads the cued cube
most) on the cued cube: its mean weight and how often it is the head's argmax (uniform: 1 / cubes).

``--policy-path`` (repeatable) scores a trained policy's entity encoder (EMA weights) the same way on the same
held-out frames: what the benchmark's training taught it. The checkpoint must come from this dataset.

    python benchmarks/cue_attention_probe.py --dataset outputs/bench_mikasa/data/rc9_cue_visible_500
    python benchmarks/cue_attention_probe.py --dataset ... --objectives "" --policy-path RUN/train/checkpoints/002000/pretrained_model

Prints a table and writes ``--out``/probe.json and probe.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from diffusers import DDPMScheduler
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from checkpoints import load_policy
from lerobot_cli import command_line
from mikasa_memory_probe import attention_on_cued
from state_encoder_probe import load_frames, make_model, probe_parser, write_report
from torch import Tensor, nn

from lerobot_vpwem.nn.denoiser import CausalTransformerDenoiser
from lerobot_vpwem.policies.vpwem.configuration_vpwem import VpwemConfig

OBJECTIVES = (
    "regression",
    "diffusion (MLP denoiser)",
    "diffusion (transformer denoiser)",
    "diffusion (transformer denoiser + frame-conditioned actions)",
)
DIFFUSION_STEPS = 50  # the MIKASA benchmark's num_train_timesteps (VpwemConfig's default)


class ActionHead(nn.Module):
    """What turns a frame embedding (N, D) into the objective's loss against the clean action (N, A)."""

    def __init__(self, objective: str, dim: int, action_dim: int, layers: int):
        super().__init__()
        self.objective = objective
        if objective == "regression":
            self.head = nn.Linear(dim, action_dim)
            return
        self.alphas_cumprod = DDPMScheduler(
            num_train_timesteps=DIFFUSION_STEPS, beta_schedule="squaredcos_cap_v2"
        ).alphas_cumprod.float()
        if objective == "diffusion (MLP denoiser)":
            self.step_embedding = DiffusionSinusoidalPosEmb(dim)
            self.head = nn.Sequential(
                nn.Linear(2 * dim + action_dim, 2 * dim), nn.Mish(), nn.Linear(2 * dim, 2 * dim), nn.Mish(),
                nn.Linear(2 * dim, action_dim),
            )
        else:
            self.head = CausalTransformerDenoiser(
                action_dim, n_action_tokens=1, n_obs_tokens=1, n_memory_tokens=0, dim=dim, n_layers=layers,
                heads=4, dropout=0.0, attn_dropout=0.0,
                frame_conditioned_actions=objective.endswith("+ frame-conditioned actions)"),
            )

    def loss(self, frames: Tensor, actions: Tensor) -> Tensor:
        """frames (N, D) embeddings, actions (N, A) normalised. Returns the mean squared error."""
        if self.objective == "regression":
            return ((self.head(frames) - actions) ** 2).mean()
        steps = torch.randint(0, DIFFUSION_STEPS, (len(actions),))
        keep = self.alphas_cumprod[steps][:, None]  # (N, 1)
        noisy = keep.sqrt() * actions + (1 - keep).sqrt() * torch.randn_like(actions)
        if isinstance(self.head, CausalTransformerDenoiser):
            condition = self.head.encode_condition(frames[:, None], None)  # (N, 1, D)
            predicted = self.head(noisy[:, None], steps, condition)[:, 0]
        else:
            predicted = self.head(torch.cat([frames, noisy, self.step_embedding(steps.float())], dim=-1))
        return ((predicted - actions) ** 2).mean()


def encoder_attention_on_cued(encoder: nn.Module, inputs: dict, cued: Tensor) -> dict:
    """The entity encoder's best head on frames ``inputs`` whose cued cube is ``cued`` (F,)."""
    with torch.no_grad():
        weights = encoder.entity_state.attention_weights(inputs[OBS_STATE], inputs[OBS_ENV_STATE])  # (F, H, E)
    return attention_on_cued(weights, cued)


def fit(frames: dict, objective: str, seed: int, args) -> dict:
    torch.manual_seed(seed)
    encoder = make_model(frames["features"], frames["n_cubes"], "keys", args.dim)[0]
    head = ActionHead(objective, args.dim, frames["features"][ACTION], args.denoiser_layers)
    parameters = [*encoder.parameters(), *head.parameters()]
    if args.optimizer == "policy":  # the policy's own presets (what lerobot-train builds), at the benchmark's warm-up
        config = VpwemConfig(device="cpu", optimizer_lr=args.lr, scheduler_warmup_steps=100)
        preset = config.get_optimizer_preset()
        optimiser, clip = preset.build(parameters), preset.grad_clip_norm
        schedule = config.get_scheduler_preset().build(optimiser, args.steps)
    else:
        optimiser, clip, schedule = torch.optim.Adam(parameters, lr=args.lr), None, None
    inputs, _ = frames["train"]
    curve = []
    for step in range(1, args.steps + 1):
        rows = torch.randint(len(inputs[ACTION]), (args.batch_size,))
        batch = {key: value[rows] for key, value in inputs.items()}
        loss = head.loss(encoder(batch), batch[ACTION])
        optimiser.zero_grad()
        loss.backward()
        if clip is not None:
            nn.utils.clip_grad_norm_(parameters, clip)
        optimiser.step()
        if schedule is not None:
            schedule.step()
        if step % args.eval_every == 0 or step == args.steps:
            heldout = encoder_attention_on_cued(encoder, frames["heldout"][0], frames["cued"]["heldout"])
            curve.append({"step": step, "loss": float(loss.detach()), **heldout})
    return {"objective": objective, "seed": seed, "curve": curve, **curve[-1]}


def markdown(runs: list[dict], policies: list[dict], frames: dict, args, command: str) -> str:
    fits = (
        f", {args.steps} steps x batch {args.batch_size}, width {args.dim}, {args.phases} phases, {args.optimizer} "
        "optimiser" if runs else ""
    )
    lines = [
        f"`{command}`: {len(frames['cued']['train'])} training / {len(frames['cued']['heldout'])} held-out frames "
        f"({frames['n_cubes']} cubes: uniform attention {1 / frames['n_cubes']:.3f}){fits}. The entity encoder's "
        "best head on the held-out frames:",
    ]
    if runs:
        steps = ", ".join(str(point["step"]) for point in runs[0]["curve"])
        lines += [
            "",
            f"| objective | seed | weight on the cued cube | cued cube is its argmax | weight at steps {steps} |",
            "|---|---|---|---|---|",
        ]
        for run in runs:
            trend = ", ".join(f"{point['weight']:.2f}" for point in run["curve"])
            lines.append(f"| {run['objective']} | {run['seed']} | {run['weight']:.3f} | {run['argmax']:.3f} | {trend} |")
    if policies:
        lines += ["", "| trained policy | weight on the cued cube | cued cube is its argmax |", "|---|---|---|"]
        lines += [f"| `{p['policy']}` | {p['weight']:.3f} | {p['argmax']:.3f} |" for p in policies]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__, steps=3000, seeds="1", eval_every=500, out="outputs/cue_attention_probe")
    parser.add_argument("--objectives", default=",".join(OBJECTIVES), help=f"comma-separated, of {list(OBJECTIVES)}")
    parser.add_argument("--denoiser-layers", type=int, default=4, help="the MIKASA benchmark's denoiser depth")
    parser.add_argument("--phases", choices=("manipulation", "all"), default="manipulation", help="training frames")
    parser.add_argument("--optimizer", choices=("adam", "policy"), default="adam")
    args = parser.parse_args(argv)
    objectives = [name for name in args.objectives.split(",") if name]
    unknown = sorted(set(objectives) - set(OBJECTIVES))
    if unknown:
        parser.error(f"unknown --objectives {unknown}; choose from {list(OBJECTIVES)}")
    torch.set_num_threads(1)
    frames = load_frames(args.dataset, args.heldout_every, train_all_phases=args.phases == "all")
    runs = [fit(frames, objective, int(seed), args) for objective in objectives for seed in args.seeds.split(",")]
    policies = []
    for path in args.policy_path:
        policy, _, _ = load_policy(path)
        encoder = policy.inference_model.encoder
        if encoder.entity_state is None:
            raise SystemExit(f"{path} reads its state with the flat MLP: train it with `--policy.state_entities`.")
        policies.append({"policy": str(path), **encoder_attention_on_cued(encoder, frames["heldout"][0], frames["cued"]["heldout"])})
    command = command_line(["benchmarks/cue_attention_probe.py", *(sys.argv[1:] if argv is None else argv)])
    table = markdown(runs, policies, frames, args, command)
    write_report(args.out, table, {"command": command, "runs": runs, "policies": policies})


if __name__ == "__main__":
    main()
