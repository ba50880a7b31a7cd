"""``ultradp eval``: registered policies closed-loop on a subject set, judged and measured.

Trials are paired across policies: trial j of subject i has the seed ``seed + 1000·i + j``
for every policy, so every policy meets the same subjects, placements, breathing phases and
sensor noise. The scripted expert scans every (subject, seed) first: its scan is the
reference video of the SSIM metric (kept as ``<out>/references/<subject>-<seed>.npz``, the
scan period's frames and their offsets from the bifurcation) and its trial is recorded as the ``expert``'s. Each
trial runs in lockstep in a spawned worker process (or a Ray task: :mod:`ultradp.pools`), is judged
(:func:`ultradp.task.judge_episode`), measured (:mod:`ultradp.eval.metrics`) and
appended to ``<out>/trials.jsonl`` as soon as it ends; a rerun skips the trials already there
(resumable). The summary per policy: success rate with a 95 % Wilson interval, failure types,
landmark distance to the image centre (by the landmark network and by ground truth), SSIM with
the expert's video at the same places along the artery (and the share of frames that had one),
the expert-score proxy, mean and max F_z (and the max over successful
trials), the mean contact-force rate, duration and safety events, the mean and standard
deviation of the stop offset over the trials the policy ended itself (``policy_stop``), the
trials where a robot link touched the torso, and the settings not chosen for the policy's own
weights; with the ``scripted`` sweep in the run, its force rate is the simulator's floor
(``force_rate_floor_n_per_s``: a constant 2.5 N held by the controller); between two policies, the
paired difference in success with McNemar's exact test and in the proxy score and landmark
distance with the Wilcoxon signed-rank test.

    ultradp eval --policy ultradp --policy vs --policy bc --subjects paper [--trials 5] [--out runs/eval]
    ultradp eval --policy ultradp --population ultradp/sim/populations/unseen.json --count 100
    ultradp eval --policy scripted --subjects unseen --trials 1    # how hard the task is untrained
    ultradp eval --policy ultradp --policy vs --policy expert --policy scripted   # force rates and their floor
    ultradp eval --policy ultradp --subjects paper --start blind    # the harder protocol
    ultradp eval --policy ultradp --subjects stratified --ray auto   # on the Ray cluster of this machine
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import re
import shutil
import sys
import tempfile
from functools import cache
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, wilcoxon

import ultradp
from ultradp.data.episode import Episode
from ultradp.eval import metrics
from ultradp.models.landmark import LandmarkDetector
from ultradp.policies.registry import make_policy
from ultradp.pools import finished
from ultradp.processes import inference_threads
from ultradp.robot_description import TOOL
from ultradp.scan import run_scan, scan_config
from ultradp.sim.env import EnvConfig, StartPlacement
from ultradp.sim.subject import Subject
from ultradp.task import Verdict, episode_truth

# The landmark network's import above loads torch when a worker starts, before any EGL context
# exists: torchvision imported after MuJoCo has rendered segfaults.
log = logging.getLogger("ultradp.eval")
REFERENCE = "expert"
CEILING = "expert-reseeded"  # the demonstrator with another hand: its SSIM with the reference is the metric's ceiling
METRICS = "2026-12-22"  # the date the metrics last changed (SSIM at positions along the artery; docs/evaluation.md)
# The code that runs a trial and judges and measures it: the simulator, the controller and safety
# envelope, the policies and their networks, the scan loop, the recorder, the judge and the
# metrics (docs/evaluation.md, "Resuming"). Subjects, checkpoints and settings are named apart.
TRIAL_SOURCES = (
    "control",
    "data/episode.py",
    "documents.py",
    "eval/harness.py",
    "eval/metrics.py",
    "faults.py",
    "geometry.py",
    "models",
    "policies",
    "processes.py",
    "robot_description.py",
    "scan.py",
    "sim",
    "task.py",
)
# The simulator's force-rate floor: the scripted sweep holds a constant 2.5 N request through the
# controller over the same subjects and seeds (docs/evaluation.md).
FORCE_FLOOR_POLICY = "scripted"


class TrialError(RuntimeError):
    """A trial that failed while running (not a bad input: those are ``KeyError``/``ValueError``
    raised before any rollout starts)."""


@cache
def _detector() -> LandmarkDetector:
    return LandmarkDetector()


def network_columns(frames: np.ndarray, batch: int = 64) -> np.ndarray:
    """The landmark network's artery column per frame (NaN where it finds none)."""
    detector = _detector()
    found = [d for i in range(0, len(frames), batch) for d in detector.detect_batch(frames[i : i + batch])]
    return np.array([d.column if d.found else np.nan for d in found], dtype=float)


def measure(episode: Episode, reference: Path | None, write_reference: bool) -> dict:
    """Every metric of docs/evaluation.md for one judged episode. ``reference``: the expert's reference
    of the same subject and seed, written there when ``write_reference`` (the expert's own
    trial), else compared with (SSIM; NaN without one)."""
    verdict = Verdict(**episode.attrs["verdict"])
    t, us = episode["obs/t"], episode["obs/us"]
    truth = episode_truth(episode)
    width = us.shape[-1]
    spacing = TOOL.face_length_m / width
    start, stop = verdict.scan_start_index, verdict.stop_index
    has_period = start is not None and stop is not None and stop >= start
    period = slice(start, stop + 1) if has_period else slice(0, 0)
    rate = (
        metrics.force_rate_n_per_s(episode["trace/t"], episode["trace/wrench_measured"][:, 2], t[start], t[stop])
        if has_period
        else float("nan")
    )
    by_network = metrics.landmark_distance(network_columns(us[period]) if has_period else np.empty(0), width, spacing)
    by_truth = metrics.landmark_distance(np.asarray(truth["cca_column"], float)[period], width, spacing)
    proxy = metrics.expert_score_proxy(truth, verdict, episode.attrs.get("end_reason", ""), rate, width)
    ssim, matched = float("nan"), 0.0
    if has_period:
        offsets = np.asarray(truth["bifurcation_offset_m"], float)[period]
        if write_reference and reference is not None:
            tmp = reference.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, frames=us[period], offsets_m=offsets)
            tmp.replace(reference)
        elif reference is not None and reference.is_file():
            with np.load(reference) as ref:
                ssim, matched = metrics.ssim_at_position(us[period], offsets, ref["frames"], ref["offsets_m"])
    return {
        "force_rate_n_per_s": rate,
        "landmark_distance_px": by_network["px"],
        "landmark_distance_mm": by_network["mm"],
        "landmark_found_fraction": by_network["found_fraction"],
        "landmark_distance_gt_px": by_truth["px"],
        "landmark_distance_gt_mm": by_truth["mm"],
        "ssim": ssim,
        "ssim_matched_fraction": matched,
        "expert_score_proxy": proxy["score"],
        "proxy_parts": {k: v for k, v in proxy.items() if k != "score"},
    }


def record_start(record: dict) -> str:
    """The start a trial record ran from; records written before they named one were blind."""
    return record.get("start", "blind")


def run_trial(job: dict) -> dict:
    """One judged, measured trial; ``job``: subject (document), seed, policy (name), trial
    (index), start (``placed`` or ``blind``: docs/control.md, "The start"), threads, reference
    (the expert's reference file), keep (a folder to keep the episode in, or None)."""
    subject = Subject.from_dict(job["subject"])
    policy = make_policy(job["policy"])
    if "torch" in sys.modules:  # a learned policy or the landmark network: the workers share the cores
        sys.modules["torch"].set_num_threads(job.get("threads", 1))
    config = scan_config(policy, EnvConfig(start=StartPlacement(mode=job["start"])))
    reference = Path(job["reference"]) if job.get("reference") else None
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "e.zarr"
        summary = run_scan(subject, policy, config, job["seed"], path)
        if "recording_error" in summary:
            raise OSError(f"the trial's recording failed: {summary['recording_error']}")
        episode = Episode(path)
        measured = measure(episode, reference, write_reference=job["policy"] == REFERENCE)
        diagnostics = episode.attrs.get("policy_diagnostics", {})
        if job.get("keep"):
            Path(job["keep"]).parent.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(job["keep"], ignore_errors=True)
            shutil.copytree(path, job["keep"])
    touched = {p for e in summary["safety_events"] if e["kind"] == "robot_contact" for p in e["values"]["parts"]}
    return {
        "policy": job["policy"],
        "subject": subject.id,
        "trial": job["trial"],
        "seed": job["seed"],
        "start": job["start"],
        **summary["verdict"],
        "end_reason": summary["end_reason"],
        "duration_s": summary["duration_s"],
        "mean_fz_n": summary["mean_fz_n"],
        "max_fz_n": summary["max_fz_n"],
        "true_max_fz_n": summary["true_max_fz_n"],
        **measured,
        "safety_events": sum(e["response"] in ("hold", "retract") for e in summary["safety_events"]),
        "touched": sorted(touched),  # body parts a robot link touched (robot_contact events)
        "inherited_settings": list(policy.inherited_settings),  # not chosen for its weights
        **provenance(policy),
        "subject_sha256": subject_hash(subject),
        **({"corrections": len(diagnostics["corrections"])} if "corrections" in diagnostics else {}),  # docs/expert.md
        **({"stop": diagnostics["stop"]} if "stop" in diagnostics else {}),  # why it ended itself (docs/evaluation.md)
    }


@cache
def trial_code_sha256() -> str:
    """The sha256 of :data:`TRIAL_SOURCES` as this process first reads them (at its first record)."""
    return ultradp.sources_sha256(TRIAL_SOURCES)


def provenance(policy) -> dict:
    """What a trial's record says made it, beside its spec (``policy``) and ``start``: the
    checkpoint's sha256 (None without weights), the settings it acted with (VS: its whole model
    and gains, what its parameters file gives), the project's version (``ultradp``) and the
    sha256 of the code that ran and judged it (``code_sha256``, :data:`TRIAL_SOURCES`). A
    resumed evaluation reruns a record whose code, checkpoint or settings differ from now
    (:func:`stale_records`), as it does one measured by other metrics (``metrics``: the date of
    their latest change, docs/evaluation.md)."""
    return {
        "checkpoint_sha256": policy.checkpoint_hash,
        "settings": policy.settings(),
        "ultradp": ultradp.__version__,
        "code_sha256": trial_code_sha256(),
        "metrics": METRICS,
    }


def subject_hash(subject: Subject) -> str:
    """The sha256 of a subject's document (its canonical JSON): a record names the anatomy it
    was scanned on, so a population redrawn since (docs/decisions.md, 65) reruns it."""
    return hashlib.sha256(subject.model_dump_json().encode()).hexdigest()


def stale_records(done: list[dict], current: dict[str, dict], subjects: dict[str, str]) -> dict[tuple, str]:
    """The records (by ``(policy, subject, seed)``) of the policies in ``current`` (spec →
    :func:`provenance`) that no longer describe them or their subject (``subjects``: id →
    :func:`subject_hash` of the subjects being run), each with the reason; ``ValueError`` for a
    record of another version of the project, which a rerun here could not be compared with."""
    stale = {}
    for r in done:
        now = current.get(r["policy"])
        if now is None:
            continue
        if r.get("ultradp") not in (None, now["ultradp"]):
            raise ValueError(
                f"a record of {r['policy']} on {r['subject']} was made by ultradp {r['ultradp']}, this is "
                f"{now['ultradp']}: its trials cannot be resumed here; choose another --out"
            )
        key = (r["policy"], r["subject"], r["seed"])
        if "ultradp" not in r or "settings" not in r or "subject_sha256" not in r:
            stale[key] = "recorded without its provenance"
        elif r["subject"] in subjects and r["subject_sha256"] != subjects[r["subject"]]:
            stale[key] = "the subject's document changed"
        elif r.get("metrics") != now["metrics"]:
            stale[key] = f"measured by other metrics ({r.get('metrics') or 'before 2026-12-22'})"
        elif r.get("code_sha256") != now["code_sha256"]:
            before = str(r["code_sha256"])[:12] if r.get("code_sha256") else "unnamed, before 2026-12-24"
            stale[key] = f"run by other code ({before} → {now['code_sha256'][:12]})"
        elif r.get("checkpoint_sha256") != now["checkpoint_sha256"]:
            stale[key] = f"checkpoint {str(r.get('checkpoint_sha256'))[:12]} → {str(now['checkpoint_sha256'])[:12]}"
        elif r["settings"] != now["settings"]:
            changed = sorted(k for k in {*(r["settings"] or {}), *(now["settings"] or {})}
                             if (r["settings"] or {}).get(k) != (now["settings"] or {}).get(k))  # fmt: skip
            stale[key] = f"settings changed ({', '.join(changed)})"
    return stale


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate, within [0, 1] (no −0 from rounding)."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _mean(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
    return float(np.mean(values)) if values else None


def summarise(trials: list[dict]) -> dict:
    """Per-policy figures and paired comparisons (module docstring). A trial recorded twice
    (a rerun) counts once, its last record."""
    by_policy: dict[str, dict[tuple, dict]] = {}
    for t in trials:
        by_policy.setdefault(t["policy"], {})[(t["subject"], t["seed"])] = t
    summary = {}
    for name, keyed in by_policy.items():
        rows = list(keyed.values())
        judged = [r for r in rows if not r.get("aborted")]  # an aborted trial is nobody's failure (ultradp.task)
        wins = sum(r["success"] for r in judged)
        outcomes: dict[str, int] = {}
        for r in rows:
            outcome = "aborted" if r.get("aborted") else r["failure"] or "success"
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
        successes = [r["max_fz_n"] for r in rows if r["success"]]
        own_stops = np.array([r["stop_offset_m"] for r in rows if r.get("end_reason") == "policy_stop"]) * 1e3
        summary[name] = {
            "n_trials": len(rows),
            "n_judged": len(judged),  # the trials not aborted: success and its interval are over these
            "success_rate": wins / len(judged) if judged else None,
            "ci95": wilson_interval(wins, len(judged)),
            "outcomes": outcomes,
            "failure_types": {k: v for k, v in outcomes.items() if k not in ("success", "aborted")},
            "clear_and_centred": _mean(rows, "clear_and_centred_fraction"),
            "landmark_distance_px": _mean(rows, "landmark_distance_px"),
            "landmark_distance_mm": _mean(rows, "landmark_distance_mm"),
            "landmark_distance_gt_px": _mean(rows, "landmark_distance_gt_px"),
            "landmark_found": _mean(rows, "landmark_found_fraction"),
            "ssim": _mean(rows, "ssim"),
            "expert_score_proxy": _mean(rows, "expert_score_proxy"),
            "mean_fz_n": _mean(rows, "mean_fz_n"),
            "max_force_n": float(np.max([r["max_fz_n"] for r in rows])),
            "max_force_success_n": float(np.max(successes)) if successes else None,
            "force_rate_n_per_s": _mean(rows, "force_rate_n_per_s"),
            "duration_s": _mean(rows, "duration_s"),
            "safety_events": int(sum(r["safety_events"] for r in rows)),
            "own_stops": len(own_stops),  # trials it ended itself (policy_stop), wherever
            "stop_offset_mean_mm": float(own_stops.mean()) if len(own_stops) else None,
            "stop_offset_sd_mm": float(own_stops.std(ddof=1)) if len(own_stops) > 1 else None,
            "torso_contacts": sum("torso" in r.get("touched", []) for r in rows),
            "inherited_settings": sorted({k for r in rows for k in r.get("inherited_settings", [])}),
        }
    paired = {}
    for a, b in itertools.combinations(sorted(by_policy), 2):
        common = [  # the pairs both judged (neither aborted)
            k
            for k in sorted(set(by_policy[a]) & set(by_policy[b]))
            if not (by_policy[a][k].get("aborted") or by_policy[b][k].get("aborted"))
        ]
        ra, rb = [by_policy[a][k] for k in common], [by_policy[b][k] for k in common]
        only_a = sum(x["success"] and not y["success"] for x, y in zip(ra, rb, strict=True))
        only_b = sum(y["success"] and not x["success"] for x, y in zip(ra, rb, strict=True))
        p = binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0
        paired[f"{a} vs {b}"] = {
            "pairs": len(common),
            "only_first_succeeds": only_a,
            "only_second_succeeds": only_b,
            "mcnemar_p": float(p),
            **{key: paired_difference(ra, rb, key) for key in ("expert_score_proxy", "landmark_distance_px")},
        }
    floor = summary.get(FORCE_FLOOR_POLICY, {}).get("force_rate_n_per_s")
    return {"policies": summary, "paired": paired, **({"force_rate_floor_n_per_s": floor} if floor else {})}


def paired_difference(first: list[dict], second: list[dict], key: str) -> dict:
    """Mean of ``key`` (first − second) over the pairs where both have it, with the Wilcoxon
    signed-rank test's p (1.0 when every difference is zero)."""
    diffs = np.array(
        [
            x[key] - y[key]
            for x, y in zip(first, second, strict=True)
            if x.get(key) is not None and y.get(key) is not None and math.isfinite(x[key]) and math.isfinite(y[key])
        ]
    )
    if not len(diffs):
        return {"pairs": 0, "mean_difference": None, "wilcoxon_p": None}
    p = float(wilcoxon(diffs).pvalue) if np.any(diffs != 0) else 1.0
    return {"pairs": len(diffs), "mean_difference": float(diffs.mean()), "wilcoxon_p": p}


def evaluate(
    policies: list[str],
    subjects: list[Subject],
    trials: int,
    seed: int,
    out: Path,
    workers: int = 2,
    progress=None,
    keep_first: bool = False,
    start: str = "placed",
    ray: str | None = None,
) -> dict:
    """Run (or resume) every trial, the expert's references first, every one from the same
    ``start`` (docs/control.md, "The start"); writes ``trials.jsonl`` and ``summary.json`` under
    ``out``. ``keep_first`` keeps each policy's episode of the first subject's first trial under
    ``<out>/episodes/`` (for figures). A folder holds the trials of one start: records of the
    other (those without a start were blind) are refused, not mixed. ``ray``: run the trials on
    that Ray cluster instead of ``workers`` local processes (:func:`ultradp.pools.finished`, which
    replaces a local worker that died; ``out`` on a filesystem its nodes share)."""
    StartPlacement.from_dict({"mode": start}, source="the evaluation's start")  # a valid start before any work
    current = {}
    for name in [REFERENCE, *policies]:  # fail before any work on an unknown name or a missing checkpoint
        policy = make_policy(name)
        current[name] = provenance(policy)
        policy.close()
    out.mkdir(parents=True, exist_ok=True)
    (out / "references").mkdir(exist_ok=True)
    threads = 1 if ray else inference_threads(workers)  # a Ray task holds one CPU
    records = out / "trials.jsonl"
    done = [json.loads(line) for line in records.read_text().splitlines()] if records.is_file() else []
    other = {record_start(r) for r in done} - {start}
    if other:
        raise ValueError(
            f"{records} holds trials from the {', '.join(sorted(other))} start; these are from the "
            f"{start} start: choose another --out"
        )
    pairs = [(i, j, s, seed + 1000 * i + j) for i, s in enumerate(subjects) for j in range(trials)]

    def kept(name: str, i: int, j: int, subject: Subject, trial_seed: int) -> Path | None:
        safe = re.sub(r"[^A-Za-z0-9_.=-]", "_", name)  # a spec may carry settings or be a checkpoint's path
        return out / "episodes" / f"{safe}-{subject.id}-{trial_seed}.zarr" if keep_first and i == 0 and j == 0 else None

    # A trial is on record unless it no longer describes its policy (another checkpoint or other
    # settings: run again, and its record replaced) or its kept episode went missing (a run
    # resumed from its records alone).
    stale = stale_records(done, current, {s.id: subject_hash(s) for s in subjects})
    for reason in sorted(set(stale.values())):
        which = sorted({k[0] for k, v in stale.items() if v == reason})
        count = sum(v == reason for v in stale.values())
        log.warning("%s: %d trial(s) of %s to run again: %s", records, count, ", ".join(which), reason)
    have = {(r["policy"], r["subject"], r["seed"]) for r in done} - set(stale)
    for name in policies:
        for p in pairs:
            episode = kept(name, *p)
            if episode is not None and not episode.is_dir():
                have.discard((name, p[2].id, p[3]))

    def job(name: str, i: int, j: int, subject: Subject, trial_seed: int) -> dict:
        keep = kept(name, i, j, subject, trial_seed)
        return {
            "subject": subject.model_dump(),
            "seed": trial_seed,
            "policy": name,
            "trial": j,
            "start": start,
            "threads": threads,
            "reference": str(out / "references" / f"{subject.id}-{trial_seed}.npz"),
            "keep": str(keep) if keep else None,
        }

    rest = [
        job(name, *p) for p in pairs for name in policies if name != REFERENCE and (name, p[2].id, p[3]) not in have
    ]
    # The expert's reference of a pair is (re)made when the pair has trials to run and lacks it.
    needed = {(j["subject"]["id"], j["seed"]) for j in rest}

    def lacks_reference(subject: Subject, trial_seed: int) -> bool:
        reference = out / "references" / f"{subject.id}-{trial_seed}.npz"
        return (subject.id, trial_seed) in needed and not reference.is_file()

    references = [
        job(REFERENCE, *p) for p in pairs if (REFERENCE, p[2].id, p[3]) not in have or lacks_reference(*p[2:])
    ]
    total = len(done) + len(references) + len(rest)
    # local workers die with this process, SIGKILL included: a killed evaluation leaves none scanning on;
    # every reference exists before a policy is compared with it
    for j, future in finished(run_trial, [references, rest], workers, ray):
        try:
            record = future.result()
        except Exception as error:
            raise TrialError(
                f"trial of {j['policy']} on {j['subject']['id']} (seed {j['seed']}) failed: "
                f"{type(error).__name__}: {error}"
            ) from error
        key = (record["policy"], record["subject"], record["seed"])
        if any((r["policy"], r["subject"], r["seed"]) == key for r in done):  # a trial run again: replaced
            done = [r for r in done if (r["policy"], r["subject"], r["seed"]) != key] + [record]
            rewritten = records.with_name(records.name + ".new")  # replaced whole: never half written
            rewritten.write_text("".join(json.dumps(r) + "\n" for r in done))
            rewritten.replace(records)
        else:
            done.append(record)
            with records.open("a") as f:
                f.write(json.dumps(record) + "\n")
        if progress:
            progress(len(done), total)
    wanted = {(name, s.id) for name in policies for s in subjects}
    summary = summarise([r for r in done if (r["policy"], r["subject"]) in wanted])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
