"""The reliability campaign (issue 12): its scenarios say what the committed plan says, its
outcome judge reads safety events correctly, and a reduced campaign (one seed, short scans,
the default policy) runs as planned inside the envelope. The full campaign: make test-reliability."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from reliability.campaign import outcome, run_one
from reliability.console import run_console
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


REDUCED = ("ft-spike", "ft-nan", "us-dropped", "camera-nan", "policy-nan", "policy-outside", "cough", "link-contact")


@pytest.mark.parametrize("scenario_id", REDUCED)
def test_a_reduced_campaign_runs_as_planned_inside_the_envelope(scenario_id, tmp_path):
    scenario = BY_ID[scenario_id]
    run = run_one(scenario, seed=0, out=tmp_path, max_duration_s=12.0)
    limit = SafetyLimits().abort_force_n
    assert run.envelope_held(limit), run
    assert run.passed(scenario, limit), run


@pytest.mark.slow  # paced, ≈ 2 min: make test-slow
@pytest.mark.parametrize("scenario_id", ["disk-full", "robot-process-dies"])
def test_console_faults_end_as_planned_inside_the_envelope(scenario_id, tmp_path):
    """Through a live, paced console: the disk filled at 8 s retracts (``safety:recording``) and
    keeps the recording readable; a robot process killed at 8 s fails its scan (``crash``) and
    the next scan runs. (The full set, three seeds each: make test-reliability.)"""
    scenario = BY_ID[scenario_id]
    run = run_console(scenario, seed=0, out=tmp_path)
    assert run.end_reason in scenario.end_reasons and run.checks and all(run.checks.values()), run
    assert run.observed.split(" → ")[-1] == scenario.expected[0].split(" → ")[-1], run  # holds for lag may precede
    assert run.envelope_held(SafetyLimits().abort_force_n), run


@pytest.mark.slow  # paced, ≈ 2 min: make test-slow
def test_a_short_soak_keeps_memory_and_open_files_and_viewers_get_every_event(tmp_path):
    """The reduced load and soak rows: 3 viewers and 2 pollers through one short paced scan, then
    6 short scans on one console with its processes' memory and open files read after each, the
    last against the third (the full rows, 10 viewers and 20 scans against the fifth: make
    test-reliability). Before decision 47 the robot process grew ≈ 5 MB per scan."""
    from reliability import load

    loaded = load.load_viewers(tmp_path, scans=1, viewers=3, pollers=2, max_duration_s=5.0)
    assert loaded["viewers_with_every_event"] == 3 and loaded["poll_errors"] == 0, loaded
    assert loaded["poll_requests_per_s"] > 1.0, loaded  # two pollers at 5 Hz while a scan ran
    soaked = load.soak(tmp_path, scans=6, max_duration_s=4.0, baseline=3)
    assert set(soaked["rss_growth_mb"]) >= {"server", "robot", "writer", "policy"}, soaked
    assert soaked["held"], {k: soaked[k] for k in ("rss_growth_mb", "open_files", "end_reasons")}


def test_the_report_shows_fuzzing_security_load_and_soak(tmp_path):
    from reliability import report

    extras = {
        "fuzz": {"rows": [{"id": "fuzz-stateless", "cases": 2100, "status_5xx": 0, "problems_without_field": 0,
                           "state_changed_by_rejection": 1, "held": False, "failures": ["POST /subjects: changed"]}],
                 "held": False},
        "security": {"rows": [{"id": "auth-matrix", "what": "every route × bad credentials", "cases": 266,
                               "held": True, "failures": []}], "held": True},
        "load": {"viewers": 10, "pollers": 2, "scans": 3, "lag_p99_ms": 12.5, "max_lag_ms": 40.0, "lag_holds": 0,
                 "skipped_steps": 0, "end_reasons": ["did_not_stop"], "viewers_with_every_event": 10,
                 "frames_per_viewer_per_s": 9.8, "poll_requests_per_s": 9.9, "poll_p99_ms": 20.0, "poll_errors": 0,
                 "held": True},
        "soak": {"scans": 6, "baseline_scan": 5, "end_reasons": ["did_not_stop"] * 6,
                 "rss_growth_mb": {"robot": 12.3}, "open_files": {"robot": [19, 19]}, "held": False,
                 "samples": [{"after_scan": k, "robot": {"rss_mb": 1300.0 + k, "open_files": 19}}
                             for k in range(1, 7)]},
    }  # fmt: skip
    doc = report.write([], 15.0, tmp_path / "r.md", tmp_path / "r.json", "python -m reliability", extras)
    text = (tmp_path / "r.md").read_text()
    assert "| `fuzz-stateless` |" in text and "1 rejections that changed state" in text and "**no**" in text
    assert "| `auth-matrix` | every route × bad credentials | 266 | yes |" in text
    assert "| per-step lag behind the wall clock, p99 (worst scan) | 12.5 ms | ≤ 50 ms |" in text
    assert "**not held**" in text and "| robot | 1305.0 | 1306.0 | +12.30 | 19 / 19 |" in text
    assert doc["soak"]["held"] is False and json.loads((tmp_path / "r.json").read_text())["load"]["held"] is True


def test_a_console_scan_that_ends_before_its_fault_is_reported_as_it_ended(tmp_path):
    """The campaign's first full run reported such scans as ``continue`` with no end reason:
    the row of the scan that ended while the runner waited for the fault's time was dropped."""
    import httpx

    from reliability.console import Trial, _observed

    ended = {
        "id": "s1",
        "state": "failed",
        "end_reason": "safety:robot_contact",
        "metrics": {"sim_time_s": 4.4},
        "summary": {"stop_t_s": 4.45},
        "safety_events": [{"t": 4.45, "kind": "robot_contact", "response": "retract", "values": {}}],
    }

    class Console:  # the API of a console whose scan has already ended
        data = tmp_path

        @staticmethod
        def client(role: str) -> httpx.Client:
            return httpx.Client(
                transport=httpx.MockTransport(lambda request: httpx.Response(200, json=ended)),
                base_url="http://console",
            )

    trial = Trial(Console(), seed=1, scan_id="s1")
    with pytest.raises(RuntimeError, match="before 8"):
        trial.until_sim(8.0)
    run = _observed(BY_ID["abort-mid-scan"], trial, wall_s=1.0)
    assert run.ended_before_fault and run.end_reason == "safety:robot_contact"
    assert not run.passed(BY_ID["abort-mid-scan"], SafetyLimits().abort_force_n)


def test_a_vanishing_client_whose_scan_ended_first_stops_beating(tmp_path):
    """The second full run's log: the heartbeat thread of `client-vanishes` kept posting to a
    console already stopped (connection refused) when its scan had ended before the fault."""
    import threading
    import time

    import httpx

    from reliability.console import Trial, client_vanishes

    ended = {
        "id": "s1",
        "state": "failed",
        "end_reason": "safety:robot_contact",
        "metrics": {"sim_time_s": 4.4},
        "summary": {},
        "safety_events": [],
    }
    heartbeats = []

    def answer(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/heartbeat"):
            heartbeats.append(time.monotonic())
        return httpx.Response(200, json=ended)

    class Console:
        data = tmp_path

        @staticmethod
        def client(role: str) -> httpx.Client:
            return httpx.Client(transport=httpx.MockTransport(answer), base_url="http://console")

    trial = Trial(Console(), seed=2, scan_id="s1")
    trial.start = lambda **options: None  # the scan is already running (and has ended)
    with pytest.raises(RuntimeError, match="before 8"):
        client_vanishes(trial)
    assert not [t for t in threading.enumerate() if t.name.endswith("(beat)")]
    count = len(heartbeats)
    time.sleep(0.7)  # longer than a beat's period
    assert len(heartbeats) == count
