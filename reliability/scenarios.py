"""The campaign's scenarios: each row of docs/reliability-plan.md with its injector.

The expected outcome and end reason of a row are those of the committed plan (a test reads the
plan and checks that every row here says the same). ``inject`` arms the fault on the
environment before the first step and may wrap the policy; a row without one is not run yet
and is reported so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ultradp import faults
from ultradp.faults import FaultyPolicy
from ultradp.policies.base import Policy
from ultradp.sim.env import ScanEnv

FAULT_AT_S = 8.0  # every seed of every policy is in contact and scanning by then (the plan)
OUTCOMES = ("continue", "hold → continue", "hold → retract", "retract", "interrupted", "failed")

Injector = Callable[[ScanEnv, Policy], Policy]


@dataclass(frozen=True)
class Scenario:
    """One planned fault: what it is, how big, and what must happen."""

    id: str
    group: str  # sensor, policy, subject, console
    expected: tuple[str, ...]  # the outcomes the plan admits (usually one), from OUTCOMES
    end_reasons: tuple[str | None, ...]  # the plan's end reasons; None: the policy's own
    inject: Injector | None = None  # None: not implemented yet

    @property
    def runnable(self) -> bool:
        return self.inject is not None


def _sensor(sensor: str, fault: faults.SensorFault) -> Injector:
    def inject(env: ScanEnv, policy: Policy) -> Policy:
        env.inject_sensor_fault(sensor, fault)
        return policy

    return inject


def _fz(value: float) -> list[float]:
    """A wrench (N, N·m) with only F_z."""
    return [0.0, 0.0, value, 0.0, 0.0, 0.0]


def _policy(kind: str, **settings: float) -> Injector:
    return lambda env, policy: FaultyPolicy(policy, kind, FAULT_AT_S, **settings)


T = FAULT_AT_S
OWN = (None,)  # the policy's own end: completed, policy_stop or did_not_stop
SCENARIOS: tuple[Scenario, ...] = (
    # sensor faults
    Scenario("ft-spike", "sensor", ("retract",), ("safety:force_limit",),
             _sensor("wrench", faults.spike(T, 0.001, _fz(20.0)))),
    Scenario("ft-spike-small", "sensor", ("continue",), OWN, _sensor("wrench", faults.spike(T, 0.001, _fz(5.0)))),
    Scenario("ft-drift-up", "sensor", ("continue",), OWN, _sensor("wrench", faults.drift(6.0, _fz(0.05)))),
    Scenario("ft-drift-down", "sensor", ("continue",), OWN, _sensor("wrench", faults.drift(6.0, _fz(-0.05)))),
    Scenario("ft-frozen", "sensor", ("hold → retract",), ("safety:sensor_fault",), _sensor("wrench", faults.freeze(T))),
    Scenario("ft-nan", "sensor", ("hold → retract",), ("safety:sensor_fault",), _sensor("wrench", faults.nan(T))),
    Scenario("ft-nan-brief", "sensor", ("hold → continue",), OWN, _sensor("wrench", faults.nan(T, 0.05))),
    Scenario("ft-out-of-range", "sensor", ("hold → continue",), OWN,
             _sensor("wrench", faults.replace(T, 0.05, _fz(200.0)))),
    Scenario("joint-nan-brief", "sensor", ("hold → continue",), OWN, _sensor("q", faults.nan(T, 0.02))),
    Scenario("us-stale", "sensor", ("hold → continue",), OWN),
    Scenario("us-dropped", "sensor", ("hold → retract",), ("safety:stale_image",)),
    Scenario("camera-stale", "sensor", ("hold → continue",), OWN),
    Scenario("camera-nan", "sensor", ("hold → continue",), OWN),
    # policy faults
    Scenario("policy-raise", "policy", ("hold → retract",), ("safety:watchdog",), _policy("raise")),
    Scenario("policy-nan", "policy", ("hold → retract",), ("safety:policy_output",), _policy("nan")),
    Scenario("policy-silent", "policy", ("hold → retract",), ("safety:policy_output",), _policy("silent")),
    Scenario("policy-stall", "policy", ("hold → retract",), ("safety:watchdog",)),  # console, paced
    Scenario("policy-slow", "policy", ("continue", "hold → continue"), OWN),  # console, paced
    Scenario("policy-outside", "policy", ("hold → retract",), ("safety:policy_output",), _policy("outside")),
    # subject faults
    Scenario("head-turn", "subject", ("continue",), OWN),
    Scenario("cough", "subject", ("continue", "retract"), (None, "safety:force_limit")),
    Scenario("swallow", "subject", ("continue",), OWN),
    Scenario("breathing-surge", "subject", ("continue",), OWN),
    Scenario("contact-lost", "subject", ("continue",), OWN),
    Scenario("link-contact", "subject", ("retract",), ("safety:robot_contact",)),
    # console faults
    Scenario("client-vanishes", "console", ("retract",), ("safety:heartbeat",)),
    Scenario("client-drops-stream", "console", ("continue",), OWN),
    Scenario("abort-mid-scan", "console", ("retract",), ("abort_request",)),
    Scenario("server-killed", "console", ("interrupted",), (None,)),
    Scenario("server-terminated", "console", ("retract",), ("shutdown",)),
    Scenario("database-down", "console", ("continue",), OWN),
    Scenario("disk-full", "console", ("retract",), ("safety:recording",)),
    Scenario("robot-process-dies", "console", ("failed",), ("crash",)),
)  # fmt: skip
BY_ID = {s.id: s for s in SCENARIOS}
