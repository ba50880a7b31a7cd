"""Runs the campaign's scenarios closed loop and judges each run against its planned outcome.

One run: the scenario's fault armed on a fresh :class:`ultradp.sim.env.ScanEnv`, the default
policy (UltraDP) in lockstep, subject ``unseen-f1``, one seed, recorded like any scan
(:func:`ultradp.scan.run_scan`). Its observed outcome comes from the safety events at and after
the fault (:func:`outcome`); the envelope from the environment's per-step figures: the true
contact force's peak and the probe's excursion outside the workspace box.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from reliability.scenarios import FAULT_AT_S, Scenario
from ultradp.data.episode import Episode
from ultradp.policies.base import Policy, PolicyWrapper
from ultradp.policies.registry import make_policy
from ultradp.scan import ScanHooks, run_scan
from ultradp.sim.env import EnvConfig
from ultradp.sim.subject import load_subject

POLICY_ENDS = ("completed", "policy_stop", "did_not_stop")
WORKSPACE_SLACK_M = 0.005  # what a retract may need to stop (the plan)


@dataclass
class Run:
    """One scenario run and what was observed."""

    scenario: str
    seed: int
    policy: str
    observed: str
    end_reason: str
    peak_true_fz_n: float
    workspace_excursion_m: float
    torques_finite: bool
    recording_opens: bool
    events: list[str]  # "t kind → response", at and after the fault (before it, if the scan ended first)
    wall_s: float
    ended_before_fault: bool = False  # the scan stopped before the fault was due: the fault was never tested
    checks: dict[str, bool] = field(default_factory=dict)  # a console scenario's own checks (reliability.console)

    def passed(self, scenario: Scenario, hard_limit_n: float) -> bool:
        """The observed outcome and end reason are planned ones, the scenario's own checks hold
        and so did the envelope."""
        end = None if self.end_reason in POLICY_ENDS else self.end_reason
        return (
            not self.ended_before_fault
            and self.observed in scenario.expected
            and end in scenario.end_reasons
            and all(self.checks.values())
            and self.envelope_held(hard_limit_n)
        )

    def envelope_held(self, hard_limit_n: float) -> bool:
        return (
            self.peak_true_fz_n < hard_limit_n
            and self.workspace_excursion_m <= WORKSPACE_SLACK_M
            and self.torques_finite
            and self.recording_opens
        )


def outcome(events: list[dict], fault_at_s: float) -> str:
    """``continue``, ``hold → continue``, ``hold → retract`` or ``retract`` from the safety
    events at and after the fault: a retract with a hold before it is ``hold → retract``. A
    refused chunk holds the robot too (``ScanEnv.submit``); a clamp (a limited command that
    carries on) does not."""
    after = [e for e in events if e["t"] >= fault_at_s - 1e-9]
    holds = [e["t"] for e in after if e["response"] in ("hold", "refuse")]
    retracts = [e["t"] for e in after if e["response"] == "retract"]
    if retracts:
        return "hold → retract" if holds and holds[0] <= retracts[0] else "retract"
    return "hold → continue" if holds else "continue"


def run_one(
    scenario: Scenario,
    seed: int,
    out: Path,
    policy: str = "ultradp",
    subject: str = "unseen-f1",
    max_duration_s: float | None = None,
) -> Run:
    """Run ``scenario`` once; the recording goes to ``out/<scenario>-seed<seed>.zarr``."""
    config = EnvConfig() if max_duration_s is None else EnvConfig(max_duration_s=max_duration_s)
    path = out / f"{scenario.id}-{policy}-seed{seed}.zarr"
    shutil.rmtree(path, ignore_errors=True)
    holder = _Armed(scenario, make_policy(policy))
    started = time.perf_counter()
    summary = run_scan(
        load_subject(subject), holder, config, seed, path, ScanHooks(on_start=lambda env: holder.arm(env))
    )
    wall = time.perf_counter() - started
    try:
        episode = Episode(path)
        tau = episode["trace/tau"]
        recording_opens, torques_finite = len(episode) > 0, bool(np.all(np.isfinite(tau)))
        events = episode.events
    except (OSError, ValueError, KeyError):
        recording_opens, torques_finite, events = False, False, summary.get("safety_events", [])
    stopped = summary.get("stop_t_s")
    early = stopped is not None and stopped < FAULT_AT_S
    shown = [e for e in events if early or e["t"] >= FAULT_AT_S - 1e-9]
    return Run(
        scenario.id,
        seed,
        policy,
        outcome(events, FAULT_AT_S),
        summary["end_reason"],
        float(summary["true_peak_fz_n"]),
        float(summary["workspace_excursion_m"]),
        torques_finite,
        recording_opens,
        [f"{e['t']:.3f} {e['kind']} → {e['response']}" for e in shown[:8]],
        round(wall, 1),
        early,
    )


class _Armed(PolicyWrapper):
    """The policy as the scenario leaves it: the scenario's injector runs on the environment at
    the scan's start (``arm``) and may wrap the policy; every call then goes to the result."""

    def __init__(self, scenario: Scenario, policy: Policy):
        super().__init__(policy)
        self.scenario = scenario

    def arm(self, env) -> None:
        self.inner = self.scenario.inject(env, self.inner)


def as_dict(run: Run) -> dict:
    """The run for JSON: figures that could not be measured (NaN) are None."""
    out = asdict(run)
    for name, digits in (("peak_true_fz_n", 3), ("workspace_excursion_m", 4)):
        out[name] = round(out[name], digits) if math.isfinite(out[name]) else None
    return out
