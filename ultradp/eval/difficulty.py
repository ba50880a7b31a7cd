"""How hard the task is, measured before anyone trains: the scripted straight sweep (it knows
no anatomy) on a subject set, judged. Prints the success rate and the failure types and
writes them as JSON.

    python -m ultradp.eval.difficulty --set unseen [--limit N] [--workers 2] --out runs/difficulty.json
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ultradp.policies.scripted import ScriptedPolicy
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig
from ultradp.sim.population import subject_set


def _one(job: tuple[dict, int]) -> dict:
    subject_document, seed = job
    from ultradp.sim.subject import Subject

    subject = Subject.from_dict(subject_document)
    with tempfile.TemporaryDirectory() as folder:
        summary = run_scan(subject, ScriptedPolicy(), EnvConfig(render_camera=False), seed, Path(folder) / "e.zarr")
    return {"subject": subject.id, "seed": seed, **summary["verdict"], "end_reason": summary["end_reason"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="unseen")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    subjects = subject_set(args.set)[: args.limit]
    jobs = [(s.model_dump(), args.seed) for s in subjects]
    with ProcessPoolExecutor(args.workers) as pool:
        trials = list(pool.map(_one, jobs))
    failures = collections.Counter(t["failure"] or "success" for t in trials)
    result = {
        "set": args.set,
        "trials": len(trials),
        "success_rate": sum(t["success"] for t in trials) / len(trials),
        "outcomes": dict(failures.most_common()),
        "per_trial": trials,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{args.set}: {len(trials)} trials, success {result['success_rate']:.1%}")
    for outcome, count in failures.most_common():
        print(f"  {outcome:<24} {count:>4}  ({count / len(trials):.0%})")


if __name__ == "__main__":
    main()
