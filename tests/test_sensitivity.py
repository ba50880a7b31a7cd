"""Sensitivity maps (ultradp.eval.sensitivity): bands that add up, the goal judged per band,
the stratified and combined-shift populations they are measured on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ultradp.eval.harness import subject_hash
from ultradp.eval.sensitivity import (
    BANDS_PER_FIELD,
    FIELDS,
    START_EDGES,
    START_FIELD,
    _shortfall,
    sensitivity,
    start_offsets,
    write,
)
from ultradp.policies.registry import PRODUCT_POLICY
from ultradp.sim.population import load_population, subject_set
from ultradp.sim.subject import Subject, accepted_range, band_edges, band_of, load_subject


def test_bands_cut_the_accepted_range_as_the_issue_names_them():
    assert np.allclose(band_edges("cca_depth_m"), [0.010, 0.015, 0.020, 0.025, 0.030])  # 5 mm
    assert np.allclose(band_edges("bmi"), [16, 22, 28, 34, 40])  # 6 kg/m²
    edges = band_edges("bmi")
    assert [band_of(v, edges) for v in (16.0, 21.99, 22.0, 39.0, 40.0)] == [0, 0, 1, 3, 3]


STRATIFIED_BAND_FLOOR = 30  # subjects in every band of every mapped field (docs/evaluation.md)


def test_the_stratified_population_fills_every_band_with_valid_subjects():
    population = load_population("stratified")
    subjects = population.subjects()
    assert len(subjects) == 240 and len({s.id for s in subjects}) == 240
    for subject in subjects:  # each document valid as a client would send it
        assert Subject.from_dict(json.loads(json.dumps(subject.model_dump(mode="json"))), source="test") == subject
    for field in FIELDS:
        counts = np.bincount([band_of(getattr(s, field), band_edges(field)) for s in subjects], minlength=4)
        assert counts.min() >= STRATIFIED_BAND_FLOOR, (field, counts)
        low, high = accepted_range(field)
        values = [getattr(s, field) for s in subjects]
        assert min(values) >= low and max(values) <= high
    for field in ("bmi", "neck_length_m", "lateral_offset_m", "tissue_stiffness_n_per_m", "breathing_amplitude_m"):
        counts = np.bincount([band_of(getattr(s, field), band_edges(field)) for s in subjects], minlength=4)
        assert np.abs(counts - 240 / BANDS_PER_FIELD).max() <= 1, (field, counts)  # no other field narrows
        # these: one stratum per subject; a value rounded to the document's 6 decimals may cross an edge
    assert population.subjects() == subjects  # deterministic


def test_the_combined_shift_populations_carry_several_edges_at_once():
    heavy, slim = subject_set("combined")[:25], subject_set("combined")[25:]
    assert len(heavy) == len(slim) == 25
    for s in heavy:
        assert s.bmi >= 32 and s.cca_depth_m >= 0.022 - 1e-9 and s.bifurcation_height_m >= 0.085, s
        assert s.tissue_stiffness_n_per_m <= 900
    for s in slim:
        assert s.bmi <= 19 and s.cca_depth_m <= 0.012 and s.bifurcation_height_m <= 0.05 and s.neck_length_m <= 0.095
    unseen = subject_set("unseen")
    assert np.mean([abs(s.artery_angle_rad) for s in heavy + slim]) > np.mean([abs(s.artery_angle_rad) for s in unseen])


def _trial(policy: str, subject, success: bool, seed: int = 0) -> dict:
    return {
        "policy": policy,
        "subject": subject.id,
        "subject_sha256": subject_hash(subject),
        "seed": seed,
        "start": "placed",
        "success": success,
        "failure": None if success else "drifted_off",
        "max_fz_n": 5.0,
        "stop_offset_m": 0.002,
        "end_reason": "policy_stop",
        "safety_events": 0,
        "landmark_found_fraction": 0.9 if success else 0.2,
    }


def test_the_bands_add_up_to_the_overall_figures_and_the_goal_is_judged_per_band(tmp_path):
    subjects = load_population("stratified").subjects()[:80]
    deep = {s.id for s in subjects if s.cca_depth_m >= 0.025}
    assert 10 <= len(deep) < 40
    product = PRODUCT_POLICY  # judged by default
    trials = [_trial("expert", s, True) for s in subjects]
    trials += [_trial(product, s, s.id not in deep) for s in subjects]
    trials.append(_trial(product, subjects[0], True))  # a rerun of a trial counts once
    result = sensitivity(trials, {s.id: s for s in subjects})
    assert result["overall"][product]["n_trials"] == 80 and result["judged"] == product
    for field, data in result["fields"].items():
        for name in (product, "expert"):
            bands = [b["policies"][name] for b in data["bands"] if name in b["policies"]]
            assert sum(b["n_trials"] for b in bands) == 80, field
            wins = sum(round(b["success_rate"] * b["n_trials"]) for b in bands)
            assert wins == round(result["overall"][name]["success_rate"] * 80), field
    deepest = result["fields"]["cca_depth_m"]["bands"][3]
    assert deepest["policies"][product]["success_rate"] == 0.0
    assert deepest["policies"][product]["landmark_found"] == pytest.approx(0.2)
    assert deepest["goal"]["held"] is False and deepest["goal"]["lead_over_expert_points"] == -100
    assert result["fields"]["cca_depth_m"]["bands"][0]["goal"]["held"] is True
    assert not result["goal"]["held"] and any(
        b.startswith("cca_depth_m 0.025") for b in result["goal"]["bands_failing"]
    )
    the_expert = sensitivity(trials, {s.id: s for s in subjects}, judged="expert")  # as good everywhere
    assert the_expert["goal"]["held"] and the_expert["goal"]["bands_judged"] == result["goal"]["bands_judged"]

    run = tmp_path / "run"
    run.mkdir()
    (run / "trials.jsonl").write_text("".join(json.dumps(t) + "\n" for t in trials))
    written = write([(run, ())], subjects)
    assert written["goal"] == result["goal"]
    assert (run / "sensitivity.png").stat().st_size > 10_000
    assert (
        "**missed**" in (run / "sensitivity.md").read_text()
        and f"goal ({product})" in (run / "sensitivity.md").read_text()
    )
    with pytest.raises(KeyError, match="no subject document"):
        sensitivity(trials, {s.id: s for s in subjects[1:]})
    redrawn = subjects[2].model_copy(update={"bmi": subjects[2].bmi + 1.0})  # the population drew it again
    with pytest.raises(KeyError, match=f"trials of {redrawn.id} were scanned on another document of the subject"):
        sensitivity(trials, {s.id: s for s in subjects} | {redrawn.id: redrawn})


def test_the_command_writes_the_maps_and_names_what_is_missing(tmp_path, capsys):
    from ultradp.cli import main

    subjects = load_population("stratified").subjects()[:12]
    run = tmp_path / "run"
    run.mkdir()
    (run / "trials.jsonl").write_text("".join(json.dumps(_trial("ultradp", s, True)) + "\n" for s in subjects))
    assert main(["sensitivity", str(run), "--count", "12", "--out", str(tmp_path / "maps")]) == 2
    assert "no trials of ultradp-wide, the policy the goal is judged for" in capsys.readouterr().err
    assert main(["sensitivity", str(run), "--count", "12", "--out", str(tmp_path / "maps"), "--judged", "ultradp"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["policies"] == ["ultradp"]
    assert "| goal (ultradp) |" in (tmp_path / "maps" / "sensitivity.md").read_text()
    with (run / "trials.jsonl").open("a") as trials:  # a policy run on a few subjects only
        trials.write("".join(json.dumps(_trial("vs", s, False)) + "\n" for s in subjects[:3]))
    one_policy = ["--out", str(tmp_path / "one"), "--policy", "ultradp", "--judged", "ultradp"]
    assert main(["sensitivity", str(run), "--count", "12", *one_policy]) == 0
    one = json.loads((tmp_path / "one" / "sensitivity.json").read_text())
    assert one["policies"] == ["ultradp"] and one["overall"]["ultradp"]["n_trials"] == 12
    assert main(["sensitivity", str(run), "--count", "12", "--policy", "bc", "--judged", "bc"]) == 2  # none of it
    assert "no trials of bc" in capsys.readouterr().err
    assert main(["sensitivity", str(run), "--count", "5", "--out", str(tmp_path / "five"), "--judged", "ultradp"]) == 0
    assert "left out 7 trials of subjects beyond the first 5" in capsys.readouterr().err  # subjects 6-12
    five = json.loads((tmp_path / "five" / "sensitivity.json").read_text())
    assert five["overall"]["ultradp"]["n_trials"] == 5 and five["left_out_trials"] == 7
    (run / "trials.jsonl").write_text(
        "".join(json.dumps(_trial("ultradp", s, True)) + "\n" for s in load_population("train").subjects()[:1])
    )
    assert main(["sensitivity", str(run), "--count", "5", "--judged", "ultradp"]) == 2  # another population's subject
    assert "no subject document for" in capsys.readouterr().err
    assert main(["sensitivity", str(tmp_path / "nothing")]) == 2
    assert "no trials" in capsys.readouterr().err


def test_several_runs_map_together_each_policy_from_one(tmp_path, capsys):
    from ultradp.cli import main

    subjects = load_population("stratified").subjects()[:12]
    old, new = tmp_path / "old", tmp_path / "new"
    for folder, rate in ((old, 6), (new, 10)):  # the product's policy before and after a retrain
        folder.mkdir()
        trials = [_trial(PRODUCT_POLICY, s, i < rate) for i, s in enumerate(subjects)]
        trials += [_trial("vs", s, i < 4) for i, s in enumerate(subjects)] if folder == old else []
        (folder / "trials.jsonl").write_text("".join(json.dumps(t) + "\n" for t in trials))
    maps = tmp_path / "maps"
    assert main(["sensitivity", str(new), f"{old}:vs", "--count", "12", "--out", str(maps)]) == 0
    result = json.loads((maps / "sensitivity.json").read_text())
    assert result["overall"][PRODUCT_POLICY]["n_trials"] == 12
    assert round(result["overall"][PRODUCT_POLICY]["success_rate"] * 12) == 10  # the new run's, not both
    assert round(result["overall"]["vs"]["success_rate"] * 12) == 4
    assert result["sources"] == {PRODUCT_POLICY: str(new), "vs": str(old)}
    assert f"vs `{old}`" in (maps / "sensitivity.md").read_text()
    assert main(["sensitivity", str(new), str(old), "--count", "12", "--out", str(maps)]) == 2
    assert f"trials of {PRODUCT_POLICY} in both {new} and {old}" in capsys.readouterr().err
    assert main(["sensitivity", str(new), f"{old}:bc", "--count", "12", "--out", str(maps)]) == 2
    assert "no trials of bc in" in capsys.readouterr().err
    assert main(["sensitivity", str(new), f"{old}:vs", "--count", "12"]) == 2
    assert "the maps of several runs need a folder of their own (--out)" in capsys.readouterr().err
    assert not (new / "sensitivity.json").exists() and not (old / "sensitivity.json").exists()
    assert json.loads((maps / "sensitivity.json").read_text()) == result  # a refused call wrote nothing
    # both runs hold the product's policy, but only VS is asked for: nothing to refuse
    assert main(["sensitivity", str(new), str(old), "--policy", "vs", "--judged", "vs", "--count", "12",
                 "--out", str(tmp_path / "vs")]) == 0  # fmt: skip
    spec = "runs/train-x/policy-e017.pt:kappa=1.0,stop_frames=8"  # a spec with colons and commas
    with (new / "trials.jsonl").open("a") as trials:
        trials.write("".join(json.dumps(_trial(spec, s, True)) + "\n" for s in subjects))
    assert (
        main(
            [
                "sensitivity",
                str(old),
                f"{new}:{spec}+{PRODUCT_POLICY}",
                "--count",
                "12",
                "--judged",
                spec,
                "--out",
                str(tmp_path / "spec"),
            ]
        )
        == 2
    )  # the product's policy in both again
    assert f"trials of {PRODUCT_POLICY} in both {old} and {new}" in capsys.readouterr().err
    assert main(["sensitivity", f"{old}:vs", f"{new}:{spec}+{PRODUCT_POLICY}", "--count", "12", "--judged", spec,
                 "--out", str(tmp_path / "spec")]) == 0  # fmt: skip
    mapped = json.loads((tmp_path / "spec" / "sensitivity.json").read_text())
    assert mapped["sources"] == {spec: str(new), PRODUCT_POLICY: str(new), "vs": str(old)}


def test_a_missed_band_says_which_limit_it_crossed():
    assert _shortfall({"drop_points": 20.0, "lead_over_expert_points": -12.0}) == (
        "20.0 below overall; 12.0 behind the demonstrator"
    )
    assert _shortfall({"drop_points": 9.0, "lead_over_expert_points": -10.2}) == "10.2 behind the demonstrator"
    assert _shortfall({"drop_points": 16.0, "lead_over_expert_points": None}) == "16.0 below overall"


def test_the_start_band_is_where_the_artery_lay_across_the_probe_at_the_start(tmp_path):
    default = load_subject("default")
    subjects = [
        Subject.model_validate({**default.model_dump(), "id": f"lateral-{mm}", "lateral_offset_m": mm / 1000})
        for mm in (4, 9, 15)
    ]
    trials = [_trial(PRODUCT_POLICY, s, s.lateral_offset_m < 0.01, seed) for s in subjects for seed in (0, 1)]
    offsets = start_offsets(trials, {s.id: s for s in subjects})
    for seed in (0, 1):  # the artery moves across the probe with the subject's offset, mm for mm
        across = [offsets[s.id, seed, "placed"] for s in subjects]
        assert np.diff(across) == pytest.approx([0.005, 0.006], abs=5e-4)
    assert offsets["lateral-15", 0, "placed"] > START_EDGES[-2]  # out of the image at this start
    unnamed = {k: v for k, v in trials[0].items() if k != "start"}  # written before records named their start
    assert list(start_offsets([unnamed], {s.id: s for s in subjects})) == [("lateral-4", 0, "blind")]
    run = tmp_path / "run"
    run.mkdir()
    (run / "trials.jsonl").write_text("".join(json.dumps(t) + "\n" for t in trials))
    result = write([(run, ())], subjects)
    start = result["fields"][START_FIELD]
    assert start["edges"] == list(START_EDGES)
    counted = [b["policies"].get(PRODUCT_POLICY, {}).get("n_trials", 0) for b in start["bands"]]
    assert sum(counted) == 6 and counted[-1] >= 1
    assert start["bands"][-1]["policies"][PRODUCT_POLICY]["success_rate"] == 0.0  # the failures began out of sight
    assert all(b["goal"]["held"] is None for b in start["bands"])  # a property of the start: not judged
    assert f"**{START_FIELD}** (the start, not judged" in (run / "sensitivity.md").read_text()
