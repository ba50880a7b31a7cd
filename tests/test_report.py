"""The results report of ``ultradp reproduce``, from constructed trials with known figures."""

import json

import pytest

from ultradp.eval.harness import summarise
from ultradp.eval.report import heading_anchor, write_report
from ultradp.eval.reproduce import PAPER, PARTS, QUICK, expected_seconds, goals

REQUIRED = (
    "success_rate",
    "ci95",
    "n_trials",
    "landmark_distance_px",
    "ssim",
    "expert_score_proxy",
    "force_rate_n_per_s",
    "max_force_n",
    "failure_types",
)


def _trial(policy, i, success, max_fz=3.0, rate=0.15):
    return {
        "policy": policy,
        "subject": f"s{i}",
        "seed": i,
        "trial": 0,
        "success": success,
        "failure": None if success else "stopped early",
        "clear_and_centred_fraction": 0.8,
        "mean_fz_n": 2.0,
        "max_fz_n": max_fz,
        "force_rate_n_per_s": rate,
        "duration_s": 20.0,
        "safety_events": 0,
        "landmark_distance_px": 5.0,
        "landmark_distance_mm": 1.5,
        "landmark_distance_gt_px": 4.0,
        "ssim": 0.5,
        "expert_score_proxy": 8.0 if success else 6.0,
    }


def _results(rates: dict[str, int], n=20):
    trials = [_trial(p, i, i < k) for p, k in rates.items() for i in range(n)]
    summary = summarise(trials)
    cohort = {"shifted-bmi": summary["policies"]}
    results = {"command": "ultradp reproduce", "commit": "abc", "utc": "2026-12-14T00:00:00Z", "mode": "full",
               "plan": {}, "expected_wall_time_s": 3600.0, "wall_time_s": 3500.0, "not_shipped": [],
               "open_loop": {"known": {"episodes": 0, "chunks": 0}, "unseen": {"episodes": 0, "chunks": 0}},
               "protocols": {"paper": summary["policies"], "large": summary["policies"],
                             "shifted": summary["policies"]},
               "paired": {"paper": summary["paired"], "large": summary["paired"], "shifted": summary["paired"]},
               "shifted_by_cohort": cohort, "paper_reported": PAPER, "parts_done": list(PARTS),
               "pending": []}  # fmt: skip
    results["goals"] = goals(results)
    return results


def test_goals_compare_the_measured_figures_with_their_targets():
    g = _results(
        {"ultradp": 19, "vs": 12, "bc": 10, "ultradp-no-wrench": 8, "ultradp-no-pose": 14, "ultradp-no-wrench-pose": 11}
    )["goals"]
    assert g["paper_success_rate"]["measured"] == pytest.approx(0.95) and g["paper_success_rate"]["met"]
    assert g["ahead_of_vs_and_bc"]["met"] and g["force_rate_n_per_s"]["met"] and g["max_force_in_successes_n"]["met"]
    assert g["ablations_ordered"]["met"]
    g = _results(
        {"ultradp": 8, "vs": 12, "bc": 8, "ultradp-no-wrench": 9, "ultradp-no-pose": 5, "ultradp-no-wrench-pose": 11}
    )["goals"]
    assert not g["paper_success_rate"]["met"] and not g["ahead_of_vs_and_bc"]["met"]
    assert g["ablations_ordered"]["met"] is False
    assert _results({"ultradp": 8, "vs": 12})["goals"]["ablations_ordered"]["met"] is None  # not measured


def test_a_goal_is_met_on_its_statistics_not_on_a_point_estimate_or_a_tie():
    # Higher on both protocols, but 19 against 17 of 20 paired trials is 2 discordant pairs: McNemar p = 0.5.
    g = _results({"ultradp": 19, "vs": 17, "bc": 10})["goals"]["ahead_of_vs_and_bc"]
    assert g["measured"]["vs"]["mcnemar_p_large"] == pytest.approx(0.5) and g["met"] is False
    assert g["measured"]["bc"]["mcnemar_p_large"] < 0.05  # 9 to 0
    # The full model level with an ablation is a tie, not an order; so is the worst level with another.
    g = _results({"ultradp": 14, "ultradp-no-wrench": 8, "ultradp-no-pose": 14, "ultradp-no-wrench-pose": 11})["goals"]
    assert g["ablations_ordered"]["met"] is False
    assert g["ablations_ordered"]["measured"]["ties"] == ["ultradp = ultradp-no-pose"]
    g = _results({"ultradp": 16, "ultradp-no-wrench": 8, "ultradp-no-pose": 14, "ultradp-no-wrench-pose": 8})["goals"]
    assert g["ablations_ordered"]["met"] is False
    assert g["ablations_ordered"]["measured"]["ties"] == ["ultradp-no-wrench = ultradp-no-wrench-pose"]


def test_the_report_holds_every_required_figure_per_protocol_and_policy(tmp_path):
    results = _results({"ultradp": 15, "vs": 12, "bc": 10})
    docs = tmp_path / "docs"
    (docs).mkdir()
    (docs / "results-discussion.md").write_text("Why they differ, measured.")
    write_report(results, tmp_path / "runs", docs)
    written = json.loads((docs / "results.json").read_text())
    for protocol in ("paper", "large", "shifted"):
        for policy in ("ultradp", "vs", "bc"):
            assert set(REQUIRED) <= set(written["protocols"][protocol][policy])
    text = (docs / "results.md").read_text()
    assert "`ultradp reproduce` at commit `abc`" in text and "Why they differ, measured." in text
    assert "| ultradp | 75 % |" in text and "| vs | 60 % |" in text
    # the paper's figures beside ours: Tables II and III under each policy's row, Table I under each set's
    assert "| *paper: ultradp* | 95 % (19/20) | – | 20 | 5.71 | – | 0.768 | 7.11 (people, 0–10) | 0.187 |" in text
    assert "| *paper: bc* | 30 % (6/20) |" in text
    assert "| *paper: unseen* | – | – | 13.5 / – / 22.1 (transverse) |" in text
    for name, heading in (("ahead_of_vs_and_bc", "## Paired comparisons"), ("paper_success_rate", "## Table II:")):
        row = next(line for line in text.splitlines() if line.startswith(f"| {name} |"))
        anchor = row.rsplit("](#", 1)[1].split(")")[0]  # the row links the table that shows its figure
        title = next(line for line in text.splitlines() if line.startswith(heading))[3:]
        assert anchor == heading_anchor(title) and " " not in anchor and anchor.islower()
    assert heading_anchor("Table II: the paper protocol (4 unseen subjects × trials), UltraDP") == (
        "table-ii-the-paper-protocol-4-unseen-subjects--trials-ultradp"
    )
    assert (docs / "images" / "results-success-by-cohort.png").stat().st_size > 1000
    assert "## Across the whole human range" not in text  # no maps made: no section
    (docs / "sensitivity").mkdir()
    (docs / "sensitivity" / "sensitivity.md").write_text("| overall | ultradp: 9/10 (60–98) |\n")
    (docs / "sensitivity" / "about.md").write_text("Measured at commit `abc`.\n")  # how the maps were made
    before = {name: (docs / name).read_text() for name in ("results.md", "results.json")}
    with pytest.raises(ValueError, match="about.md: a section measured apart begins with its '## ' heading"):
        write_report(results, tmp_path / "runs", docs)
    assert {name: (docs / name).read_text() for name in before} == before  # refused before anything is written
    (docs / "sensitivity" / "about.md").write_text("## Across the whole human range\n\nMeasured at commit `abc`.\n")
    (docs / "combined").mkdir()  # a section measured apart without maps: its text alone
    (docs / "combined" / "about.md").write_text("## Several traits at once\n\n| combined-heavy | 18/25 |\n")
    (docs / "results-since.md").write_text("> **Out of date**: a checkpoint changed after the run at `def`.\n")
    write_report(results, tmp_path / "runs", docs)
    assert "Out of date" not in (docs / "results.md").read_text()  # a note of another run does not date this one
    (docs / "results-since.md").write_text("> **Out of date**: a checkpoint changed after the run at `abc`.\n")
    write_report(results, tmp_path / "runs", docs)
    text = (docs / "results.md").read_text()
    assert "Measured at commit `abc`." in text
    assert "![success against each subject field](sensitivity/sensitivity.png)" in text
    assert "| overall | ultradp: 9/10 (60–98) |" in text and "| combined-heavy | 18/25 |" in text
    # the banner under the run's line, the sections measured apart after the run's figures, in their order
    order = ["Generated by", "> **Out of date**", "## Figures", "## Across the whole", "## Several traits",
             "## The paper's numbers", "## Discussion"]  # fmt: skip
    assert [text.index(mark) for mark in order] == sorted(text.index(mark) for mark in order)
    assert (docs / "images" / "results-failure-types.png").stat().st_size > 1000


def test_an_incomplete_run_reports_what_it_finished_and_marks_the_rest_pending(tmp_path):
    results = _results({"ultradp": 15, "vs": 12, "bc": 10})
    for name in ("large", "shifted"):
        del results["protocols"][name], results["paired"][name]
    results["shifted_by_cohort"], results["pending"], results["open_loop"] = {}, ["large", "shifted"], {}
    results["goals"] = goals(results)
    assert results["goals"]["large_success_rate"]["met"] is None  # not measured, not failed
    assert results["goals"]["ahead_of_vs_and_bc"]["met"] is None  # ahead on the paper protocol alone is not the goal
    write_report(results, tmp_path / "runs", tmp_path / "docs")
    text = (tmp_path / "docs" / "results.md").read_text()
    assert "**Incomplete run**: large, shifted not run yet" in text and text.count("(pending)") == 3
    assert "| ultradp | 75 % |" in text


def test_the_expected_wall_time_counts_every_trial():
    policies = {"paper": ["ultradp", "vs"], "large": ["ultradp"], "shifted": ["ultradp"]}
    seconds = expected_seconds(QUICK, policies)
    assert seconds["paper"] == pytest.approx(4 * 1 * (9.0 + 14.0 + 9.0))  # expert reference + ultradp + vs
    assert seconds["large"] == pytest.approx(QUICK.large_count * (9.0 + 14.0))


def test_report_only_rewrites_the_report_from_the_saved_results(tmp_path, capsys):
    from ultradp.cli import main

    docs = tmp_path / "docs"
    assert main(["reproduce", "--report-only", "--docs", str(docs), "--out", str(tmp_path / "runs")]) == 2
    assert "no results at" in capsys.readouterr().err
    docs.mkdir()
    (docs / "results.json").write_text(json.dumps(_results({"ultradp": 15, "vs": 12, "bc": 10})))
    (docs / "results-discussion.md").write_text("Edited after reading.")
    (docs / "images").mkdir()
    (docs / "images" / "results-force-traces.png").write_bytes(b"drawn by the run")  # its episodes are gone
    assert main(["reproduce", "--report-only", "--docs", str(docs), "--out", str(tmp_path / "runs")]) == 0
    text = (docs / "results.md").read_text()
    assert "Edited after reading." in text
    assert "![force traces](images/results-force-traces.png)" in text and "![landmark distance]" not in text


def test_a_run_carried_in_the_repository_is_restored_only_where_the_run_folder_lacks_it(tmp_path):
    from ultradp.eval.reproduce import RUN_STATE, carry

    saved, out = tmp_path / "docs" / "results-run", tmp_path / "runs"
    (saved / "paper").mkdir(parents=True)
    (saved / "paper" / "trials.jsonl").write_text('{"policy": "vs"}\n')
    (saved / "wall_time.json").write_text('{"paper": 10.0}')
    (out / "large").mkdir(parents=True)
    (out / "wall_time.json").write_text('{"paper": 99.0}')  # the run folder's own: kept
    assert carry(saved, out, only_missing=True) == ["paper/trials.jsonl"]
    assert json.loads((out / "wall_time.json").read_text()) == {"paper": 99.0}
    (out / "large" / "trials.jsonl").write_text('{"policy": "bc"}\n')
    (out / "scratch.bin").write_bytes(b"x")  # not part of the run's state: never carried
    assert carry(out, saved, only_missing=False) == ["wall_time.json", "paper/trials.jsonl", "large/trials.jsonl"]
    assert json.loads((saved / "wall_time.json").read_text()) == {"paper": 99.0}
    assert not (saved / "scratch.bin").exists() and "shifted/trials.jsonl" in RUN_STATE


def test_the_report_opens_with_what_each_policy_ran_and_where_its_settings_were_chosen(tmp_path):
    from ultradp.eval.reproduce import policies_run

    def record(policy, sha, kappa, protocol_seed):
        return {"policy": policy, "checkpoint_sha256": sha, "settings": {"kappa": kappa, "n_exec": None},
                "inherited_settings": ["stop_frames"] if policy == "bc" else [], "seed": protocol_seed}  # fmt: skip

    records = {
        "paper": [record("ultradp", "a" * 64, 1.0, 0), record("bc", "b" * 64, 1.0, 0), record("vs", None, 0.5, 0)],
        "large": [record("ultradp", "a" * 64, 1.0, 1), record("bc", "c" * 64, 1.0, 1)],  # bc's records mix two files
    }
    now = {
        "ultradp": ("a" * 64, {"kappa": 1.0, "n_exec": None}),
        "bc": ("c" * 64, {"kappa": 1.0, "n_exec": None}),
        "vs": (None, {"kappa": 0.25, "n_exec": None}),
    }  # fmt: skip — vs retuned since its records
    tuned = {"ultradp": [{"setting": "kappa", "set": "validation", "subjects": 20, "trials": 1, "chosen": 1.0}]}
    table = policies_run(records, shipped=now.__getitem__, tuning=lambda name: tuned.get(name, []))
    assert table["ultradp"]["tuned_on"] == [{"setting": "kappa", "set": "validation", "subjects": 20, "trials": 1}]
    assert table["ultradp"]["protocols"] == ["paper", "large"] and table["ultradp"]["ships_now"]
    assert table["bc"]["checkpoint_sha256"] == ["b" * 64, "c" * 64] and not table["bc"]["ships_now"]
    assert not table["vs"]["ships_now"] and table["vs"]["tuned_on"] == []
    results = _results({"ultradp": 15, "vs": 12, "bc": 10})
    results["policies_run"] = table
    write_report(results, tmp_path / "runs", tmp_path / "docs")
    text = (tmp_path / "docs" / "results.md").read_text()
    assert text.index("## The policies run") < text.index("## Goals")
    assert "| ultradp | `aaaaaaaaaaaa…` | kappa=1.0 | kappa on `validation` (20 subjects × 1) | paper, large |" in text
    assert "| bc | `bbbbbbbbbbbb…`, `cccccccccccc…` | kappa=1.0 | not what ships now; taken over from other weights: " \
        "stop_frames | paper, large |" in text  # fmt: skip
    assert "| vs | – | kappa=0.5 | not what ships now | paper |" in text
    del results["policies_run"]  # a run made before its records named their checkpoints
    write_report(results, tmp_path / "runs", tmp_path / "docs")
    assert "(not in this run's results" in (tmp_path / "docs" / "results.md").read_text()


def test_where_settings_were_chosen_is_read_from_what_ships_for_what_a_spec_leaves_to_it():
    from ultradp.eval.reproduce import tuning_records

    shipped = {r["setting"] for r in tuning_records("ultradp")}
    assert {"kappa", "stop_frames"} <= shipped  # docs/policy.md: both chosen on validation for its weights
    assert {r["setting"] for r in tuning_records("ultradp:kappa=0.5")} == shipped - {"kappa"}  # the spec sets it
    assert tuning_records("expert") == []
