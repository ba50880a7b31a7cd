"""``python -m reliability [--seeds N] [--scenario ID …]``: run the campaign (the plan's fault
scenarios, lockstep and through a live console, the fuzzing and security rows, then the load test
and the soak), write the report."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
from pathlib import Path

from reliability import fuzz, load, report, security
from reliability.campaign import run_one
from reliability.console import run_console
from reliability.scenarios import BY_ID, SCENARIOS
from ultradp.control.safety import SafetyLimits

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reliability", description=__doc__)
    parser.add_argument("--seeds", type=int, default=3, help="trial seeds per scenario (0 … N-1)")
    parser.add_argument("--scenario", action="append", choices=sorted(BY_ID), help="only these (repeatable)")
    parser.add_argument("--max-duration", type=float, default=None, help="cap each lockstep scan (sim s)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs", help="folder of reliability.md/.json")
    parser.add_argument("--soak-scans", type=int, default=20, help="consecutive scans of the soak (0: no soak)")
    parser.add_argument("--load-scans", type=int, default=3, help="scans run under load (0: no load test)")
    parser.add_argument(
        "--fuzz-examples",
        type=int,
        default=50,
        help="schemathesis examples per operation and mode (50 ≈ 2 000 cases; the long run: 500)",
    )
    parser.add_argument("--fuzz-sequences", type=int, default=200, help="stateful random sequences (0: none)")
    parser.add_argument("--no-security", action="store_true", help="leave out the security rows and the fuzzing")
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
                if scenario.console:
                    run = run_console(scenario, seed, Path(folder))
                else:
                    run = run_one(scenario, seed, Path(folder), max_duration_s=args.max_duration)
                verdict = "as planned" if run.passed(scenario, hard_limit) else "FINDING"
                print(
                    f"{scenario.id} seed {seed}: {run.observed}, {run.end_reason}, peak true F_z "
                    f"{run.peak_true_fz_n:.2f} N, {run.wall_s} s wall: {verdict}",
                    flush=True,
                )
                runs.append(run)
        extras = {}
        if not args.no_security:
            extras["fuzz"] = fuzz.fuzz(Path(folder), examples=args.fuzz_examples, stateful_steps=args.fuzz_sequences)
            extras["security"] = security.security_checks(Path(folder))
            for row in extras["fuzz"]["rows"] + extras["security"]["rows"]:
                print(f"{row['id']}: {row['cases']} cases, {'held' if row['held'] else 'NOT HELD'}", flush=True)
        if args.load_scans:
            extras["load"] = load.load_viewers(Path(folder), scans=args.load_scans)
            print(f"load: {json.dumps({k: v for k, v in extras['load'].items()})}", flush=True)
        if args.soak_scans:
            extras["soak"] = load.soak(
                Path(folder), scans=args.soak_scans, baseline=min(load.SOAK_BASELINE_SCAN, args.soak_scans)
            )
            print(
                f"soak: growth {extras['soak']['rss_growth_mb']} MB, files {extras['soak']['open_files']}, "
                f"held {extras['soak']['held']}",
                flush=True,
            )
    command = "python -m reliability " + shlex.join(argv if argv is not None else sys.argv[1:])
    args.out.mkdir(parents=True, exist_ok=True)
    report.write(runs, hard_limit, args.out / "reliability.md", args.out / "reliability.json", command.strip(), extras)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
