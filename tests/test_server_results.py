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
