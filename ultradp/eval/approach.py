"""The in-air approach: how far a policy moves along the neck in its first seconds, against
where it started (``ultradp approach``).

The scans start blind (docs/control.md, "The start"): above the *nominal* placement's start
point, so the probe starts anywhere from about 0 to 60 mm above the trial's clavicle (the
placement's ±30 mm along the table; decision 9). The demonstrator first moves in the air to
20–30 mm up the neck (docs/expert.md), so a policy that reads the wrist camera moves by an
amount that falls as its start height rises (a slope near −1 once aligned, about −0.5 after 3 s
for BC), and one that ignores the camera moves the same whatever its start (slope ≈ 0). A start
a few millimetres above the clavicle, kept, puts the probe's housing on the chest (the torso
aborts of docs/results-discussion.md).

Height is the image plane's position along the CCA from the clavicle (the ground truth's
``plane_s_m``, the height the expert aligns; mm), at the start and at ``duration_s``, when a
lockstep scan is cut (its retract is not counted)."""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ultradp.policies.base import Policy
from ultradp.scan import ScanHooks, run_scan
from ultradp.sim.env import EnvConfig, Observation, ScanEnv, StartPlacement
from ultradp.sim.subject import Subject


@dataclass(frozen=True)
class ApproachTrial:
    seed: int
    start_mm: float  # image plane along the CCA from the clavicle at t = 0
    end_mm: float  # … at duration_s
    end_reason: str | None


def approach_trials(policy: Policy, subject: Subject, seeds: list[int], duration_s: float = 3.0) -> list[ApproachTrial]:
    """One lockstep scan per seed of ``policy`` (reset by each) on ``subject``, cut at
    ``duration_s`` of sim time, with its start and end heights along the neck."""
    with tempfile.TemporaryDirectory(prefix="approach-") as folder:
        return [_approach(policy, subject, seed, duration_s, Path(folder) / f"{seed}.zarr") for seed in seeds]


def _approach(policy: Policy, subject: Subject, seed: int, duration_s: float, path: Path) -> ApproachTrial:
    heights: list[float] = []

    def record(env: ScanEnv, _obs: Observation | None = None) -> None:
        if env.time <= duration_s + 1e-9:  # not the retract that follows the cut
            heights.append(env.truth.plane_s_m * 1000.0)

    config = EnvConfig(max_duration_s=duration_s, start=StartPlacement(mode="blind"))  # starts spread by placement
    summary = run_scan(subject, policy, config, seed, path, ScanHooks(on_start=record, on_observation=record))
    return ApproachTrial(seed, heights[0], heights[-1], summary.get("end_reason"))


def approach_fit(trials: list[ApproachTrial]) -> dict:
    """Least-squares line of the motion along the neck (end − start, mm) on the start height:
    ``slope`` (−1: goes to one height whatever the start; 0: ignores it), ``intercept_mm``,
    ``aligns_to_mm`` (the start height it would not move from; None unless the slope is
    negative) and the correlation."""
    start = np.array([t.start_mm for t in trials])
    motion = np.array([t.end_mm - t.start_mm for t in trials])
    slope, intercept = np.polyfit(start, motion, 1)
    return {
        "trials": len(trials),
        "slope": float(slope),
        "intercept_mm": float(intercept),
        "aligns_to_mm": float(-intercept / slope) if slope < 0 else None,
        "correlation": float(np.corrcoef(start, motion)[0, 1]),
        "per_trial": [asdict(t) for t in trials],
    }
