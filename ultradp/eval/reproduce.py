"""``ultradp reproduce``: the paper's three tables, and the protocols beyond them, from the
shipped checkpoints in one command; writes ``docs/results.md``, ``docs/results.json`` and the
figures ``docs/images/results-*.png``.

- **Table I, open loop**: demonstrations recorded now by the expert with seeds never used for
  training (:func:`ultradp.generate.generate`, seed ``DEMO_SEED``) — one per training
  subject (known) and five per paper subject (unseen) — fed to UltraDP
  (:mod:`ultradp.eval.open_loop`).
- **Table II, the paper protocol**: the 4 unseen paper subjects × 5 trials, UltraDP, VS and BC
  (the expert beside them as the reference), paired (:mod:`ultradp.eval.harness`).
- **Table III, ablations**, on the same trials: without wrench, without pose, without both,
  guidance off. A learned policy whose checkpoint is not shipped is listed as missing.
- **The large protocol**: the first 100 subjects of the unseen population × 1 trial.
- **The shifted cohort**: 25 subjects of each shifted population × 1 trial: the four that move
  one subject field each and the two combined ones that move several at once (``SHIFTED_COHORTS``).

The paper protocol runs first, then Table I, then the large and shifted protocols; each runs in
its own folder under ``--out`` and resumes (the harness skips trials on record), so an
interrupted run continues where it stopped, and the report is rewritten after every part.
The run's small state — each protocol's trial records, the parts' wall times, the open-loop
figures — is mirrored to ``<docs>/results-run/`` (``results-run-blind/`` for ``--start blind``)
after every part and restored from there into an empty ``--out``: a run that does not fit one
machine's session is committed and resumed on the next machine (the harness makes the expert's
references and the kept episodes again where a remaining trial or a figure needs them).
``--quick`` runs the same pipeline on a reduced plan to check it end to end. The expected wall
time is printed before anything runs.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

import numpy as np

from ultradp.eval.harness import CEILING, REFERENCE, evaluate, summarise
from ultradp.policies.registry import LEARNED, checkpoint_path
from ultradp.sim.population import POPULATION_SETS, load_population, subject_set

DEMO_SEED = 9  # dataset seed of the open-loop demonstrations (training data used 0)
TABLE_II = ["ultradp", "vs", "bc"]
TABLE_III = ["ultradp", "ultradp-no-wrench", "ultradp-no-pose", "ultradp-no-wrench-pose", "ultradp-no-guidance"]
COHORT_POLICIES = ["ultradp", "vs", "bc"]
# The shifted protocol's populations: one subject field moved each, then several at once.
SHIFTED_COHORTS = (*POPULATION_SETS["shifted"], *POPULATION_SETS["combined"])
# Wall seconds per trial with 2 workers on this project's 2-core machines (runs/ of 2026-12-14; the
# quick plan took 0.40 h against 0.26 h expected while a training run shared the cores).
SECONDS_PER_TRIAL = {"expert": 9.0, CEILING: 9.0, "vs": 9.0, "bc": 22.0}
SECONDS_PER_LEARNED_TRIAL = 14.0
SECONDS_PER_DEMO = 5.0
SECONDS_PER_OPEN_LOOP_EPISODE = 30.0
# What the paper reports (Chen et al., abstract; its Tables I–III are in ultradp.eval.report).
PAPER = {
    "ultradp_success_rate_unseen": 0.95,
    "training_scans": 210,
    "training_sample_pairs": 460_000,
    "training_volunteers": 21,
    "paper_protocol_trials": 20,
}
GOALS = {"paper_success_rate": 0.95, "large_success_rate": 0.90, "force_rate_n_per_s": 0.2, "max_force_n": 8.0}


@dataclass(frozen=True)
class Plan:
    paper_trials: int = 5
    large_count: int = 100
    shifted_per_cohort: int = 25
    known_demos: int = 21
    unseen_demos_per_subject: int = 5


FULL = Plan()
QUICK = Plan(paper_trials=1, large_count=4, shifted_per_cohort=1, known_demos=4, unseen_demos_per_subject=1)


def shipped(policies: list[str]) -> tuple[list[str], list[str]]:
    """The policies that can run now, and the learned ones whose checkpoint is not shipped."""
    missing = [p for p in policies if p in LEARNED and not checkpoint_path(p).is_file()]
    return [p for p in policies if p not in missing], missing


def expected_seconds(plan: Plan, policies: dict[str, list[str]]) -> dict[str, float]:
    """The wall time each part should take (``SECONDS_PER_*``)."""

    def per_trial(names: list[str]) -> float:
        names = [REFERENCE, *[n for n in names if n != REFERENCE]]
        return sum(SECONDS_PER_TRIAL.get(n, SECONDS_PER_LEARNED_TRIAL) for n in names)

    unseen_demos = 4 * plan.unseen_demos_per_subject
    return {
        "demonstrations": SECONDS_PER_DEMO * (21 + unseen_demos),
        "open_loop": SECONDS_PER_OPEN_LOOP_EPISODE * (plan.known_demos + unseen_demos),
        "paper": 4 * plan.paper_trials * per_trial(policies["paper"]),
        "large": plan.large_count * per_trial(policies["large"]),
        "shifted": len(SHIFTED_COHORTS) * plan.shifted_per_cohort * per_trial(policies["shifted"]),
    }


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, check=True
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _trials(folder: Path) -> list[dict]:
    path = folder / "trials.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def tuning_records(spec: str) -> list[dict]:
    """The ``ultradp tune`` records of what the policy ``spec`` runs now, for the settings the spec
    does not set itself: a learned checkpoint's (the shipped one, or the file the spec names)
    made for its very weights, VS's from its parameters document; none for the scripted
    policies."""
    from ultradp.policies import visual_servo
    from ultradp.policies.checkpoint import read_policy_checkpoint, weights_sha256
    from ultradp.policies.registry import parse_spec

    name, overrides = parse_spec(spec)
    if name == "vs":
        records = visual_servo.read_parameters(visual_servo.PARAMETERS_PATH).get("tuning", [])
    elif name in LEARNED or name.endswith(".pt"):
        document = read_policy_checkpoint(checkpoint_path(name) if name in LEARNED else Path(name))
        own = weights_sha256(document)
        records = [r for r in document["metadata"].get("tuning", []) if r.get("weights_sha256") == own]
    else:
        return []
    return [r for r in records if r["setting"] not in overrides]


@cache
def shipped_provenance(name: str) -> tuple[str | None, dict]:
    """The checkpoint sha256 and inference settings the registered policy ``name`` runs with now
    (built once per process: the report is rewritten after every part)."""
    from ultradp.policies.registry import make_policy

    policy = make_policy(name)
    return policy.checkpoint_hash, policy.settings()


def policies_run(records: dict[str, list[dict]], shipped=shipped_provenance, tuning=tuning_records) -> dict:
    """What each policy of the run's records (``records``: protocol → records) ran with: its
    checkpoint's sha256 (none for VS and the scripted policies, whose whole model is in their
    settings; several if the records mix), its inference settings, those not chosen on validation
    for its weights, the protocols, and where its settings were chosen (``tuning``: the ``ultradp
    tune`` records of what ships, given only while what ships is what the records ran:
    ``shipped``)."""
    table: dict[str, dict] = {}
    for protocol, rows in records.items():
        for r in rows:
            row = table.setdefault(
                r["policy"], {"checkpoint_sha256": [], "settings": [], "inherited_settings": [], "protocols": []}
            )
            for key, value in (("checkpoint_sha256", r.get("checkpoint_sha256")), ("settings", r.get("settings"))):
                if value not in row[key]:
                    row[key].append(value)
            row["inherited_settings"] = sorted({*row["inherited_settings"], *r.get("inherited_settings", [])})
            if protocol not in row["protocols"]:
                row["protocols"].append(protocol)
    for name, row in table.items():
        hash_now, settings_now = shipped(name)
        settings_now = json.loads(json.dumps(settings_now))  # as a record holds them
        current = row["checkpoint_sha256"] == [hash_now] and row["settings"] == [settings_now]
        row["tuned_on"] = [
            {"setting": t["setting"], "set": t["set"], "subjects": t["subjects"], "trials": t["trials"]}
            for t in (tuning(name) if current else [])
        ]
        row["ships_now"] = current
    return table


def reproduce(
    out: Path,
    docs: Path,
    plan: Plan = FULL,
    workers: int = 2,
    command: str = "ultradp reproduce",
    log=print,
    start: str = "placed",
) -> dict:
    """Run every part in order (resuming what ``out`` holds), rewriting the report after each
    one, so that an interrupted run leaves the parts it finished reported (the others marked
    pending); returns the results. Wall times add up over resumed runs (``out/wall_time.json``)."""
    from ultradp.eval.open_loop import open_loop_study
    from ultradp.eval.report import run_state_folder, write_report
    from ultradp.generate import generate
    from ultradp.policies.registry import make_policy

    # The paper and large protocols run the demonstrator with another hand too: SSIM's ceiling.
    paper_policies, missing = shipped(list(dict.fromkeys([*TABLE_II, *TABLE_III, REFERENCE, CEILING])))
    cohort_policies, _ = shipped([*COHORT_POLICIES, REFERENCE])
    policies = {"paper": paper_policies, "large": [*cohort_policies, CEILING], "shifted": cohort_policies}
    expected = expected_seconds(plan, policies)
    log(
        f"ultradp reproduce ({'quick' if plan == QUICK else 'full'}): expected wall time "
        f"{sum(expected.values()) / 3600:.1f} h ({', '.join(f'{k} {v / 60:.0f} min' for k, v in expected.items())})"
        + (f"; not shipped, left out: {', '.join(missing)}" if missing else "")
    )
    out.mkdir(parents=True, exist_ok=True)
    saved = run_state_folder(docs, start)
    restored = carry(saved, out, only_missing=True)
    if restored:
        log(f"  resuming the run recorded in {saved}: {', '.join(restored)}")
    clock = out / "wall_time.json"
    timings = json.loads(clock.read_text()) if clock.is_file() else {}
    ledger = out / "commits.json"  # part → the commits that ran (some of) it
    commits = json.loads(ledger.read_text()) if ledger.is_file() else {}
    results = {
        "command": command,
        "commit": _commit(),
        "mode": "quick" if plan == QUICK else "full",
        "plan": asdict(plan),
        "start": start,
        "expected_wall_time_s": sum(expected.values()),
        "not_shipped": missing,
        "open_loop": {},
        "protocols": {},
        "paired": {},
        "shifted_by_cohort": {},
        "paper_reported": PAPER,
    }

    def part(name: str, fn) -> None:
        t0 = time.perf_counter()
        fn()
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        clock.write_text(json.dumps(timings, indent=2) + "\n")
        commits[name] = sorted({*commits.get(name, []), results["commit"]})
        ledger.write_text(json.dumps(commits, indent=2) + "\n")
        log(f"  {name}: {timings[name] / 60:.1f} min in all")
        results.update(
            utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            part_wall_time_s=dict(timings),
            wall_time_s=sum(timings.values()),
            parts_done=list(timings),
            part_commits=dict(commits),
            pending=[p for p in PARTS if p not in timings],
        )
        results["goals"] = goals(results)
        write_report(results, out, docs)
        carry(out, saved, only_missing=False)

    # Tables II and III (the paper protocol), the large protocol and the shifted cohort
    cohorts = {name: load_population(name).subjects()[: plan.shifted_per_cohort] for name in SHIFTED_COHORTS}
    runs = {"paper": (subject_set("paper"), plan.paper_trials),
            "large": (load_population("unseen").subjects()[: plan.large_count], 1),
            "shifted": ([s for subjects in cohorts.values() for s in subjects], 1)}  # fmt: skip

    def closed_loop(name: str) -> None:
        subjects, trials = runs[name]
        summary = evaluate(
            policies[name],
            subjects,
            trials,
            seed=0,
            out=out / name,
            workers=workers,
            keep_first=name == "paper",
            start=start,
        )
        results["protocols"][name], results["paired"][name] = summary["policies"], summary["paired"]
        ids = {p: {s.id for s in runs[p][0]} for p in results["protocols"]}  # the protocols reported
        ran = {p: [r for r in _trials(out / p) if r["policy"] in policies[p] and r["subject"] in ids[p]] for p in ids}
        results["policies_run"] = policies_run(ran)
        if name == "shifted":
            for cohort, members in cohorts.items():
                cohort_ids = {s.id for s in members}
                chosen = [r for r in ran["shifted"] if r["subject"] in cohort_ids]
                results["shifted_by_cohort"][cohort] = summarise(chosen)["policies"]

    # Table I: fresh demonstrations, then the open-loop study
    known_dir, unseen_dir = out / "demos-known", out / "demos-unseen"

    ultradp = make_policy("ultradp")
    cache = out / "open_loop.json"  # Table I's figures, kept while the checkpoint stays the same

    def cached_study() -> dict | None:
        cached = json.loads(cache.read_text()) if cache.is_file() else {}
        return cached["figures"] if cached.get("checkpoint") == ultradp.checkpoint_hash else None

    def demonstrations() -> None:
        if cached_study() is not None:  # the study they feed is on record
            return
        generate(known_dir, "train", 1, DEMO_SEED, workers)
        generate(unseen_dir, "paper", plan.unseen_demos_per_subject, DEMO_SEED, workers)

    def study() -> None:
        if (figures := cached_study()) is not None:
            results["open_loop"] = figures
            return
        for name, folder, count in (("known", known_dir, plan.known_demos), ("unseen", unseen_dir, None)):
            episodes = sorted(p for p in (folder / "episodes").glob("*.zarr"))[:count]
            result = open_loop_study(ultradp, episodes, ultradp.n_exec)
            results["open_loop"][name] = {k: v for k, v in result.items() if k != "per_episode"}
        cache.write_text(json.dumps({"checkpoint": ultradp.checkpoint_hash, "figures": results["open_loop"]}) + "\n")

    # the paper's tables first: an interrupted run has reported the comparison that matters most
    part("paper", lambda: closed_loop("paper"))
    part("demonstrations", demonstrations)
    part("open_loop", study)
    part("large", lambda: closed_loop("large"))
    part("shifted", lambda: closed_loop("shifted"))
    return results


PARTS = ("paper", "demonstrations", "open_loop", "large", "shifted")
PROTOCOLS = ("paper", "large", "shifted")
RUN_STATE = ("wall_time.json", "commits.json", "open_loop.json", *(f"{p}/trials.jsonl" for p in PROTOCOLS))


def carry(source: Path, target: Path, only_missing: bool) -> list[str]:
    """Copy the run's small state (``RUN_STATE``) from ``source`` to ``target`` (only where
    ``target`` lacks a file, with ``only_missing``); returns the files copied."""
    copied = []
    for name in RUN_STATE:
        a, b = source / name, target / name
        if a.is_file() and not (only_missing and b.exists()):
            b.parent.mkdir(parents=True, exist_ok=True)
            b.write_bytes(a.read_bytes())
            copied.append(name)
    return copied


SIGNIFICANCE = 0.05  # McNemar's p below which "ahead of" is claimed (docs/evaluation.md, "Goals")


def _ahead_of(results: dict, rival: str) -> dict:
    """UltraDP against ``rival``: its success on the paper and large protocols, and McNemar's p
    on the large protocol's pairs. Ahead means higher on both and p < SIGNIFICANCE there."""
    protocols = results["protocols"]
    rates = {
        k: [protocols.get(k, {}).get(p, {}).get("success_rate") for p in ("ultradp", rival)] for k in ("paper", "large")
    }
    first, second = sorted(("ultradp", rival))
    pair = results["paired"].get("large", {}).get(f"{first} vs {second}")
    measured = {**rates, "mcnemar_p_large": pair["mcnemar_p"] if pair else None}
    if pair is None or any(None in r for r in rates.values()):
        return {"measured": measured, "met": None}
    ours, theirs = (pair["only_first_succeeds"], pair["only_second_succeeds"])[:: 1 if first == "ultradp" else -1]
    higher = all(a > b for a, b in rates.values())
    return {"measured": measured, "met": higher and ours > theirs and pair["mcnemar_p"] < SIGNIFICANCE}


def _strictly_ordered(ablations: dict[str, float], full: float | None) -> dict:
    """The full model strictly above every ablation and the one without the wrench strictly below
    the others; equal rates are listed as ties, and a tie is not an order."""
    if len(ablations) < 3 or full is None:
        return {"measured": ablations, "met": None}
    rates = {"ultradp": full, **ablations}
    names = sorted(rates)
    ties = [f"{a} = {b}" for i, a in enumerate(names) for b in names[i + 1 :] if rates[a] == rates[b]]
    others = [v for k, v in ablations.items() if k != "ultradp-no-wrench"]
    met = full > max(ablations.values()) and ablations["ultradp-no-wrench"] < min(others)
    return {"measured": {**ablations, "ties": ties}, "met": met}


def goals(results: dict) -> dict:
    """Each goal with the measured figure, whether it was met, and the table that shows it
    (``figure``: a heading of docs/results.md)."""
    paper, large = results["protocols"].get("paper", {}), results["protocols"].get("large", {})
    mine = paper.get("ultradp", {})
    rivals = [p for p in ("vs", "bc") if p in paper]
    successes_max = mine.get("max_force_success_n")
    ablations = {p: paper[p]["success_rate"] for p in TABLE_III[1:4] if p in paper}
    ahead = {p: _ahead_of(results, p) for p in rivals}
    ordered = _strictly_ordered(ablations, mine.get("success_rate"))
    return {
        "paper_success_rate": {"target": f">= {GOALS['paper_success_rate']}", "figure": "Table II",
                               "measured": mine.get("success_rate"),
                               "met": mine["success_rate"] >= GOALS["paper_success_rate"] if mine else None},
        "large_success_rate": {"target": f">= {GOALS['large_success_rate']}", "figure": "The large protocol",
                               "measured": large.get("ultradp", {}).get("success_rate"),
                               "met": large["ultradp"]["success_rate"] >= GOALS["large_success_rate"]
                               if "ultradp" in large else None},
        "ahead_of_vs_and_bc": {"target": f"success above VS and BC on the paper and large protocols, McNemar p < "
                                         f"{SIGNIFICANCE} on the large one", "figure": "Paired comparisons",
                               "measured": {p: a["measured"] for p, a in ahead.items()},
                               "met": None if not ahead or None in [a["met"] for a in ahead.values()]
                               else all(a["met"] for a in ahead.values())},
        "force_rate_n_per_s": {"target": f"<= {GOALS['force_rate_n_per_s']}", "figure": "Table II",
                               "measured": mine.get("force_rate_n_per_s"),
                               "met": (mine.get("force_rate_n_per_s") or np.inf) <= GOALS["force_rate_n_per_s"]
                               if mine else None},
        "max_force_in_successes_n": {"target": f"<= {GOALS['max_force_n']}", "figure": "Table II",
                                     "measured": successes_max,
                                     "met": successes_max <= GOALS["max_force_n"] if successes_max is not None
                                     else None},
        "ablations_ordered": {"target": "full model strictly best, without wrench strictly worst (ties are no order)",
                              "figure": "Table III", **ordered},
    }  # fmt: skip
