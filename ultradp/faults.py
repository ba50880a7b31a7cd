"""Faults to inject into a scan: faulty policies and faulty sensor readings.

The console's fault plans (``server.robot.FaultPlan``) and the reliability campaign
(``reliability``) both inject through these. A sensor fault is a function ``(t, reading) →
reading`` for :meth:`ultradp.sim.env.ScanEnv.inject_sensor_fault`, of the 1 kHz readings
(``wrench``, ``q``, ``dq``) or of the Δt image sources (``us``, ``rgbd``; :func:`withhold`
delivers no new frame). A policy fault wraps the policy (:class:`FaultyPolicy`); a subject
fault moves the subject (:func:`excursion`, :meth:`ultradp.sim.scene.Scene.perturb`). Every
fault begins at sim time ``at_s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from ultradp.policies.base import Policy, PolicyOutput, PolicyWrapper
from ultradp.sim.env import Observation

SensorFault = Callable[[float, np.ndarray], np.ndarray]
POLICY_FAULTS = ("raise", "nan", "silent", "stall", "slow", "outside")
DELAY_S = {"stall": 3.0, "slow": 0.15}  # the reliability plan's sizes: one 3 s stall, 0.15 s more per chunk


class FaultyPolicy(PolicyWrapper):
    """A policy whose answers turn faulty from ``at_s``: it raises, returns NaN actions,
    returns nothing, stalls once for ``seconds`` (wall; default 3 s), is ``seconds`` slower on
    every call (default 0.15 s), or returns a chunk whose targets lie ``metres`` beyond its own
    along the probe's x (1 m: outside the workspace box, which is at most 0.5 m across, from
    anywhere in it)."""

    def __init__(self, policy: Policy, kind: str, at_s: float, seconds: float | None = None, metres: float = 1.0):
        if kind not in POLICY_FAULTS:
            raise ValueError(f"policy fault {kind!r} is not one of {', '.join(POLICY_FAULTS)}")
        seconds = DELAY_S.get(kind, 0.0) if seconds is None else seconds
        super().__init__(policy)
        self.kind, self.at_s, self.seconds, self.metres = kind, at_s, seconds, metres
        self._stalled = False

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


def _begins(at_s: float, fault: SensorFault) -> SensorFault:
    """``fault``, marked with the time from which it may change a reading (``at_s``): the scan
    runs its compiled steps until then (``ScanEnv._fault_onset``)."""
    fault.at_s = at_s
    return fault


def spike(at_s: float, duration_s: float, delta: Sequence[float]) -> SensorFault:
    """``delta`` added to the reading during [at_s, at_s + duration_s)."""
    offset = np.asarray(delta, dtype=float)
    return _begins(at_s, lambda t, reading: reading + offset if at_s <= t < at_s + duration_s else reading)


def drift(at_s: float, rate_per_s: Sequence[float]) -> SensorFault:
    """A bias growing at ``rate_per_s`` (per component) from ``at_s``."""
    rate = np.asarray(rate_per_s, dtype=float)
    return _begins(at_s, lambda t, reading: reading + rate * (t - at_s) if t >= at_s else reading)


def freeze(at_s: float) -> SensorFault:
    """The reading stops changing at ``at_s``: every later call returns the value read then."""
    held: list[np.ndarray] = []

    def fault(t: float, reading: np.ndarray) -> np.ndarray:
        if t < at_s:
            return reading
        if not held:
            held.append(reading.copy())
        return held[0].copy()

    return _begins(at_s, fault)


def nan(at_s: float, duration_s: float = float("inf")) -> SensorFault:
    """NaN in every component during [at_s, at_s + duration_s)."""
    return _begins(at_s, lambda t, reading: np.full_like(reading, np.nan) if at_s <= t < at_s + duration_s else reading)


def withhold(at_s: float, duration_s: float = float("inf")) -> SensorFault:
    """An image source delivers no new frame during [at_s, at_s + duration_s) (``None``)."""
    return _begins(at_s, lambda t, frame: None if at_s <= t < at_s + duration_s else frame)


def nan_depth(at_s: float, duration_s: float) -> SensorFault:
    """The wrist camera's depth channel (RGB-D channel 3) NaN during [at_s, at_s + duration_s)."""

    def fault(t: float, frame: np.ndarray) -> np.ndarray:
        if at_s <= t < at_s + duration_s:
            frame[..., 3] = np.nan
        return frame

    return _begins(at_s, fault)


def replace(at_s: float, duration_s: float, value: Sequence[float]) -> SensorFault:
    """The reading replaced by ``value`` during [at_s, at_s + duration_s)."""
    fixed = np.asarray(value, dtype=float)
    return _begins(at_s, lambda t, reading: fixed.copy() if at_s <= t < at_s + duration_s else reading)


def excursion(
    at_s: float, distance_m: float, out_s: float, back_s: float | None, direction: Callable[[], np.ndarray]
) -> Callable[[float], np.ndarray]:
    """A subject displacement for :meth:`ultradp.sim.scene.Scene.perturb` (world, m):
    ``distance_m`` along ``direction()`` (a unit vector, read once at the onset, so it can
    name the probe's axes as they are then), reached linearly in ``out_s``, then back to rest
    linearly over ``back_s`` (None: it stays there)."""
    resolved: list[np.ndarray] = []
    rest = np.zeros(3)

    def displacement(t: float) -> np.ndarray:
        dt = t - at_s
        if dt < 0:
            return rest
        if not resolved:
            resolved.append(np.asarray(direction(), dtype=float) * distance_m)
        if dt < out_s:
            return resolved[0] * (dt / out_s)
        if back_s is None:
            return resolved[0]
        return resolved[0] * max(1.0 - (dt - out_s) / back_s, 0.0)

    displacement.at_s = at_s  # the subject rests until then (Scene.perturbation_onset)
    return displacement
