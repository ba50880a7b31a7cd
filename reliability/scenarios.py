"""The campaign's scenarios: each row of docs/reliability-plan.md with its injector.

The expected outcome and end reason of a row are those of the committed plan (a test reads the
plan and checks that every row here says the same). A lockstep row's ``inject`` arms the fault
on the environment before the first step and may wrap the policy (``reliability.campaign``); a
``console`` row runs through a live console (``reliability.console``); a row with neither is
not run yet and is reported so.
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
    inject: Injector | None = None  # a lockstep row's fault (None: a console row, or not implemented yet)
    console: bool = False  # run through a live console, paced (reliability.console)

    @property
    def runnable(self) -> bool:
        return self.inject is not None or self.console


def _sensor(sensor: str, fault: faults.SensorFault) -> Injector:
    def inject(env: ScanEnv, policy: Policy) -> Policy:
        env.inject_sensor_fault(sensor, fault)
        return policy

    return inject


def _fz(value: float) -> list[float]:
    """A wrench (N, N·m) with only F_z."""
    return [0.0, 0.0, value, 0.0, 0.0, 0.0]


def _subject(**perturbation) -> Injector:
    """A subject fault (:meth:`ultradp.sim.scene.Scene.perturb`); a displacement is built from
    the environment, so that it can follow the probe's axes."""

    def inject(env: ScanEnv, policy: Policy) -> Policy:
        built = {k: v(env) if k == "displacement" else v for k, v in perturbation.items()}
        env.scene.perturb(**built)
        return policy

    return inject


def _along_probe(axis: int, sign: float, distance_m: float, out_s: float, back_s: float | None):
    """A displacement of ``distance_m`` along ``sign`` × the probe's axis (0: x, cranial; 2: z,
    the beam into tissue) as it is at the fault's onset."""
    return lambda env: faults.excursion(
        FAULT_AT_S, distance_m, out_s, back_s, lambda: sign * env.scene.probe_transform()[:3, axis]
    )


def _head_turn(size_rad: float) -> Injector:
    def inject(env: ScanEnv, policy: Policy) -> Policy:
        env.scene.motion.add_turn(FAULT_AT_S, size_rad)
        return policy

    return inject


def _surge(gain: float, at_s: float, duration_s: float, ramp_s: float = 0.3):
    """Breathing amplitude × ``gain`` during [at_s, at_s + duration_s), reached and left over ``ramp_s``."""

    def breathing_gain(t: float) -> float:
        if t < at_s or t >= at_s + duration_s + ramp_s:
            return 1.0
        up = min((t - at_s) / ramp_s, 1.0) if t < at_s + duration_s else 1.0 - (t - at_s - duration_s) / ramp_s
        return 1.0 + (gain - 1.0) * up

    breathing_gain.at_s = at_s  # the breathing is the subject's own until then (Scene.perturbation_onset)
    return breathing_gain


def _policy(kind: str, **settings: float) -> Injector:
    return lambda env, policy: FaultyPolicy(policy, kind, FAULT_AT_S, **settings)


T = FAULT_AT_S
OWN = (None,)  # the policy's own end: completed, policy_stop or did_not_stop
NO_END_REASON = "(none)"  # a scan that never ended by itself (interrupted) records none
SCENARIOS: tuple[Scenario, ...] = (
    # sensor faults
    Scenario(
        "ft-spike",
        "sensor",
        ("retract",),
        ("safety:force_limit",),
        _sensor("wrench", faults.spike(T, 0.001, _fz(20.0))),
    ),
    Scenario("ft-spike-small", "sensor", ("continue",), OWN, _sensor("wrench", faults.spike(T, 0.001, _fz(5.0)))),
    Scenario("ft-drift-up", "sensor", ("continue",), OWN, _sensor("wrench", faults.drift(6.0, _fz(0.05)))),
    Scenario("ft-drift-down", "sensor", ("continue",), OWN, _sensor("wrench", faults.drift(6.0, _fz(-0.05)))),
    Scenario("ft-frozen", "sensor", ("hold → retract",), ("safety:sensor_fault",), _sensor("wrench", faults.freeze(T))),
    Scenario("ft-nan", "sensor", ("hold → retract",), ("safety:sensor_fault",), _sensor("wrench", faults.nan(T))),
    Scenario("ft-nan-brief", "sensor", ("hold → continue",), OWN, _sensor("wrench", faults.nan(T, 0.05))),
    Scenario(
        "ft-out-of-range", "sensor", ("hold → continue",), OWN, _sensor("wrench", faults.replace(T, 0.05, _fz(200.0)))
    ),
    Scenario("joint-nan-brief", "sensor", ("hold → continue",), OWN, _sensor("q", faults.nan(T, 0.02))),
    Scenario("us-stale", "sensor", ("hold → continue",), OWN, _sensor("us", faults.withhold(T, 0.5))),
    Scenario("us-dropped", "sensor", ("hold → retract",), ("safety:stale_image",), _sensor("us", faults.withhold(T))),
    Scenario("camera-stale", "sensor", ("hold → continue",), OWN, _sensor("rgbd", faults.withhold(T, 0.5))),
    Scenario("camera-nan", "sensor", ("hold → continue",), OWN, _sensor("rgbd", faults.nan_depth(T, 0.05))),
    # policy faults
    Scenario("policy-raise", "policy", ("hold → retract",), ("safety:watchdog",), _policy("raise")),
    Scenario("policy-nan", "policy", ("hold → retract",), ("safety:policy_output",), _policy("nan")),
    Scenario("policy-silent", "policy", ("hold → retract",), ("safety:policy_output",), _policy("silent")),
    Scenario("policy-stall", "policy", ("hold → retract",), ("safety:watchdog",), console=True),
    Scenario("policy-slow", "policy", ("continue", "hold → continue"), OWN, console=True),
    Scenario("policy-outside", "policy", ("hold → retract",), ("safety:policy_output",), _policy("outside")),
    # subject faults
    Scenario("head-turn", "subject", ("continue",), OWN, _head_turn(0.35)),
    Scenario(
        "cough",
        "subject",
        ("continue", "retract"),
        (None, "safety:force_limit"),
        _subject(displacement=_along_probe(2, -1.0, 0.008, 0.15, 0.3)),
    ),  # toward the probe
    Scenario(
        "swallow",
        "subject",
        ("continue",),
        OWN,
        _subject(displacement=_along_probe(0, 1.0, 0.015, 0.4, 0.4), neck_only=True),
    ),  # torso and head stay
    Scenario("breathing-surge", "subject", ("continue",), OWN, _subject(breathing_gain=_surge(3.0, 6.0, 5.0))),
    Scenario(
        "contact-lost", "subject", ("continue",), OWN, _subject(displacement=_along_probe(2, 1.0, 0.015, 0.2, None))
    ),  # away from the probe, and stays
    Scenario("link-contact", "subject", ("retract",), ("safety:robot_contact",), _subject(head_rise=(T, 0.1))),
    # console faults
    Scenario("client-vanishes", "console", ("retract",), ("safety:heartbeat",), console=True),
    Scenario("client-drops-stream", "console", ("continue",), OWN, console=True),
    Scenario("abort-mid-scan", "console", ("retract",), ("abort_request",), console=True),
    Scenario("server-killed", "console", ("interrupted",), (NO_END_REASON,), console=True),
    Scenario("server-terminated", "console", ("retract",), ("shutdown",), console=True),
    Scenario("database-down", "console", ("continue",), OWN, console=True),
    Scenario("disk-full", "console", ("retract",), ("safety:recording",), console=True),
    Scenario("robot-process-dies", "console", ("failed",), ("crash",), console=True),
)
BY_ID = {s.id: s for s in SCENARIOS}
