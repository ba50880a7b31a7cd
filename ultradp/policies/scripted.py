"""The scripted policy: approach, contact, a straight sweep up the nominal neck line, stop.

It is open loop on purpose: it requests a force until the wrench shows contact, waits for the
force to settle, then slides along its own +x (cranial in a transverse scan) at a constant
speed for a fixed length, and stops. It reads only its observations (pose and wrench).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np

from ultradp.control.actions import OBSERVATION_DT_S
from ultradp.documents import StrictModel, bounded
from ultradp.policies.base import Policy, PolicyOutput, constant_chunk
from ultradp.sim.env import Observation


class ScriptedConfig(StrictModel):
    force_n: Annotated[float, bounded(0.5, 8.0, "N", "contact force")] = 2.5
    contact_fraction: Annotated[float, bounded(0.3, 1.0, "", "measured F_z / force_n that counts as contact")] = 0.8
    settle_s: Annotated[float, bounded(0.0, 5.0, "s", "wait in contact before sweeping")] = 1.0
    speed_m_s: Annotated[float, bounded(0.0005, 0.02, "m/s", "sweep speed")] = 0.003
    sweep_length_m: Annotated[float, bounded(0.005, 0.15, "m", "sweep length")] = 0.05
    horizon: Annotated[int, bounded(1, 64, "actions", "chunk length")] = 16


class ScriptedPolicy(Policy):
    def __init__(self, config: ScriptedConfig = ScriptedConfig(), name: str = "scripted"):
        self.config = config
        self.name = name
        self.reset(None)

    def recorded_config(self) -> dict[str, Any]:
        return self.config.model_dump(mode="json")

    def reset(self, seed: int | None) -> None:
        self._contact_since: float | None = None
        self._sweep_start: np.ndarray | None = None

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        cfg, obs = self.config, history[-1]
        if self._contact_since is None:
            if obs.wrench[2] >= cfg.contact_fraction * cfg.force_n:
                self._contact_since = obs.t
            return PolicyOutput(constant_chunk(cfg.horizon, np.zeros(3), cfg.force_n))
        if obs.t - self._contact_since < cfg.settle_s:
            return PolicyOutput(constant_chunk(cfg.horizon, np.zeros(3), cfg.force_n))
        if self._sweep_start is None:
            self._sweep_start = obs.pose.copy()
        cranial = self._sweep_start[3:6]  # the probe's +x at the start of the sweep (world)
        if (obs.pose[:3] - self._sweep_start[:3]) @ cranial >= cfg.sweep_length_m:
            return PolicyOutput(None, done=True)
        step = np.array([cfg.speed_m_s * OBSERVATION_DT_S, 0.0, 0.0])
        return PolicyOutput(constant_chunk(cfg.horizon, step, cfg.force_n))
