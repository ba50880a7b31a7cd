"""Per-policy results of the scans this console ran: the automatic proxy (the judge's verdicts
and the controller's figures), apart from the questionnaires and the blinded ratings."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import select

from server.db import Database, ScanRow
from server.manager import TERMINAL
from server.stats import describe
from ultradp.task import OPERATOR_ENDS


def policy_results(db: Database) -> dict[str, Any]:
    """Per policy, over its finished scans that have a verdict: how many, how many the judge
    called a success (docs/evaluation.md) and a failure, how many the operator or the system
    ended (``aborted``: a clinician's abort, the robot's stop, a shutdown; never a failure), the
    success rate over the scans not aborted, and mean/sd/n of the clear-and-centred fraction,
    the maximum F_z (N) and the duration (s), over the scans that recorded each (n says how many)."""
    with db.session() as s:
        rows = s.execute(select(ScanRow.policy, ScanRow.summary).where(ScanRow.state.in_(TERMINAL))).all()
    by_policy: dict[str, list[dict[str, Any]]] = {}
    for policy, summary in rows:
        if summary and summary.get("verdict"):
            by_policy.setdefault(policy, []).append(summary)
    out = {}
    for policy, summaries in sorted(by_policy.items()):
        verdicts = [s["verdict"] for s in summaries]
        successes = sum(bool(v["success"]) for v in verdicts)
        aborted = sum(aborted_verdict(s) for s in summaries)
        judged = len(summaries) - aborted
        out[policy] = {
            "scans": len(summaries),
            "successes": successes,
            "failures": sum(
                bool(v["failure"]) and not aborted_verdict(s) for s, v in zip(summaries, verdicts, strict=True)
            ),
            "aborted": aborted,
            "success_rate": successes / judged if judged else None,
            "clear_and_centred_fraction": describe(_numbers(v.get("clear_and_centred_fraction") for v in verdicts)),
            "max_fz_n": describe(_numbers(s.get("max_fz_n") for s in summaries)),
            "duration_s": describe(_numbers(s.get("duration_s") for s in summaries)),
        }
    return {"source": "the judge's verdicts of this console's finished scans (docs/evaluation.md)", "policies": out}


def aborted_verdict(summary: dict[str, Any]) -> bool:
    """Whether the operator or the system ended the scan (``ultradp.task.OPERATOR_ENDS``); a
    verdict recorded before verdicts said so is read from its end reason."""
    return bool(summary["verdict"].get("aborted", summary.get("end_reason") in OPERATOR_ENDS))


def _numbers(values) -> list[float]:
    """The finite numbers among ``values``: a scan whose sensor read NaN records its maximum
    force as null, and counts in the scans, not in the force's statistics."""
    return [float(v) for v in values if isinstance(v, int | float) and math.isfinite(v)]
