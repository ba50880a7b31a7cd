"""Per-policy results of the console's scans (GET /api/v1/results): every judged scan counts, a
figure a scan did not record (a NaN force) is left out of its statistics, never a 500."""

from __future__ import annotations

import pytest

from server.db import Database, ScanRow, migrate
from server.results import policy_results
from server.stats import describe


def scan_row(scan_id: str, state: str, **fields) -> ScanRow:
    """A scan of policy ``p`` in ``state``."""
    return ScanRow(
        id=scan_id,
        state=state,
        subject_id="default",
        subject={},
        policy="p",
        options={},
        created_by="t",
        software_version="0",
        **fields,
    )


def test_policy_results_count_every_judged_scan_and_skip_missing_figures(tmp_path):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    migrate(url)
    db = Database(url)
    rows = [("succeeded", {"success": True, "failure": False, "clear_and_centred_fraction": 0.9}, 6.0),
            ("failed", {"success": False, "failure": True, "clear_and_centred_fraction": 0.3}, None),  # NaN F_z
            ("failed", None, 2.0)]  # fmt: skip
    with db.session() as s:
        for k, (state, verdict, max_fz) in enumerate(rows):
            summary = {"max_fz_n": max_fz, "duration_s": 10.0 + k, **({"verdict": verdict} if verdict else {})}
            s.add(scan_row(f"s{k}", state, summary=summary))
        s.add(scan_row("live", "running"))
    result = policy_results(db)["policies"]["p"]
    assert (result["scans"], result["successes"], result["failures"], result["success_rate"]) == (2, 1, 1, 0.5)
    assert result["max_fz_n"] == {"mean": 6.0, "sd": 0.0, "n": 1}
    assert result["clear_and_centred_fraction"]["mean"] == pytest.approx(0.6)
    assert result["duration_s"] == describe([10.0, 11.0])


def test_a_scan_the_clinician_aborted_counts_apart_never_as_a_failure(tmp_path):
    """Issue 28, item 4: an aborted scan (its verdict says so, or, recorded before verdicts did,
    its end reason) is counted as aborted and left out of the success rate."""
    url = f"sqlite:///{tmp_path / 'r.db'}"
    migrate(url)
    db = Database(url)
    with db.session() as s:
        s.add(scan_row("ok", "succeeded", summary={"verdict": {"success": True, "failure": None}}))
        s.add(scan_row("bad", "failed", summary={"verdict": {"success": False, "failure": "overshot"}}))
        aborted = {"success": False, "failure": None, "aborted": True}
        s.add(scan_row("stop", "aborted", summary={"end_reason": "abort_request", "verdict": aborted}))
        older = {"success": False, "failure": "safety abort", "safety_limit_hit": True}  # as judged before
        s.add(scan_row("old", "aborted", summary={"end_reason": "robot_stop", "verdict": older}))
    result = policy_results(db)["policies"]["p"]
    assert (result["scans"], result["successes"], result["failures"], result["aborted"]) == (4, 1, 1, 2)
    assert result["success_rate"] == 0.5
