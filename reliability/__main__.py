"""``python -m reliability [--seeds N] [--scenario ID …]``: run the campaign, write the report."""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
from pathlib import Path

from reliability import report
from reliability.campaign import run_one
from reliability.scenarios import BY_ID, SCENARIOS
from ultradp.control.safety import SafetyLimits

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reliability", description=__doc__)
    parser.add_argument("--seeds", type=int, default=3, help="trial seeds per scenario (0 … N-1)")
    parser.add_argument("--scenario", action="append", choices=sorted(BY_ID), help="only these (repeatable)")
    parser.add_argument("--max-duration", type=float, default=None, help="cap each scan (sim s)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs", help="folder of reliability.md/.json")
    args = parser.parse_args(argv)
    chosen = [BY_ID[i] for i in args.scenario] if args.scenario else [s for s in SCENARIOS if s.runnable]
    hard_limit = SafetyLimits().abort_force_n
    runs = []
    with tempfile.TemporaryDirectory(prefix="reliability-") as folder:
        for scenario in chosen:
            if not scenario.runnable:
                print(f"{scenario.id}: not implemented yet", flush=True)
                continue
            for seed in range(args.seeds):
                run = run_one(scenario, seed, Path(folder), max_duration_s=args.max_duration)
                verdict = "as planned" if run.passed(scenario, hard_limit) else "FINDING"
                print(f"{scenario.id} seed {seed}: {run.observed}, {run.end_reason}, peak true F_z "
                      f"{run.peak_true_fz_n:.2f} N, {run.wall_s} s wall: {verdict}", flush=True)  # fmt: skip
                runs.append(run)
    command = "python -m reliability " + shlex.join(argv if argv is not None else sys.argv[1:])
    report.write(runs, hard_limit, args.out / "reliability.md", args.out / "reliability.json", command.strip())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
