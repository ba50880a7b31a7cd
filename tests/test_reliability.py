"""The reliability campaign (issue 12): its scenarios say what the committed plan says, its
outcome judge reads safety events correctly, and a reduced campaign (one seed, short scans,
the default policy) runs as planned inside the envelope. The full campaign: make test-reliability."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from reliability.campaign import outcome, run_one
from reliability.scenarios import BY_ID, OUTCOMES, SCENARIOS
from ultradp.control.safety import SafetyLimits

PLAN = Path(__file__).resolve().parents[1] / "docs" / "reliability-plan.md"
FAULT_GROUPS = ("Sensor faults", "Policy faults", "Subject faults", "Console faults")


def planned_rows() -> dict[str, tuple[str, str]]:
    """id → (expected outcome text, end reason text) from the plan's four fault tables."""
    rows, group = {}, None
    for line in PLAN.read_text().splitlines():
        if line.startswith("## "):
            group = line[3:].strip()
        elif group in FAULT_GROUPS and line.startswith("| ") and not line.startswith("| id "):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = (cells[3], cells[4])
    return rows


def test_the_scenarios_are_the_plans_with_its_end_reasons():
    rows = planned_rows()
    assert set(rows) == set(BY_ID)
    for scenario in SCENARIOS:
        expected_text, end_text = rows[scenario.id]
        named = re.findall(r"`([^`]+)`", end_text.split("/")[-1])
        planned = [None] * ("policy's own" in end_text) + [n for n in named if n != "interrupted"]
        assert set(scenario.end_reasons) == set(planned) or scenario.group == "console", scenario.id
        for word in scenario.expected:
            assert word in OUTCOMES, scenario.id
            first = word.split(" → ")[0]
            assert first in expected_text, (scenario.id, word, expected_text)


def _event(t: float, response: str, kind: str = "x") -> dict:
    return {"t": t, "kind": kind, "response": response}


def test_the_outcome_judge_reads_the_events_after_the_fault():
    assert outcome([], 8.0) == "continue"
    assert outcome([_event(2.0, "hold")], 8.0) == "continue"  # before the fault: not the fault's
    assert outcome([_event(8.0, "clamp")], 8.0) == "continue"
    assert outcome([_event(8.0, "hold"), _event(8.3, "hold")], 8.0) == "hold → continue"
    assert outcome([_event(8.0, "refuse"), _event(9.0, "retract")], 8.0) == "hold → retract"
    assert outcome([_event(8.001, "retract")], 8.0) == "retract"


REDUCED = ("ft-spike", "ft-nan", "ft-nan-brief", "joint-nan-brief", "policy-nan", "policy-outside")


@pytest.mark.parametrize("scenario_id", REDUCED)
def test_a_reduced_campaign_runs_as_planned_inside_the_envelope(scenario_id, tmp_path):
    scenario = BY_ID[scenario_id]
    run = run_one(scenario, seed=0, out=tmp_path, max_duration_s=12.0)
    limit = SafetyLimits().abort_force_n
    assert run.envelope_held(limit), run
    assert run.passed(scenario, limit), run
