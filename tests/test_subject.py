"""The subject document: strict validation with messages that name the field."""

import json

import pytest

from ultradp.sim.subject import (
    SUBJECTS_DIR,
    Subject,
    SubjectDocumentError,
    load_subject,
    neck_circumference_band_m,
    subject_names,
)


def _document(**changes):
    document = json.loads((SUBJECTS_DIR / "default.json").read_text())
    document.update(changes)
    return document


def _problems(document) -> list[tuple[str, str]]:
    with pytest.raises(SubjectDocumentError) as caught:
        Subject.from_dict(document)
    assert str(caught.value).startswith("invalid subject document")
    return caught.value.problems


def test_default_subject_exists_and_is_valid():
    assert "default" in subject_names()
    subject = load_subject("default")
    assert subject.id == "default"
    assert 0.28 <= subject.neck_circumference_m <= 0.46


def test_unknown_key_is_named_with_the_allowed_fields():
    [(field, message)] = _problems(_document(neck_colour="pale"))
    assert field == "neck_colour"
    assert "unknown field" in message and "neck_length_m" in message


def test_unknown_nested_key_is_named_by_its_path():
    [(field, message)] = _problems(_document(placement={"x_m": 0.0, "tilt": 1}))
    assert field == "placement.tilt"
    assert "jitter_x_m" in message


def test_wrong_type_names_the_field_and_its_range():
    [(field, message)] = _problems(_document(bmi="25"))
    assert field == "bmi"
    assert "16" in message and "40" in message and "str" in message


def test_boolean_is_not_a_number():
    [(field, _)] = _problems(_document(age_years=True))
    assert field == "age_years"


@pytest.mark.parametrize(
    ("field", "value", "lo", "hi"),
    [
        ("bmi", 55.0, "16", "40"),
        ("neck_length_m", 0.05, "0.08", "0.16"),
        ("tissue_stiffness_n_per_m", 9000, "500", "3000"),
    ],
)
def test_out_of_range_names_the_field_and_the_allowed_range(field, value, lo, hi):
    [(named, message)] = _problems(_document(**{field: value}))
    assert named == field
    assert f"{lo} ≤ {field} ≤ {hi}" in message


def test_impossible_neck_for_the_body_names_the_field_and_its_band():
    lo, hi = neck_circumference_band_m("female", 18.0)
    [(field, message)] = _problems(_document(bmi=18.0, neck_circumference_m=round(hi + 0.02, 3)))
    assert field == "neck_circumference_m"
    assert f"{lo:.3f}" in message and f"{hi:.3f}" in message


def test_placement_that_leaves_the_table_is_impossible():
    [(field, message)] = _problems(_document(placement={"x_m": 0.05, "jitter_x_m": 0.03}))
    assert field == "placement.x_m"
    assert "0.06" in message


def test_missing_field_is_named():
    document = _document()
    del document["sex"]
    [(field, message)] = _problems(document)
    assert field == "sex" and "missing" in message


def test_every_problem_is_reported_at_once():
    problems = _problems(_document(bmi=99.0, sex="other", extra=1))
    assert {field for field, _ in problems} == {"bmi", "sex", "extra"}


def test_invalid_json_is_a_document_error():
    with pytest.raises(SubjectDocumentError, match="not valid JSON"):
        Subject.from_json("{bmi: 3")


def test_unknown_name_lists_the_named_subjects():
    with pytest.raises(KeyError, match="default"):
        load_subject("nobody")


def test_load_from_a_file(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(_document(id="from-file")))
    assert load_subject(path).id == "from-file"


def test_placement_sampling_is_deterministic_and_within_its_jitter():
    placement = load_subject("default").placement
    assert placement.sample(7) == placement.sample(7)
    assert placement.sample(7) != placement.sample(8)
    nominal = placement.sample(None)
    assert (nominal.x_m, nominal.head_turn_rad) == (placement.x_m, placement.head_turn_rad)
    for seed in range(50):
        trial = placement.sample(seed)
        assert abs(trial.x_m - placement.x_m) <= placement.jitter_x_m
        assert abs(trial.yaw_rad - placement.yaw_rad) <= placement.jitter_yaw_rad
