from __future__ import annotations

import numpy as np
from lerobot.lerobot_types import RobotAction, RobotObservation
from lerobot.robots.robot import Robot

from lerobot_robot_vpwem_sim.config_vpwem_sim import VpwemSimConfig
from lerobot_vpwem.deploy.sim_task import CAMERA, SimTask


class VpwemSim(Robot):
    """A bundled memory task behind LeRobot's ``Robot`` interface: one env step per ``send_action``.

    Observations are the task's state entries as ``<name>.pos`` scalars (LeRobot stacks them into
    ``observation.state``) and, in pixel mode, the rendered frame as the ``front`` camera. Episode boundaries
    follow the control loop's wall-clock windows (``lerobot_vpwem.deploy.sim_task``).
    """

    config_class = VpwemSimConfig
    name = "vpwem_sim"

    def __init__(self, config: VpwemSimConfig):
        super().__init__(config)
        self.config = config
        self.task = SimTask(config.env, config.seed, config.episode_time_s, config.log_path, name=config.id or "default")
        self.cameras: dict = {}  # rendered by the simulator, not LeRobot camera objects

    @property
    def observation_features(self) -> dict:
        features: dict = dict.fromkeys(self.task.state_keys, float)
        if self.task.image_shape is not None:
            features[CAMERA] = self.task.image_shape
        return features

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(self.task.action_keys, float)

    @property
    def is_connected(self) -> bool:
        return self.task.is_connected

    def connect(self, calibrate: bool = True) -> None:
        self.task.connect()

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass  # a simulator needs no calibration

    def configure(self) -> None:
        pass

    def get_observation(self) -> RobotObservation:
        state, image = self.task.observe()
        out: dict = {k: float(v) for k, v in zip(self.task.state_keys, state, strict=True)}
        if image is not None:
            out[CAMERA] = image
        return out

    def send_action(self, action: RobotAction) -> RobotAction:
        keys = self.task.action_keys
        missing = [k for k in keys if k not in action]
        if missing:
            raise ValueError(f"action is missing {missing}; vpwem_sim expects {keys}")
        values = np.array([float(action[k]) for k in keys], dtype=np.float32)
        self.task.act(values)
        return {k: float(v) for k, v in zip(keys, values, strict=True)}

    def disconnect(self) -> None:
        self.task.disconnect()
