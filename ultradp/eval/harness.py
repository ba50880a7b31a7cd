"""``ultradp eval``: registered policies closed-loop on a subject set, judged and summarised.

Trials are paired across policies: trial j of subject i has the seed ``seed + 1000·i + j``
for every policy, so every policy meets the same subjects, placements, breathing phases and
sensor noise. Each trial runs in lockstep in a spawned worker process, is judged
(:func:`ultradp.eval.judge.judge_episode`) and appended to ``<out>/trials.jsonl`` as soon as it
ends; a rerun skips the trials already there (resumable). The summary per policy: success rate
with a 95 % Wilson interval, failure types, mean and max F_z, the mean contact-force rate
(brief §6), duration and safety events; between two policies, the paired difference in
success with McNemar's exact test.

    ultradp eval --policy ultradp --policy bc --subjects paper [--trials 5] [--out runs/eval]
    ultradp eval --policy expert --population ultradp/sim/populations/unseen.json --count 100
    ultradp eval --policy scripted --subjects unseen --trials 1    # how hard the task is untrained
"""

from __future__ import annotations

import itertools
import json
import math
import multiprocessing
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt
from scipy.stats import binomtest

from ultradp.data.episode import Episode
from ultradp.policies.registry import make_policy
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig
from ultradp.sim.subject import Subject


def force_rate_n_per_s(episode: Episode, start_index: int, stop_index: int) -> float:
    """Mean |dF_z/dt| over the scan period (brief §6): measured F_z low-passed (zero-phase,
    2nd-order Butterworth, 2 Hz) and sampled at 10 Hz. The recorded controller trace is at
    100 Hz, which a 2 Hz low-pass leaves exact for this purpose."""
    t = episode["trace/t"]
    fz = episode["trace/wrench_measured"][:, 2]
    obs_t = episode["obs/t"]
    if len(t) < 16 or stop_index <= start_index:
        return float("nan")
    rate = 1.0 / float(np.median(np.diff(t)))
    b, a = butter(2, 2.0 / (rate / 2))
    smooth = filtfilt(b, a, fz)
    samples = np.interp(obs_t[start_index : stop_index + 1], t, smooth)
    return float(np.mean(np.abs(np.diff(samples)) / 0.1)) if len(samples) > 1 else float("nan")


def run_trial(job: dict) -> dict:
    """One judged trial; ``job``: subject (document), seed, policy (name), trial (index)."""
    subject = Subject.from_dict(job["subject"])
    policy = make_policy(job["policy"])
    if "torch" in sys.modules:  # a learned policy: the workers share the cores
        sys.modules["torch"].set_num_threads(job.get("threads", 1))
    config = EnvConfig(mode=getattr(policy, "mode", "autonomous"))
    with tempfile.TemporaryDirectory() as folder:
        summary = run_scan(subject, policy, config, job["seed"], Path(folder) / "e.zarr")
        episode = Episode(Path(folder) / "e.zarr")
        verdict = episode.attrs["verdict"]
        rate = force_rate_n_per_s(episode, verdict["scan_start_index"] or 0, verdict["stop_index"] or 0)
        corrections = episode.attrs.get("policy_diagnostics", {}).get("corrections")
    touched = {p for e in summary["safety_events"] if e["kind"] == "robot_contact" for p in e["values"]["parts"]}
    return {
        "policy": job["policy"],
        "subject": subject.id,
        "trial": job["trial"],
        "seed": job["seed"],
        **summary["verdict"],
        "end_reason": summary["end_reason"],
        "duration_s": summary["duration_s"],
        "mean_fz_n": summary["mean_fz_n"],
        "max_fz_n": summary["max_fz_n"],
        "force_rate_n_per_s": rate,
        "safety_events": sum(e["response"] in ("hold", "retract") for e in summary["safety_events"]),
        "touched": sorted(touched),  # body parts a robot link touched (robot_contact events)
        **({"corrections": len(corrections)} if corrections is not None else {}),  # the expert's (docs/expert.md)
    }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def summarise(trials: list[dict]) -> dict:
    """Per-policy figures and paired comparisons (module docstring)."""
    by_policy: dict[str, list[dict]] = {}
    for t in trials:
        by_policy.setdefault(t["policy"], []).append(t)
    summary = {}
    for name, rows in by_policy.items():
        wins = sum(r["success"] for r in rows)
        failures: dict[str, int] = {}
        for r in rows:
            failures[r["failure"] or "success"] = failures.get(r["failure"] or "success", 0) + 1
        summary[name] = {
            "trials": len(rows),
            "success_rate": wins / len(rows),
            "success_ci95": wilson_interval(wins, len(rows)),
            "outcomes": failures,
            "clear_and_centred": float(np.mean([r["clear_and_centred_fraction"] for r in rows])),
            "mean_fz_n": float(np.mean([r["mean_fz_n"] for r in rows])),
            "max_fz_n": float(np.max([r["max_fz_n"] for r in rows])),
            "force_rate_n_per_s": float(np.nanmean([r["force_rate_n_per_s"] for r in rows])),
            "duration_s": float(np.mean([r["duration_s"] for r in rows])),
            "safety_events": int(sum(r["safety_events"] for r in rows)),
        }
    paired = {}
    for a, b in itertools.combinations(sorted(by_policy), 2):
        ka = {(r["subject"], r["seed"]): r["success"] for r in by_policy[a]}
        kb = {(r["subject"], r["seed"]): r["success"] for r in by_policy[b]}
        common = sorted(set(ka) & set(kb))
        only_a = sum(ka[k] and not kb[k] for k in common)
        only_b = sum(kb[k] and not ka[k] for k in common)
        p = binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0
        paired[f"{a} vs {b}"] = {"pairs": len(common), "only_first_succeeds": only_a, "only_second_succeeds": only_b,
                                 "mcnemar_p": float(p)}  # fmt: skip
    return {"policies": summary, "paired": paired}


def evaluate(policies: list[str], subjects: list[Subject], trials: int, seed: int, out: Path, workers: int = 2,
             progress=None) -> dict:  # fmt: skip
    """Run (or resume) every trial; writes ``trials.jsonl`` and ``summary.json`` under ``out``."""
    for name in policies:  # fail before any work on an unknown name or a missing checkpoint
        make_policy(name)
    out.mkdir(parents=True, exist_ok=True)
    threads = max(1, (os.cpu_count() or 1) // workers)
    records = out / "trials.jsonl"
    done = [json.loads(line) for line in records.read_text().splitlines()] if records.is_file() else []
    have = {(r["policy"], r["subject"], r["seed"]) for r in done}
    jobs = [
        {"subject": s.model_dump(), "seed": seed + 1000 * i + j, "policy": name, "trial": j, "threads": threads}
        for i, s in enumerate(subjects)
        for j in range(trials)
        for name in policies
        if (name, s.id, seed + 1000 * i + j) not in have
    ]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_trial, job) for job in jobs]
        for future in as_completed(futures):
            record = future.result()
            done.append(record)
            with records.open("a") as f:
                f.write(json.dumps(record) + "\n")
            if progress:
                progress(len(done), len(done) + sum(not f.done() for f in futures))
    wanted = {(name, s.id) for name in policies for s in subjects}
    summary = summarise([r for r in done if (r["policy"], r["subject"]) in wanted])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
