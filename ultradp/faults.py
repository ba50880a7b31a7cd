"""Faults to inject into a scan: faulty policies and faulty sensor readings.

The console's fault plans (``server.robot.FaultPlan``) and the reliability campaign
(``reliability``) both inject through these. A sensor fault is a function ``(t, reading) →
reading`` for :meth:`ultradp.sim.env.ScanEnv.inject_sensor_fault`; a policy fault wraps the
policy (:class:`FaultyPolicy`). Every fault begins at sim time ``at_s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ultradp.policies.base import Policy, PolicyOutput
from ultradp.sim.env import Observation

SensorFault = Callable[[float, np.ndarray], np.ndarray]
POLICY_FAULTS = ("raise", "nan", "silent", "stall", "slow", "outside")


class FaultyPolicy:
    """A policy whose answers turn faulty from ``at_s``: it raises, returns NaN actions,
    returns nothing, stalls once for ``seconds`` (wall), is ``seconds`` slower on every call, or
    returns a chunk whose targets lie ``metres`` beyond its own along the probe's x (1 m: outside
    the workspace box, which is at most 0.5 m across, from anywhere in it)."""

    def __init__(self, policy: Policy, kind: str, at_s: float, seconds: float = 3.0, metres: float = 1.0):
        if kind not in POLICY_FAULTS:
            raise ValueError(f"policy fault {kind!r} is not one of {', '.join(POLICY_FAULTS)}")
        self.inner, self.kind, self.at_s, self.seconds, self.metres = policy, kind, at_s, seconds, metres
        self.name = policy.name
        self._stalled = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def reset(self, seed: int | None) -> None:
        self.inner.reset(seed)
        self._stalled = False

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        out = self.inner.act(history)
        if history[-1].t < self.at_s or out.done:
            return out
        if self.kind == "raise":
            raise RuntimeError("injected policy fault")
        if self.kind == "nan":
            return PolicyOutput(np.full_like(out.actions, np.nan))
        if self.kind == "silent":
            return PolicyOutput(None)
        if self.kind == "stall" and not self._stalled:
            self._stalled = True
            time.sleep(self.seconds)
        elif self.kind == "slow":
            time.sleep(self.seconds)
        elif self.kind == "outside":
            actions = np.array(out.actions, dtype=float)
            actions[0, 0] += self.metres  # the first relative step; the chunk's targets chain from it
            return PolicyOutput(actions, done=out.done)
        return out


def spike(at_s: float, duration_s: float, delta: Sequence[float]) -> SensorFault:
    """``delta`` added to the reading during [at_s, at_s + duration_s)."""
    offset = np.asarray(delta, dtype=float)
    return lambda t, reading: reading + offset if at_s <= t < at_s + duration_s else reading


def drift(at_s: float, rate_per_s: Sequence[float]) -> SensorFault:
    """A bias growing at ``rate_per_s`` (per component) from ``at_s``."""
    rate = np.asarray(rate_per_s, dtype=float)
    return lambda t, reading: reading + rate * max(t - at_s, 0.0)


def freeze(at_s: float) -> SensorFault:
    """The reading stops changing at ``at_s``: every later call returns the value read then."""
    held: list[np.ndarray] = []

    def fault(t: float, reading: np.ndarray) -> np.ndarray:
        if t < at_s:
            return reading
        if not held:
            held.append(reading.copy())
        return held[0].copy()

    return fault


def nan(at_s: float, duration_s: float = float("inf")) -> SensorFault:
    """NaN in every component during [at_s, at_s + duration_s)."""
    return lambda t, reading: np.full_like(reading, np.nan) if at_s <= t < at_s + duration_s else reading


def replace(at_s: float, duration_s: float, value: Sequence[float]) -> SensorFault:
    """The reading replaced by ``value`` during [at_s, at_s + duration_s)."""
    fixed = np.asarray(value, dtype=float)
    return lambda t, reading: fixed.copy() if at_s <= t < at_s + duration_s else reading
