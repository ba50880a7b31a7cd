"""Evaluation throughput: closed-loop trials per hour, this version against an earlier one.

Runs ``ultradp eval --policy ultradp --subjects paper --trials 5 --workers 2``: 20 paired
paper-protocol trials of UltraDP, each beside the demonstrator's reference trial of the same
subject and seed (40 trials in all), and counts trials per wall-clock hour. The same command
runs from a git worktree of ``--baseline`` (default: the last commit before issue 31's speed
work) in the same run, with the same Python environment, and the ratio is reported: the
machines are shared and noisy, so only the ratio means much.

Each version first runs one untimed trial pair, so that numba compiles and caches its kernels
in that tree. Where a trial's time goes is measured on ``--breakdown-trials`` pairs per version
(this script, run from each tree with ``--breakdown-only``): wall seconds per
trial in the 1 kHz steps (physics, tissue, reference, safety, controller: ``ScanEnv.tick`` and
the compiled runs, in which physics and control are one call; ``benchmarks/sim_speed.py``
splits them), the observation images (wrist RGB-D and B-mode), the policy's queries, the
episode recorder, and the judge's measurements, each timed by wrapping those functions.

Prints a table and writes ``benchmarks/results/eval_throughput.json``.

    python benchmarks/eval_throughput.py [--baseline REV] [--breakdown-trials 1] [--out PATH]
"""

from __future__ import annotations

import ultradp  # noqa: F401  (selects MuJoCo's headless EGL backend, so it must precede `import mujoco`)

# isort: split
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from results_file import ROOT, baseline_worktree, current_revision, report, tree_environment

RESULTS = Path(__file__).parent / "results" / "eval_throughput.json"
BASELINE = "0822a40"  # main before issue 31 (the fused physics step)
EVAL = ["--policy", "ultradp", "--subjects", "paper", "--trials", "5", "--seed", "0", "--workers", "2"]
PARTS = ("steps", "images", "policy", "recorder", "judge")


def _evaluate(tree: Path, out: Path, *extra: str) -> float:
    """``ultradp eval`` from ``tree`` into ``out``; its wall time (s)."""
    t0 = time.perf_counter()
    command = [sys.executable, "-m", "ultradp.cli", "eval", *EVAL, *extra, "--out", str(out)]
    subprocess.run(command, cwd=tree, env=tree_environment(tree), check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _measure(tree: Path, folder: Path, pairs: int) -> tuple[dict, dict]:
    """From ``tree``: a warm-up trial pair (numba compiles and caches its kernels in the tree),
    the part-by-part breakdown (this script, run there), then the timed evaluation."""
    _evaluate(tree, folder / "warm-up", "--count", "1", "--trials", "1")
    script = [sys.executable, str(Path(__file__).resolve()), "--breakdown-only", "--breakdown-trials", str(pairs)]
    parts = subprocess.run(script, cwd=tree, env=tree_environment(tree), check=True, capture_output=True, text=True)
    wall = _evaluate(tree, folder / "eval")
    records = (folder / "eval" / "trials.jsonl").read_text().splitlines()
    run = {"trials": len(records), "wall_s": wall, "trials_per_hour": len(records) / wall * 3600}
    return run, json.loads(parts.stdout.splitlines()[-1])


def breakdown(pairs: int) -> dict:
    """Seconds per trial in each part (module docstring), for UltraDP and the demonstrator, on
    the first ``pairs`` subject-seed pairs of the paper protocol, in this process."""
    from ultradp.data import episode
    from ultradp.eval import harness
    from ultradp.sim import env, scene
    from ultradp.sim.population import subject_set

    spent: Counter = Counter()

    def timed(owner, name: str, part: str) -> None:
        function = getattr(owner, name)

        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[part] += time.perf_counter() - t0

        setattr(owner, name, wrapper)

    timed(env.ScanEnv, "tick", "steps")
    if hasattr(env.ScanEnv, "_compiled_ticks"):  # not in the baseline
        timed(env.ScanEnv, "_compiled_ticks", "steps")
    timed(scene.Scene, "render_camera", "images")
    timed(scene.Scene, "render_ultrasound", "images")
    for name in ("__init__", "add_observation", "add_chunk", "add_meshes", "add_traces", "add_events", "close"):
        timed(episode.EpisodeWriter, name, "recorder")
    timed(harness, "measure", "judge")
    make_policy = harness.make_policy

    def make_timed_policy(spec):
        policy = make_policy(spec)
        timed(policy, "act", "policy")
        return policy

    harness.make_policy = make_timed_policy
    subjects = subject_set("paper")
    per_policy = {}
    for name in ("expert", "ultradp"):
        spent.clear()
        t0 = time.perf_counter()
        for k in range(pairs):
            subject, trial = subjects[k % len(subjects)], k // len(subjects)
            job = {"subject": subject.model_dump(), "seed": 1000 * (k % len(subjects)) + trial, "policy": name}
            harness.run_trial({**job, "trial": trial, "start": "placed", "threads": 1, "reference": None})
        wall = (time.perf_counter() - t0) / pairs
        seconds = {part: spent[part] / pairs for part in PARTS}
        seconds["other"] = wall - sum(seconds.values())
        per_policy[name] = {"trial_s": wall, **{f"{part}_s": seconds[part] for part in (*PARTS, "other")}}
    return per_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=BASELINE, help="the earlier version (a git revision)")
    parser.add_argument("--breakdown-trials", type=int, default=1, help="pairs timed part by part, per version")
    parser.add_argument("--breakdown-only", action="store_true", help=argparse.SUPPRESS)  # the baseline's subprocess
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.breakdown_only:
        print(json.dumps(breakdown(args.breakdown_trials)))
        return
    with tempfile.TemporaryDirectory() as folder, baseline_worktree(args.baseline) as before:
        baseline_run, baseline_parts = _measure(before, Path(folder) / "runs-baseline", args.breakdown_trials)
        current_run, current_parts = _measure(ROOT, Path(folder) / "runs-current", args.breakdown_trials)
    results = {
        "baseline": args.baseline,
        "version": current_revision(),
        "protocol": " ".join(EVAL),
        "baseline_run": baseline_run,
        "current_run": current_run,
        "baseline_breakdown_s": baseline_parts,
        "current_breakdown_s": current_parts,
    }
    results["throughput_ratio"] = results["current_run"]["trials_per_hour"] / results["baseline_run"]["trials_per_hour"]
    results["load_average"] = os.getloadavg()[0]
    print(f"{'':<22}{'baseline':>12}{'current':>12}")
    for key in ("trials", "wall_s", "trials_per_hour"):
        print(f"{key:<22}{results['baseline_run'][key]:>12.1f}{results['current_run'][key]:>12.1f}")
    print(f"{'throughput ratio':<22}{results['throughput_ratio']:>24.2f}")
    print("seconds per trial (breakdown):")
    for policy in ("ultradp", "expert"):
        for part in ("trial", *PARTS, "other"):
            old = results["baseline_breakdown_s"][policy][f"{part}_s"]
            new = results["current_breakdown_s"][policy][f"{part}_s"]
            print(f"  {policy:<8}{part:<12}{old:>12.2f}{new:>12.2f}")
    report(args.out, results)


if __name__ == "__main__":
    main()
