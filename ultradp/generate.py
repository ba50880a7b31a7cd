"""``ultradp dataset generate``: expert demonstrations into an episode store.

By default the paper-scale dataset: the 21 training subjects × 10 scans, each scan with its
own seed (placement, sensor noise, the expert's style), recorded in the data-collection mode,
in parallel over spawned processes or on a Ray cluster (:mod:`ultradp.pools`). Each scan
is first a full episode under ``<out>/episodes/``; the
main process appends finished episodes to ``<out>/replay.zarr`` in plan order, so the store
is deterministic for a seed. Interrupted, it resumes: committed episodes are kept, an episode
left incomplete is recorded again. The store's manifest (``dataset.json``) names the code that
records and judges a scan (``code_sha256``, decision 74), so a dataset is never resumed across a
change to the simulator, the demonstrator or the judge.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ultradp.data.episode import Episode
from ultradp.data.store import ReplayBuffer, StoreError, episode_pairs
from ultradp.eval.harness import trial_code_sha256
from ultradp.policies.registry import make_policy
from ultradp.pools import job_pool
from ultradp.scan import run_scan, scan_config
from ultradp.sim.population import subject_set
from ultradp.sim.subject import Subject


@dataclass(frozen=True)
class Job:
    subject: dict
    seed: int
    episode: str
    policy: str


def plan(subjects: list[Subject], scans_per_subject: int, seed: int, out: Path, policy: str) -> list[Job]:
    """One job per scan; seeds are disjoint across subjects and scans."""
    return [
        Job(s.model_dump(), seed * 1_000_000 + i * 1000 + k, str(out / "episodes" / f"{s.id}-{k:02d}.zarr"), policy)
        for i, s in enumerate(subjects)
        for k in range(scans_per_subject)
    ]


def _record(job: Job) -> bool:
    """Record the job's episode unless a complete one is there; True if it was recorded now."""
    path = Path(job.episode)
    if path.exists():
        try:
            if Episode(path).complete:
                return False
        except Exception:  # a partial folder from an interrupted run: record it again
            pass
        shutil.rmtree(path)
    policy = make_policy(job.policy)
    summary = run_scan(Subject.from_dict(job.subject), policy, scan_config(policy), job.seed, path)
    if "recording_error" in summary:  # never a truncated demonstration in the dataset
        raise OSError(f"demonstration {path.name}: the recording failed: {summary['recording_error']}")
    return True


def dataset_manifest(subject_set_name: str, scans_per_subject: int, seed: int, policy: str) -> dict:
    """What a dataset is made of and by: its plan's arguments and the code's sha256."""
    return {
        "set": subject_set_name,
        "scans_per_subject": scans_per_subject,
        "seed": seed,
        "policy": policy,
        "code_sha256": trial_code_sha256(),
    }


def _open_store(out: Path, manifest: dict, overwrite: bool) -> ReplayBuffer:
    """The dataset's store at ``out``: made afresh (``overwrite``: replacing what is there) or, when
    one made with the same ``manifest`` is there, opened to resume."""
    store_path = out / "replay.zarr"
    if overwrite and out.exists():
        shutil.rmtree(out)
    manifest_path = out / "dataset.json"
    if store_path.exists():
        previous = json.loads(manifest_path.read_text()) if manifest_path.is_file() else None
        if previous != manifest:
            raise StoreError(f"{store_path} was made with {previous}, not {manifest}; use --overwrite to replace it")
        return ReplayBuffer.open(store_path, mode="a")
    out.mkdir(parents=True, exist_ok=True)
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return ReplayBuffer.create(store_path)


def generate(
    out: Path,
    subject_set_name: str = "train",
    scans_per_subject: int = 10,
    seed: int = 0,
    workers: int = 2,
    policy: str = "expert",
    overwrite: bool = False,
    progress=None,
    ray: str | None = None,
) -> dict:
    """Generate (or resume) a dataset; returns the figures of ``benchmarks/results/dataset.json``.
    ``ray``: record the scans on that Ray cluster (``out`` on a filesystem its nodes share)."""
    jobs = plan(subject_set(subject_set_name), scans_per_subject, seed, out, policy)
    manifest = dataset_manifest(subject_set_name, scans_per_subject, seed, policy)
    with job_pool(workers, ray) as pool:  # a Ray address is checked before the dataset is touched
        store = _open_store(out, manifest, overwrite)
        done = store.n_episodes
        started = time.perf_counter()
        recorded = 0
        for job, recorded_now in zip(jobs[done:], pool.map(_record, jobs[done:]), strict=True):
            rows, meta = episode_pairs(Episode(job.episode))
            store.append(rows, meta | {"job_seed": job.seed})
            recorded += recorded_now
            if progress:
                progress(store.n_episodes, len(jobs))
    minutes = (time.perf_counter() - started) / 60
    store.write_normalization()
    size = sum(p.stat().st_size for p in (out / "replay.zarr").rglob("*") if p.is_file())
    verdicts = [e["verdict"] for e in store.episodes]
    return {
        "episodes": store.n_episodes,
        "pairs": store.n_rows,
        "bytes_on_disk": size,
        "scans_per_minute": recorded / minutes if recorded and minutes > 0 else None,
        "success_rate": sum(bool(v and v["success"]) for v in verdicts) / max(len(verdicts), 1),
        "workers": workers,
    }
