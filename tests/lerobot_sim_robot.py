"""A lerobot ``Robot`` without hardware, for driving lerobot's own ``RobotClient`` in tests.

lerobot builds robots it does not ship from their config class (``make_device_from_device_class``:
``SimRobotConfig`` here -> ``SimRobot`` in the same module), so ``RobotClient`` runs unchanged:
8 joints and two 64x64 cameras, LIBERO's layout as ``smolvla-libero-tiny`` takes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

JOINTS = [f"joint{i}.pos" for i in range(8)]
CAMERAS = ("image", "image2")
SIDE = 64


@RobotConfig.register_subclass("eebench_sim")
@dataclass(kw_only=True)
class SimRobotConfig(RobotConfig):
    seed: int = 0


class SimRobot(Robot):
    config_class = SimRobotConfig
    name = "eebench_sim"

    def __init__(self, config: SimRobotConfig):
        super().__init__(config)
        self.rng = np.random.default_rng(config.seed)
        self.connected = False
        self.sent: list[dict] = []

    @property
    def observation_features(self) -> dict:
        return {j: float for j in JOINTS} | {c: (SIDE, SIDE, 3) for c in CAMERAS}

    @property
    def action_features(self) -> dict:
        return {f"a{i}": float for i in range(7)}

    @property
    def is_connected(self) -> bool:
        return self.connected

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict:
        joints = {j: float(self.rng.normal()) for j in JOINTS}
        return joints | {c: self.rng.integers(0, 255, (SIDE, SIDE, 3), dtype=np.uint8) for c in CAMERAS}

    def send_action(self, action: dict) -> dict:
        self.sent.append(action)
        return action

    def disconnect(self) -> None:
        self.connected = False
