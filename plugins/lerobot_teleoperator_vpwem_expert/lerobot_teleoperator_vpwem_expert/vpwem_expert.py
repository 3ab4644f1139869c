from __future__ import annotations

from lerobot.lerobot_types import RobotAction
from lerobot.teleoperators.teleoperator import Teleoperator

from lerobot_teleoperator_vpwem_expert.config_vpwem_expert import VpwemExpertConfig
from lerobot_vpwem.deploy.sim_task import SimTask, connected_task
from lerobot_vpwem.envs.experts import DEFAULT_NOISE, EXPERTS, NoisyExpert


class VpwemExpert(Teleoperator):
    """The scripted expert of a simulated memory task: reads the privileged env state of the connected
    ``vpwem_sim`` robot at every ``get_action`` (LeRobot calls it right after the robot's observation)."""

    config_class = VpwemExpertConfig
    name = "vpwem_expert"

    def __init__(self, config: VpwemExpertConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._expert: NoisyExpert | None = None
        self._episode = -1

    @property
    def _task(self) -> SimTask:
        return connected_task(self.config.id)

    @property
    def action_features(self) -> dict:
        """The connected robot's actions (a ``vpwem_sim`` robot must be connected: the expert has no task alone)."""
        return dict.fromkeys(self._task.action_keys, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True  # the robot may connect after the teleoperator (lerobot-record's order)

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_action(self) -> RobotAction:
        task = self._task
        env_type = task.env_config.type
        if env_type not in EXPERTS:
            raise ValueError(f"--robot.env.type={env_type} has no scripted expert; choose one of {sorted(EXPERTS)}")
        episode = task.episode_index
        if episode != self._episode:  # a new env episode: a fresh noise stream, as lerobot-vpwem-collect draws
            noise = DEFAULT_NOISE[env_type] if self.config.noise is None else self.config.noise
            self._expert = NoisyExpert(EXPERTS[env_type], noise, seed=self.config.seed + episode)
            self._episode = episode
        action = self._expert(task.env)
        return {k: float(v) for k, v in zip(task.action_keys, action, strict=True)}

    def send_feedback(self, feedback: dict) -> None:
        pass

    def disconnect(self) -> None:
        self._connected = False
