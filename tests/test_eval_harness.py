"""The evaluation harness: statistics, force rate, pairing, and what policies are shown."""

import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ultradp.eval.harness import summarise, wilson_interval
from ultradp.policies.base import HISTORY_LENGTH, Policy, PolicyOutput, constant_chunk
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig, Observation


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-3) and hi == pytest.approx(0.9911, abs=1e-3)
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.2775, abs=1e-3)
    for n in range(1, 60):  # within [0, 1]: rounding never prints "-0" or "100.0000001"
        assert all(0.0 <= v <= 1.0 for v in (*wilson_interval(0, n), *wilson_interval(n, n)))


def _trial(policy, subject, seed, success):
    return {
        "policy": policy,
        "subject": subject,
        "seed": seed,
        "trial": 0,
        "success": success,
        "failure": None if success else "overshot",
        "mean_fz_n": 2.0,
        "max_fz_n": 3.0,
        "force_rate_n_per_s": 0.2,
        "duration_s": 30.0,
        "safety_events": 0,
        "clear_and_centred_fraction": 0.8 if success else 0.3,
    }


def test_paired_comparison_counts_discordant_pairs_only():
    trials = [_trial("a", f"s{i}", i, True) for i in range(10)]
    trials += [_trial("b", f"s{i}", i, i < 3) for i in range(10)]
    summary = summarise(trials)
    assert summary["policies"]["a"]["success_rate"] == 1.0 and summary["policies"]["b"]["success_rate"] == 0.3
    paired = summary["paired"]["a vs b"]
    assert paired["pairs"] == 10 and paired["only_first_succeeds"] == 7 and paired["only_second_succeeds"] == 0
    assert paired["mcnemar_p"] == pytest.approx(2 * 0.5**7)
    assert summary["policies"]["b"]["outcomes"] == {"success": 3, "overshot": 7}


class SpyPolicy(Policy):
    """Records what the loop hands a policy; approaches and stops."""

    name = "spy"

    def __init__(self):
        self.seen = []

    def reset(self, seed):
        pass

    def act(self, history):
        self.seen.append(list(history))
        if len(self.seen) > 6:
            return PolicyOutput(None, done=True)
        return PolicyOutput(constant_chunk(16, np.array([0.0, 0.0, 0.002]), 2.0))


def test_policies_receive_only_observations(subject, tmp_path):
    spy = SpyPolicy()
    run_scan(subject, spy, EnvConfig(render_camera=False), 0, tmp_path / "e.zarr")
    fields = {f.name for f in dataclasses.fields(Observation)}
    assert fields == {"t", "us", "rgbd", "pose", "wrench"}  # no truth, no subject document
    for history in spy.seen:
        for obs in history:
            assert type(obs) is Observation
            assert set(vars(obs)) == fields
    assert not hasattr(spy, "oracle")  # the loop binds an oracle only to a policy that asks for one
    # The latest observations, oldest first, at most HISTORY_LENGTH: memory does not grow with the scan.
    assert [len(h) for h in spy.seen] == [min(1 + 4 * k, HISTORY_LENGTH) for k in range(len(spy.seen))]
    latest = spy.seen[-1]
    assert len(spy.seen) == 7 and np.allclose(np.diff([obs.t for obs in latest]), 0.1)
    assert np.isclose(latest[-1].t, 0.1 * 4 * 6)


def test_policy_specs_carry_validated_inference_settings():
    from ultradp.policies.registry import parse_spec

    assert parse_spec("ultradp") == ("ultradp", {})
    assert parse_spec("ultradp:kappa=1.0,guidance=false") == ("ultradp", {"kappa": 1.0, "guidance": False})
    with pytest.raises(KeyError, match="unknown policy 'ultradpp'; registered: bc, expert"):
        parse_spec("ultradpp:kappa=1")
    with pytest.raises(ValueError, match="policy 'expert' takes no settings"):
        parse_spec("expert:kappa=1")
    with pytest.raises(ValueError, match="'kappa' of 'ultradp:kappa' is not key=value"):
        parse_spec("ultradp:kappa")


def test_tuning_prefers_success_then_centring_then_the_smaller_kappa():
    from ultradp.eval.tune import choose as choose_kappa

    figures = {
        0.0: {"success_rate": 0.5, "clear_and_centred": 0.9},
        0.5: {"success_rate": 0.75, "clear_and_centred": 0.6},
        1.0: {"success_rate": 0.75, "clear_and_centred": 0.7},
    }
    assert choose_kappa(figures) == 1.0
    figures[0.5]["clear_and_centred"] = 0.7
    assert choose_kappa(figures) == 0.5


class ReplayPolicy(Policy):
    """Returns, at observation i, what the recording did next: the exact relative poses and wrenches."""

    name = "replay"

    def __init__(self, poses, wrenches, motion=True):
        from ultradp.geometry import pose9_from_transform, relative_pose, transform_from_pose9

        T = [transform_from_pose9(p) for p in poses]
        still = np.r_[0, 0, 0, 1, 0, 0, 0, 1, 0]
        self.actions = [
            np.r_[pose9_from_transform(relative_pose(T[i], T[i + 1])) if motion else still, wrenches[i]]
            for i in range(len(T) - 1)
        ]

    def reset(self, seed):
        pass

    def act(self, history):
        i = int(round(history[-1].t / 0.1))  # the index of the latest observation (Δt = 0.1 s)
        chunk = [self.actions[min(i + k, len(self.actions) - 1)] for k in range(16)]
        return PolicyOutput(np.stack(chunk))


def test_open_loop_figures_are_zero_for_the_recording_itself_and_its_motion_for_a_still_policy(subject, tmp_path):
    from ultradp.data.episode import Episode
    from ultradp.eval.open_loop import open_loop

    run_scan(subject, SpyPolicy(), EnvConfig(render_camera=False), 0, tmp_path / "e.zarr")
    episode = Episode(tmp_path / "e.zarr")
    poses, wrenches = episode["obs/pose"], episode["obs/wrench"]
    exact = open_loop(ReplayPolicy(poses, wrenches), episode, n_exec=4)
    assert exact["chunks"] == (len(poses) - 1) // 4 and exact["refused"] == 0
    assert exact["position_error_mm"] < 1e-6 and exact["rotation_error_deg"] < 1e-3
    assert exact["force_error_n"] < 1e-12 and exact["torque_error_nm"] < 1e-12
    assert exact["force_rate_n_per_s"] == pytest.approx(exact["recorded_force_rate_n_per_s"])
    assert exact["position_error_max_mm"] < 1e-6 and exact["position_error_end_mm"] < 1e-6
    executed = wrenches[: 4 * exact["chunks"]]
    assert exact["predicted_fz_max_n"] == pytest.approx(executed[:, 2].max())
    assert exact["predicted_torque_mean_nm"] == pytest.approx(np.linalg.norm(executed[:, 3:], axis=1).mean())
    still = open_loop(ReplayPolicy(poses, wrenches, motion=False), episode, n_exec=4)
    moved = [
        1000 * np.linalg.norm(poses[t + k + 1, :3] - poses[t, :3])
        for t in range(0, len(poses) - 4, 4)
        for k in range(4)
    ]
    assert still["position_error_mm"] == pytest.approx(np.mean(moved)) and np.mean(moved) > 0.5


def test_the_expert_succeeds_on_training_subjects_and_is_its_own_ssim_reference(tmp_path):
    from ultradp.data.episode import Episode
    from ultradp.eval.harness import measure, run_trial
    from ultradp.sim.population import subject_set

    # The harness's first paired trials (seed 1000·i) of the first two training subjects. The
    # expert's lapses fail about one scan in nine by design (docs/expert.md), so this is a
    # regression check of the judge and the metrics on known-good scans, not a success rate.
    for i, subject in enumerate(subject_set("train")[:2]):
        reference, keep = tmp_path / f"{subject.id}.npz", tmp_path / f"{subject.id}.zarr"
        record = run_trial(
            {
                "subject": subject.model_dump(),
                "seed": 1000 * i,
                "policy": "expert",
                "trial": 0,
                "start": "placed",
                "threads": 1,
                "reference": str(reference),
                "keep": str(keep),
            }
        )
        assert record["success"], record
        assert record["expert_score_proxy"] > 7.0 and record["proxy_parts"]["stopping"] == 1.0
        assert record["landmark_distance_gt_px"] < 12.8  # centred: within 10 % of the width on average
        assert abs(record["landmark_distance_px"] - record["landmark_distance_gt_px"]) < 3.0  # the network agrees
        assert reference.is_file() and np.isnan(record["ssim"])  # the reference is not compared with itself
        again = measure(Episode(keep), reference, write_reference=False)
        assert again["ssim"] == pytest.approx(1.0) and again["ssim_matched_fraction"] == 1.0
    # The demonstrator with another hand on the last trial: SSIM's ceiling, below the video itself.
    ceiling = run_trial({"subject": subject.model_dump(), "seed": 1000 * i, "policy": "expert-reseeded", "trial": 0,
                         "start": "placed", "threads": 1, "reference": str(reference), "keep": None})  # fmt: skip
    assert ceiling["ssim_matched_fraction"] > 0.5  # (its own scan may fail: lapses, docs/expert.md)
    assert 0.2 < ceiling["ssim"] < 0.95, ceiling["ssim"]


@pytest.mark.slow  # ≈ 2 min: make test-slow
def test_a_resumed_evaluation_runs_only_what_is_missing_and_never_duplicates_a_record(tmp_path):
    """Resumed from its trial records alone (no references, no kept episodes: a run carried
    between machines in docs/results-run/), the harness makes the kept episodes again, the
    expert's reference only where a trial needs it, and keeps one record per trial."""
    from ultradp.eval.harness import evaluate
    from ultradp.sim.population import subject_set

    subjects = subject_set("train")[:1]
    out = tmp_path / "run"
    evaluate(["scripted"], subjects, 1, seed=0, out=out, workers=2, keep_first=True)
    first = (out / "trials.jsonl").read_text().splitlines()
    assert sorted(json.loads(r)["policy"] for r in first) == ["expert", "scripted"]
    shutil.rmtree(out / "references"), shutil.rmtree(out / "episodes")
    evaluate(["scripted"], subjects, 1, seed=0, out=out, workers=2, keep_first=True)
    again = [json.loads(r) for r in (out / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["policy"] for r in again) == ["expert", "scripted"]  # replaced, not appended
    assert len(list((out / "episodes").iterdir())) == 2 and len(list((out / "references").iterdir())) == 1
    stamp = (out / "trials.jsonl").stat().st_mtime_ns
    shutil.rmtree(out / "references")  # nothing left to run: no reference is made, nothing rewritten
    evaluate(["scripted"], subjects, 1, seed=0, out=out, workers=2, keep_first=True)
    assert not any((out / "references").iterdir()) and (out / "trials.jsonl").stat().st_mtime_ns == stamp
    # A record another version of the policy made (here: other settings) is run again and replaced.
    records = [json.loads(r) for r in (out / "trials.jsonl").read_text().splitlines()]
    changed = [{**r, "settings": {"hold_n": 3.0}} if r["policy"] == "scripted" else r for r in records]
    (out / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in changed))
    evaluate(["scripted"], subjects, 1, seed=0, out=out, workers=2, keep_first=True)
    rerun = [json.loads(r) for r in (out / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["policy"] for r in rerun) == ["expert", "scripted"]
    assert all(r["settings"] is None for r in rerun if r["policy"] == "scripted") and rerun != changed


def test_a_record_not_made_by_the_policy_as_it_is_now_is_run_again():
    """Issue 28, item 1: a record names its checkpoint, settings, the project's version and its
    subject's document; one from another checkpoint, other settings, another document of its
    subject (a redrawn population) or without provenance is stale; one from another version of
    the project is refused (it cannot be compared with a rerun)."""
    from ultradp.eval.harness import METRICS, provenance, stale_records, trial_code_sha256
    from ultradp.policies.expert import BEHAVIOUR
    from ultradp.policies.registry import make_policy

    specs = ("bc", "bc:kappa=0.5", "vs", "expert")
    current = {spec: provenance(make_policy(spec)) for spec in specs}
    assert len(current["bc"]["checkpoint_sha256"]) == 64 and current["bc"]["settings"]["kappa"] != 0.5
    assert current["bc:kappa=0.5"]["settings"]["kappa"] == 0.5 and current["vs"]["settings"]["servo_gain"] is not None
    assert current["expert"] == {
        "checkpoint_sha256": None,
        "settings": {"behaviour": BEHAVIOUR},  # its behaviour model's date: an earlier model's records are stale
        "ultradp": current["bc"]["ultradp"],
        "code_sha256": trial_code_sha256(),
        "metrics": METRICS,
    }

    subjects = {name: name * 64 for name in "abcdefgh"}  # id → the document's sha256 now

    def record(spec, subject, **changes):
        return {"policy": spec, "subject": subject, "seed": 0, **current[spec], "subject_sha256": subjects[subject],
                **changes}  # fmt: skip

    done = [
        record("bc", "a"),
        record("bc", "b", checkpoint_sha256="0" * 64),
        record("bc", "c", settings={**current["bc"]["settings"], "kappa": 0.5}),
        {"policy": "vs", "subject": "d", "seed": 0},  # written before records carried their provenance
        record("expert", "e"),
        record("bc:kappa=0.5", "f"),
        record("expert", "h", subject_sha256="0" * 64),  # scanned on an earlier draw of subject h
        record("expert", "g", settings=None),  # by the demonstrator before its behaviour of 2026-12-22
        record("vs", "a", metrics=None),  # SSIM matched by progress, before 2026-12-22
        record("vs", "b", code_sha256="0" * 64),  # run by an edited simulator, policy or harness
        record("vs", "c", code_sha256=None),  # before records named their code
    ]
    stale = stale_records(done, current, subjects)
    assert set(stale) == {
        ("bc", "b", 0), ("bc", "c", 0), ("vs", "d", 0), ("expert", "h", 0), ("expert", "g", 0), ("vs", "a", 0),
        ("vs", "b", 0), ("vs", "c", 0),
    }  # fmt: skip
    assert stale[("vs", "b", 0)] == f"run by other code (000000000000 → {trial_code_sha256()[:12]})"
    assert stale[("vs", "c", 0)].startswith("run by other code (unnamed, before 2026-12-24 → ")
    assert stale[("expert", "g", 0)] == "settings changed (behaviour)"
    assert stale[("vs", "a", 0)] == "measured by other metrics (before 2026-12-22)"
    assert stale[("expert", "h", 0)] == "the subject's document changed"
    assert stale[("bc", "b", 0)].startswith("checkpoint 000000000000 → ")
    assert stale[("bc", "c", 0)] == "settings changed (kappa)"
    assert stale[("vs", "d", 0)] == "recorded without its provenance"
    assert stale_records(done[:-5], {"expert": current["expert"]}, subjects) == {}  # only the policies run
    with pytest.raises(ValueError, match="made by ultradp 0.0.1, this is"):
        stale_records([record("expert", "g", ultradp="0.0.1")], current, subjects)


def test_the_code_digest_follows_every_source_it_names_and_nothing_else(tmp_path):
    """A record's ``code_sha256`` (``ultradp.sources_sha256``) changes with any edit to a named
    module or to a module inside a named folder, and with nothing else there."""
    from ultradp import sources_sha256

    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "scene.py").write_text("GAIN = 1\n")
    (tmp_path / "scan.py").write_text("LOOP = 1\n")
    (tmp_path / "cli.py").write_text("MENU = 1\n")
    names = ("sim", "scan.py")
    before = sources_sha256(names, tmp_path)
    (tmp_path / "cli.py").write_text("MENU = 2\n")  # not named
    (tmp_path / "sim" / "subject.json").write_text("{}")  # not a module
    assert sources_sha256(names, tmp_path) == before
    (tmp_path / "sim" / "scene.py").write_text("GAIN = 1  # a comment\n")
    edited = sources_sha256(names, tmp_path)
    (tmp_path / "sim" / "truth.py").write_text("")  # a new module
    assert len({before, edited, sources_sha256(names, tmp_path)}) == 3


def test_a_run_folder_holds_the_trials_of_one_start(tmp_path):
    """Records without a start were blind: a placed run into their folder is refused, unchanged."""
    from ultradp.eval.harness import evaluate

    records = tmp_path / "trials.jsonl"
    records.write_text(json.dumps({"policy": "expert", "subject": "unseen-f1", "seed": 0}) + "\n")
    before = records.read_text()
    with pytest.raises(ValueError, match="from the blind start; these are from the placed start"):
        evaluate(["expert"], [], 1, 0, tmp_path, workers=1, start="placed")
    assert records.read_text() == before
    with pytest.raises(ValueError, match="start:\n  - mode"):
        evaluate(["expert"], [], 1, 0, tmp_path / "other", workers=1, start="somewhere")
    older = tmp_path / "older"
    older.mkdir()
    (older / "trials.jsonl").write_text(
        json.dumps({"policy": "expert", "subject": "unseen-f1", "seed": 0, "start": "placed", "ultradp": "0.0.1"})
        + "\n"
    )
    before = (older / "trials.jsonl").read_text()
    with pytest.raises(ValueError, match="made by ultradp 0.0.1"):
        evaluate(["expert"], [], 1, 0, older, workers=1, start="placed")
    assert (older / "trials.jsonl").read_text() == before  # refused, nothing lost


def _descendants(pid: int) -> set[int]:
    """The live processes below ``pid`` (Linux /proc)."""
    found, queue = set(), [pid]
    while queue:
        for task in Path(f"/proc/{queue.pop()}/task").glob("*"):
            try:
                children = {int(c) for c in (task / "children").read_text().split()}
            except OSError:
                continue
            queue.extend(children - found)
            found |= children
    return found


def test_a_killed_evaluation_takes_its_workers_with_it(tmp_path):
    """SIGKILL of `ultradp eval` (an operator's kill, a benchmark's cleanup) leaves no worker
    scanning on beside whatever runs next."""
    command = [sys.executable, "-m", "ultradp.cli", "eval", "--policy", "scripted", "--subjects", "paper"]
    command += ["--trials", "2", "--workers", "2", "--out", str(tmp_path / "run")]
    evaluation = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        while len(workers := _descendants(evaluation.pid)) < 2 and time.monotonic() < deadline:
            assert evaluation.poll() is None, "the evaluation ended before its workers were seen"
            time.sleep(0.2)
        assert len(workers) >= 2
    finally:
        evaluation.kill()
        evaluation.wait()
    deadline = time.monotonic() + 60
    while (alive := {pid for pid in workers if Path(f"/proc/{pid}").exists()}) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive


def test_a_setting_is_chosen_only_on_a_validation_population(monkeypatch, tmp_path):
    from ultradp.eval import tune

    with pytest.raises(ValueError, match="'unseen': a setting is chosen on a validation population only"):
        tune.tune_setting("ultradp", "kappa", [0.5], 2, 1, 0, tmp_path, subjects="unseen")
    assert not any(tmp_path.iterdir())  # refused before any trial
    seen = {}

    def evaluate(specs, subjects, *args, **kwargs):
        seen["subjects"] = [s.id for s in subjects]
        raise RuntimeError("stop here")  # the choice of subjects is what is under test

    monkeypatch.setattr(tune, "evaluate", evaluate)
    with pytest.raises(RuntimeError, match="stop here"):
        tune.tune_setting("ultradp-wide", "kappa", [0.5], 3, 1, 0, tmp_path, subjects="validation-wide")
    assert seen["subjects"] == [s.id for s in tune.subject_set("validation-wide")[:3]]
