"""A registered policy on a subject set, one trial per subject, judged: the success rate and
the failure types, printed and written as JSON. With the scripted straight sweep (it knows no
anatomy) this measures how hard the task is before anyone trains; with the expert, how good
the demonstrator is.

    python -m ultradp.eval.difficulty --set unseen [--policy scripted] [--limit N] [--workers 2] \
        --out runs/difficulty.json
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ultradp.data.episode import Episode
from ultradp.policies.registry import make_policy
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig
from ultradp.sim.population import subject_set
from ultradp.sim.subject import Subject


def _one(job: tuple[dict, int, str]) -> dict:
    subject_document, seed, policy_name = job
    subject = Subject.from_dict(subject_document)
    policy = make_policy(policy_name)
    config = EnvConfig(render_camera=False, mode=getattr(policy, "mode", "autonomous"))
    with tempfile.TemporaryDirectory() as folder:
        summary = run_scan(subject, policy, config, seed, Path(folder) / "e.zarr")
        corrections = len(Episode(Path(folder) / "e.zarr").attrs.get("policy_diagnostics", {}).get("corrections", []))
    return {
        "subject": subject.id,
        "seed": seed,
        **summary["verdict"],
        "end_reason": summary["end_reason"],
        "duration_s": summary["duration_s"],
        "mean_fz_n": summary["mean_fz_n"],
        "corrections": corrections,
        "touched": sorted(
            {p for e in summary["safety_events"] if e["kind"] == "robot_contact" for p in e["values"]["parts"]}
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="unseen")
    parser.add_argument("--policy", default="scripted")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    subjects = subject_set(args.set)[: args.limit]
    jobs = [(s.model_dump(), args.seed + i, args.policy) for i, s in enumerate(subjects)]
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        trials = list(pool.map(_one, jobs))
    failures = collections.Counter(t["failure"] or "success" for t in trials)
    result = {
        "set": args.set,
        "policy": args.policy,
        "trials": len(trials),
        "success_rate": sum(t["success"] for t in trials) / len(trials),
        "outcomes": dict(failures.most_common()),
        "per_trial": trials,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{args.policy} on {args.set}: {len(trials)} trials, success {result['success_rate']:.1%}")
    for outcome, count in failures.most_common():
        print(f"  {outcome:<24} {count:>4}  ({count / len(trials):.0%})")


if __name__ == "__main__":
    main()
