"""Populations, named subjects and sets, the published schemas."""

import json
from pathlib import Path

import numpy as np
import pytest

from ultradp.sim.anatomy import fat_thickness_m, trachea_gap_m
from ultradp.sim.population import (
    POPULATIONS_DIR,
    Population,
    PopulationError,
    json_schemas,
    load_population,
    subject_set,
)
from ultradp.sim.subject import SUBJECTS_DIR, Subject, SubjectDocumentError, load_subject

ROOT = Path(__file__).resolve().parents[1]


def test_sampling_is_deterministic_and_subjects_differ():
    population = load_population("unseen")
    assert population.sample(3) == load_population("unseen").sample(3)
    assert population.sample(3) != population.sample(4)
    assert population.sample(0).id == "unseen-0001"


def test_named_subjects_are_the_populations_samples():
    for name, count in (("train", 21), ("paper", 4)):
        subjects = load_population(name).subjects()
        assert len(subjects) == count
        for subject in subjects:
            assert load_subject(subject.id) == subject  # the shipped file is what the population gives
    paper = subject_set("paper")
    assert [s.id for s in paper] == ["unseen-f1", "unseen-f2", "unseen-m1", "unseen-m2"]
    assert [s.sex for s in paper] == ["female", "female", "male", "male"]
    train = subject_set("train")
    assert [s.id for s in train][:2] == ["train-01", "train-02"] and {s.sex for s in train} == {"female", "male"}


def test_sets_are_disjoint():
    names = ("train", "paper", "validation", "unseen", "shifted", "combined", "stratified", "train-wide")
    sets = {name: subject_set(name) for name in (*names, "validation-wide", "landmark-train")}
    assert [len(s) for s in sets.values()] == [21, 4, 200, 200, 100, 50, 240, 63, 100, 240]
    ids = [s.id for subjects in sets.values() for s in subjects]
    assert len(ids) == len(set(ids))
    seeds = [json.loads(p.read_text())["seed"] for p in POPULATIONS_DIR.glob("*.json")]
    assert len(seeds) == len(set(seeds))
    documents = {
        json.dumps(s.model_dump(exclude={"id"}), sort_keys=True) for subjects in sets.values() for s in subjects
    }
    assert len(documents) == len(ids)


def test_the_correlations_that_matter():
    subjects = subject_set("unseen")
    sex = np.array([s.sex == "male" for s in subjects])
    bmi = np.array([s.bmi for s in subjects])
    diameter = np.array([s.cca_diameter_m for s in subjects])
    assert diameter[sex].mean() > diameter[~sex].mean()
    for field, sign in (("cca_depth_m", 1), ("neck_circumference_m", 1), ("tissue_stiffness_n_per_m", -1)):
        values = np.array([getattr(s, field) for s in subjects])
        assert sign * np.corrcoef(bmi, values)[0, 1] > 0.3, field
    fat = np.array([fat_thickness_m(b) for b in bmi])
    assert np.corrcoef(bmi, fat)[0, 1] > 0.9


def test_the_shifted_cohort_is_shifted():
    unseen, shifted = subject_set("unseen"), subject_set("shifted")
    assert np.mean([s.bmi for s in shifted[:25]]) > np.mean([s.bmi for s in unseen]) + 7
    assert np.mean([s.neck_length_m for s in shifted[25:50]]) < np.mean([s.neck_length_m for s in unseen]) - 0.02
    heights = np.array([s.bifurcation_height_m for s in shifted[50:75]])
    assert np.all((heights <= 0.05) | (heights >= 0.088))
    assert min(abs(s.artery_angle_rad) for s in shifted[75:]) >= 0.25


def _document(**fields):
    document = json.loads((POPULATIONS_DIR / "unseen.json").read_text())
    for name, changes in fields.items():
        document["fields"][name].update(changes)
    return document


@pytest.mark.parametrize(
    ("changes", "named"),
    [({"bifurcation_height_m": {"high": 0.10}}, "fields.bifurcation_height_m"),
     ({"artery_angle_rad": {"low": -0.35, "high": 0.35}}, "fields.artery_angle_rad"),
     ({"cca_depth_m": {"high": 0.03}}, "fields.cca_depth_m"),
     ({"bmi": {"low": 10.0}}, "fields.bmi")],
)  # fmt: skip
def test_a_population_that_could_make_impossible_anatomy_is_rejected(changes, named):
    with pytest.raises(PopulationError) as caught:
        Population.from_json(json.dumps(_document(**changes)))
    assert any(field == named or message.startswith(named) for field, message in caught.value.problems), caught.value


def test_stratified_fields_are_placed_where_the_subject_allows_instead_of_rejected():
    """The same wide ranges stratified: each subject's value lies within what its other fields
    allow, so every document is valid (the sampler narrows, the loader need not refuse)."""
    wide = {"dist": "stratified"}
    document = _document(
        bifurcation_height_m={**wide, "low": 0.04, "high": 0.11},
        artery_angle_rad={**wide, "low": -0.35, "high": 0.35},
        cca_depth_m={**wide, "low": 0.010, "high": 0.03},
    )
    document["size"] = 60
    subjects = Population.from_json(json.dumps(document)).subjects()
    for s in subjects:
        assert s.bifurcation_height_m <= s.neck_length_m - 0.012 + 1e-9
    assert max(s.cca_depth_m for s in subjects) > 0.025 and max(abs(s.artery_angle_rad) for s in subjects) > 0.3


def test_a_draw_that_runs_the_artery_into_the_trachea_is_drawn_again_and_no_other_changes():
    """unseen-0075's first draw (a thin neck, a medial artery) would cross the trachea: it is
    drawn again; every subject whose first draw was possible is that first draw."""
    population = load_population("unseen")
    first = population._draw(74, 0)
    assert trachea_gap_m(Subject.model_construct(**first)) < 0
    redrawn = population.sample(74)
    assert redrawn.id == "unseen-0075" and trachea_gap_m(redrawn) >= 0
    for index in range(8):
        assert population.sample(index) == Subject.from_dict(population._draw(index, 0))


def test_a_stratified_artery_is_turned_or_raised_just_enough_to_pass_beside_the_trachea():
    """A stratified population of thin necks and deep, medial arteries: every subject valid (the
    sampler turns the angle or raises the artery), and the steepest medial band still filled."""
    wide = {"dist": "stratified"}
    document = _document(
        neck_circumference_m={**wide, "low": 0.28, "high": 0.34},
        artery_angle_rad={**wide, "low": -0.35, "high": 0.35},
        cca_depth_m={**wide, "low": 0.010, "high": 0.03},
        bifurcation_height_m={**wide, "low": 0.04, "high": 0.11},
    )
    document["size"] = 40
    subjects = Population.from_json(json.dumps(document)).subjects()
    assert all(trachea_gap_m(s) >= 0 for s in subjects)
    assert min(s.artery_angle_rad for s in subjects) < -0.25


def test_unknown_and_missing_population_fields_are_named():
    document = _document()
    document["fields"]["colour"] = {"dist": "uniform", "low": 0, "high": 1}
    with pytest.raises(PopulationError, match="fields.colour"):
        Population.from_json(json.dumps(document))
    document = _document()
    del document["fields"]["heart_rate_hz"]
    with pytest.raises(PopulationError, match="fields.heart_rate_hz: missing"):
        Population.from_json(json.dumps(document))


def test_a_subject_with_impossible_anatomy_names_the_field():
    document = json.loads((SUBJECTS_DIR / "default.json").read_text())
    with pytest.raises(SubjectDocumentError, match="bifurcation_height_m = 0.11 puts the bifurcation above the neck"):
        Subject.from_dict({**document, "bifurcation_height_m": 0.11})
    with pytest.raises(SubjectDocumentError, match="outside the neck") as caught:
        Subject.from_dict({**document, "artery_angle_rad": 0.35, "lateral_offset_m": 0.015})
    assert caught.value.problems[0][0] == "artery_angle_rad"
    with pytest.raises(
        SubjectDocumentError, match=r"takes an artery \(the CCA or a branch\) 8.7 mm into the trachea"
    ) as caught:
        Subject.from_dict({**document, "artery_angle_rad": -0.3, "bifurcation_height_m": 0.1})
    assert caught.value.problems[0][0] == "artery_angle_rad"
    with pytest.raises(SubjectDocumentError, match="0.4 mm into the trachea"):  # the CCA clear, its ECA not
        Subject.from_dict({**document, "artery_angle_rad": -0.26, "bifurcation_height_m": 0.08})
    assert trachea_gap_m(Subject.from_dict({**document, "artery_angle_rad": 0.25, "bifurcation_height_m": 0.1})) > 0
    with pytest.raises(SubjectDocumentError, match="cca_diameter_m: Input should be a valid number"):
        Subject.from_dict({**document, "cca_diameter_m": "6 mm"})


def test_the_published_schemas_are_up_to_date():
    for name, text in json_schemas().items():
        assert (ROOT / "docs" / name).read_text() == text, f"regenerate with python -m ultradp.sim.population ({name})"
    schema = json.loads((ROOT / "docs" / "subject.schema.json").read_text())
    assert schema["additionalProperties"] is False and "bifurcation_height_m" in schema["properties"]
