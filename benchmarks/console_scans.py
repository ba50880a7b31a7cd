"""Console scans end like evaluated ones: paced scans of unseen subjects through a live console.

A real console (``ultradp serve``, paced to the wall clock, SQLite) is given the first
``--count`` subjects of the ``unseen`` population (``POST /api/v1/subjects``) and runs one scan of
each with ``--policy`` (seed k for the k-th subject, the probe placed as in evaluation,
docs/control.md "The start"), one after the other, as a clinician would start them; for each,
the end reason, the judge's verdict (success, failure type, stop offset from the bifurcation)
and the scan's duration. The goal (issue 27): at least 9 of 10 end by ``policy_stop``.

    python benchmarks/console_scans.py [--count 10] [--policy ultradp]

Writes ``benchmarks/results/console_scans.json``; about a minute of wall time per scan.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from results_file import report

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from reliability.live import TERMINAL, LiveServer  # noqa: E402  (``ultradp serve`` on a free port)
from ultradp.sim.population import subject_set  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "console_scans.json"


def run(count: int, policy: str, timeout_s: float = 300.0) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        # the console warms the policy its scans name
        server = LiveServer(Path(folder) / "console", "--default-policy", policy).start(timeout_s=180.0)
        try:
            with server.client("clinician") as client:
                for k, subject in enumerate(subject_set("unseen")[:count]):
                    client.post("/subjects", json=subject.model_dump(mode="json")).raise_for_status()
                    started = time.monotonic()
                    response = client.post(
                        "/scans", json={"subject": subject.id, "policy": policy, "options": {"seed": k}}
                    )
                    response.raise_for_status()
                    scan_id = response.json()["id"]
                    while (row := client.get(f"/scans/{scan_id}").json())["state"] not in TERMINAL:
                        if time.monotonic() - started > timeout_s:
                            raise TimeoutError(f"scan {scan_id} of {subject.id} still running after {timeout_s} s")
                        time.sleep(0.5)
                    verdict = row.get("verdict") or {}
                    rows.append(
                        {
                            "subject": subject.id,
                            "seed": k,
                            "state": row["state"],
                            "end_reason": row["end_reason"],
                            "success": verdict.get("success"),
                            "failure": verdict.get("failure"),
                            "stop_offset_mm": _mm(verdict.get("stop_offset_m")),
                            "duration_s": row["metrics"].get("sim_time_s"),
                            "wall_s": round(time.monotonic() - started, 1),
                        }
                    )
                    print(rows[-1], flush=True)
        finally:
            server.kill()
    stops = sum(r["end_reason"] == "policy_stop" for r in rows)
    return {
        "policy": policy,
        "scans": len(rows),
        "policy_stops": stops,
        "successes": sum(bool(r["success"]) for r in rows),
        "goal_policy_stops": f">= {int(0.9 * len(rows))} of {len(rows)}",
        "met": stops >= 0.9 * len(rows),
        "rows": rows,
    }


def _mm(metres: float | None) -> float | None:
    return None if metres is None else round(1e3 * metres, 2)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=10, help="the first N unseen subjects, one scan each")
    parser.add_argument("--policy", default="ultradp", help="registered policy")
    args = parser.parse_args()
    results = run(args.count, args.policy)
    print(f"{'subject':<16}{'end reason':<16}{'verdict':<16}{'stop (mm)':>10}{'sim s':>8}")
    for r in results["rows"]:
        verdict = "success" if r["success"] else (r["failure"] or "—")
        stop = "—" if r["stop_offset_mm"] is None else f"{r['stop_offset_mm']:+.1f}"
        print(f"{r['subject']:<16}{r['end_reason'] or '—':<16}{verdict:<16}{stop:>10}{r['duration_s'] or 0:>8.1f}")
    report(RESULTS, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
