"""Per-policy results of the scans this console ran: the automatic proxy (the judge's verdicts
and the controller's figures), apart from the questionnaires and the blinded ratings."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import select

from server.db import Database, ScanRow
from server.manager import TERMINAL
from server.stats import describe


def policy_results(db: Database) -> dict[str, Any]:
    """Per policy, over its finished scans that have a verdict: how many, how many the judge
    called a success (docs/evaluation.md) and a failure, the success rate, and mean/sd/n of the
    clear-and-centred fraction, the maximum F_z (N) and the duration (s), over the scans that
    recorded each (n says how many)."""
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
        out[policy] = {
            "scans": len(summaries),
            "successes": successes,
            "failures": sum(bool(v["failure"]) for v in verdicts),
            "success_rate": successes / len(summaries),
            "clear_and_centred_fraction": describe(_numbers(v.get("clear_and_centred_fraction") for v in verdicts)),
            "max_fz_n": describe(_numbers(s.get("max_fz_n") for s in summaries)),
            "duration_s": describe(_numbers(s.get("duration_s") for s in summaries)),
        }
    return {"source": "the judge's verdicts of this console's finished scans (docs/evaluation.md)", "policies": out}


def _numbers(values) -> list[float]:
    """The finite numbers among ``values``: a scan whose sensor read NaN records its maximum
    force as null, and counts in the scans, not in the force's statistics."""
    return [float(v) for v in values if isinstance(v, int | float) and math.isfinite(v)]
