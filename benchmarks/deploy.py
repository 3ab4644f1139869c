"""Record -> train -> rollout -> replay on the simulated robot: the README's "Record, train and deploy" commands.

Reads the four commands from README.md's ``## Record, train and deploy`` bash block and runs them as they are
(``--budget full``, from the repository root) or with fewer episodes and steps (``--budget smoke``, what the
tests run), each in ``--workdir`` (the commands' relative paths resolve there). Then it checks what a user
would check, from the robot's episode logs and the datasets the commands wrote:

- record: every dataset episode is one env episode (same length, same states) and the expert's success;
- rollout: the success over the rollout episodes, cut episodes, the observation->action latency per tick,
  and that the rollout dataset holds exactly the frames the robot saw;
- replay: the replayed episode reproduces the recorded one (same states, same outcome).

    python benchmarks/deploy.py                  # the README's numbers (~10 min on 2 CPU cores)
    python benchmarks/deploy.py --budget smoke   # a few episodes and steps (~2 min)

Writes ``--out`` (default ``outputs/deploy_report``): results.json, results.md and each command's log.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cli import BIN, machine, run_logged
from lerobot_vpwem.deploy.sim_task import read_episode_log

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Record, train and deploy"
STEPS = ("lerobot-record", "lerobot-train", "lerobot-rollout", "lerobot-replay")
# Smoke budget: flags replaced in (or added to) each README command.
SMOKE = {
    "lerobot-record": {"--dataset.num_episodes": "3"},
    "lerobot-train": {"--steps": "2", "--batch_size": "4", "--save_freq": "2", "--num_workers": "0"},
    "lerobot-rollout": {"--dataset.num_episodes": "2"},
    "lerobot-replay": {},
}


def readme_commands(readme: Path = ROOT / "README.md") -> dict[str, list[str]]:
    """The section's commands by program name, as argv lists (continuation lines joined, comments dropped)."""
    text = readme.read_text()
    if SECTION not in text:
        raise SystemExit(f"{readme} has no {SECTION!r} section")
    block = re.search(r"```bash\n(.*?)```", text[text.index(SECTION):], re.S).group(1)
    lines = [line for line in block.replace("\\\n", " ").splitlines() if line.strip() and not line.lstrip().startswith("#")]
    commands = {argv[0]: argv for argv in map(shlex.split, lines)}
    if sorted(commands) != sorted(STEPS):
        raise SystemExit(f"expected the commands {STEPS} in {SECTION!r}, found {sorted(commands)}")
    return commands


def with_flags(argv: list[str], flags: dict[str, str]) -> list[str]:
    """``argv`` with each ``--key`` in ``flags`` set to its value (replaced where present, else appended)."""
    out = [a for a in argv if a.split("=", 1)[0] not in flags]
    return out + [f"{k}={v}" for k, v in flags.items()]


def flag(argv: list[str], key: str) -> str:
    values = [a.split("=", 1)[1] for a in argv if a.split("=", 1)[0] == key]
    if not values:
        raise SystemExit(f"{argv[0]} has no {key}= flag")
    return values[-1]


def dataset_episodes(argv: list[str], workdir: Path) -> list[np.ndarray]:
    """observation.state per episode (frames, state_dim) of the dataset a command wrote or read."""
    dataset = LeRobotDataset(flag(argv, "--dataset.repo_id"), root=workdir / flag(argv, "--dataset.root"))
    states = np.stack([np.asarray(v, dtype=np.float32) for v in dataset.hf_dataset["observation.state"]])
    episode = np.array([int(v) for v in dataset.hf_dataset["episode_index"]])
    return [states[episode == e] for e in range(dataset.num_episodes)]


def alignment_error(episodes: list[dict], states: list[np.ndarray]) -> float:
    """Largest |state difference| between the robot's log and the dataset, episode by episode (inf when the
    counts or lengths differ: a dataset episode that is not exactly one env episode)."""
    if len(episodes) != len(states) or any(len(e["states"]) != len(s) for e, s in zip(episodes, states)):
        return float("inf")
    return max(float(np.abs(np.asarray(e["states"]) - s).max()) for e, s in zip(episodes, states))


def run(budget: str, workdir: Path, log_dir: Path) -> dict:
    """Run the four commands in ``workdir`` (their output in ``log_dir``) and check what they did."""
    commands = readme_commands()
    if budget == "smoke":
        commands = {name: with_flags(argv, SMOKE[name]) for name, argv in commands.items()}
    outputs = [flag(commands["lerobot-record"], "--dataset.root"), flag(commands["lerobot-train"], "--output_dir"),
               flag(commands["lerobot-rollout"], "--dataset.root")]
    for path in outputs:
        if (workdir / path).exists():
            raise SystemExit(f"{workdir / path} exists and LeRobot will not overwrite it: remove it first")
    seconds = {}
    for name in STEPS:
        argv = commands[name]
        log_path = flag(argv, "--robot.log_path") if name != "lerobot-train" else None
        if log_path and (workdir / log_path).exists():
            (workdir / log_path).unlink()  # the logs append; a rerun starts them afresh
        seconds[name] = round(run_logged([str(BIN / name), *argv[1:]], log_dir / f"{name}.log", name, cwd=workdir), 1)
    record, rollout, replay = (commands[n] for n in ("lerobot-record", "lerobot-rollout", "lerobot-replay"))
    recorded = read_episode_log(workdir / flag(record, "--robot.log_path"))
    deployed = read_episode_log(workdir / flag(rollout, "--robot.log_path"))
    replayed = read_episode_log(workdir / flag(replay, "--robot.log_path"))
    recorded_states = dataset_episodes(record, workdir)
    k = int(flag(replay, "--dataset.episode"))
    latency_ms = np.concatenate([e["latency_s"] for e in deployed]) * 1e3
    return {
        "budget": budget,
        "machine": machine(),
        "seconds": seconds,
        "record": {
            "episodes": len(recorded),
            "expert_success": float(np.mean([e["success"] for e in recorded])),
            "cut_episodes": sum(e["cut"] for e in recorded),
            # the expert's failures in episodes it could finish: a loop slower than fps cuts an episode short
            "failed_uncut_episodes": sum(not e["success"] and not e["cut"] for e in recorded),
            "dataset_vs_robot_max_abs_diff": alignment_error(recorded, recorded_states),
        },
        "rollout": {
            "episodes": len(deployed),
            "success": float(np.mean([e["success"] for e in deployed])),
            "successes": [bool(e["success"]) for e in deployed],
            "cut_episodes": sum(e["cut"] for e in deployed),
            "latency_ms": {
                "median": round(float(np.median(latency_ms)), 2),
                "p95": round(float(np.percentile(latency_ms, 95)), 2),
                "max": round(float(latency_ms.max()), 2),
            },
            "dataset_vs_robot_max_abs_diff": alignment_error(deployed, dataset_episodes(rollout, workdir)),
        },
        "replay": {
            "episode": k,
            "reproduced_states_max_abs_diff": alignment_error(replayed, recorded_states[k : k + 1]),
            "same_outcome": len(replayed) == 1 and replayed[0]["success"] == recorded[k]["success"],
        },
    }


def markdown(result: dict) -> str:
    rec, out, rep = result["record"], result["rollout"], result["replay"]
    lat = out["latency_ms"]
    rows = [
        ("lerobot-record", f"{rec['episodes']} episodes, expert success {rec['expert_success']:.2f} "
                           f"({rec['cut_episodes']} cut), dataset = robot log "
                           f"(max abs diff {rec['dataset_vs_robot_max_abs_diff']:.1e})"),
        ("lerobot-train", f"{result['seconds']['lerobot-train']} s"),
        ("lerobot-rollout", f"success **{out['success']:.2f}** over {out['episodes']} episodes, {out['cut_episodes']} cut; "
                            f"observation->action latency median {lat['median']} ms, p95 {lat['p95']} ms, max {lat['max']} ms; "
                            f"dataset = robot log (max abs diff {out['dataset_vs_robot_max_abs_diff']:.1e})"),
        ("lerobot-replay", f"episode {rep['episode']}: states reproduced (max abs diff "
                           f"{rep['reproduced_states_max_abs_diff']:.1e}), same outcome: {rep['same_outcome']}"),
    ]
    table = "\n".join(f"| `{name}` | {text} | {result['seconds'][name]} |" for name, text in rows)
    return (
        f"# Record, train and deploy on the simulated robot ({result['budget']} budget)\n\n"
        f"The README's commands, run by `python benchmarks/deploy.py --budget {result['budget']}`; {result['machine']}.\n\n"
        f"| step | result | wall s |\n|---|---|---|\n{table}\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", choices=("smoke", "full"), default="full")
    parser.add_argument("--workdir", type=Path, default=Path.cwd(), help="where the commands run (their paths are relative)")
    parser.add_argument("--out", type=Path, default=Path("outputs/deploy_report"))
    args = parser.parse_args()
    result = run(args.budget, args.workdir, args.out / "logs")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=2))
    text = markdown(result)
    (args.out / "results.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
