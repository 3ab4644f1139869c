"""Memory tasks shipped as LeRobot env plugins: ``cue_recall`` (pure numpy), ``reacher_memory`` (MuJoCo),
``mikasa`` (MIKASA-Robo on ManiSkill3; installed by ``scripts/install_mikasa.sh``) and ``long_square``
(robosuite; ``pip install -e ".[robosuite]"``).

Importing this package registers the gym ids ``gym_cue_recall/CueRecall-v0``,
``gym_reacher_memory/ReacherMemory-v0``, ``gym_long_square/LongHorizonSquare-v0`` and ``gym_mikasa/<task>`` for each task in
``mikasa.TASKS`` (the ids LeRobot's ``EnvConfig.create_envs`` derives from ``--env.type`` and
``--env.task``) and the matching ``EnvConfig`` types. It stays cheap: the env classes, MuJoCo,
robosuite and ManiSkill are only imported when gym makes an env.
"""

from gymnasium.envs.registration import register, registry

from lerobot_vpwem.envs import mikasa
from lerobot_vpwem.envs.configs import CueRecallEnv, LongSquareEnv, MikasaEnv, ReacherMemoryEnv

_GYM_IDS = {
    "gym_cue_recall/CueRecall-v0": ("lerobot_vpwem.envs.cue_recall:CueRecall", CueRecallEnv().episode_length),
    "gym_reacher_memory/ReacherMemory-v0": (
        "lerobot_vpwem.envs.reacher_memory:ReacherMemory",
        ReacherMemoryEnv().episode_length,
    ),
    "gym_long_square/LongHorizonSquare-v0": (
        "lerobot_vpwem.envs.long_square:LongHorizonSquare",
        LongSquareEnv().episode_length,
    ),
}

for _gym_id, (_entry_point, _steps) in _GYM_IDS.items():
    if _gym_id not in registry:
        register(id=_gym_id, entry_point=_entry_point, max_episode_steps=_steps)

for _task in mikasa.TASKS:
    if f"gym_mikasa/{_task}" not in registry:
        register(
            id=f"gym_mikasa/{_task}",
            entry_point="lerobot_vpwem.envs.mikasa:MikasaRememberColor",
            max_episode_steps=mikasa.resolve_phases(_task)[2],
            kwargs={"task": _task},
        )

__all__ = ["CueRecallEnv", "LongSquareEnv", "MikasaEnv", "ReacherMemoryEnv"]
