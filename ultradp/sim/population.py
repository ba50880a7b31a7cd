"""Populations of subjects: distributions per field, the correlations that matter, and a seed.

A population document (``ultradp/sim/populations/*.json``; public format, JSON Schema in
``docs/population.schema.json``) gives, for each numeric field of the subject document, a
distribution — ``normal`` (mean, sd), ``uniform`` (low, high) or ``intervals`` (uniform within
one of several [low, high] intervals) — clipped to [low, high]. Means and standard deviations
may depend on sex (``{"female": …, "male": …}``), and ``bmi_slope`` adds slope × (BMI − 25), so
that BMI drives fat thickness (through the anatomy), artery depth, tissue stiffness and neck
circumference. Sampling is deterministic: subject ``i`` of a population with seed ``s`` is drawn
from ``SeedSequence([s, i])``; populations' seeds are disjoint.

A ``stratified`` field covers [low, high] evenly (Latin hypercube sampling): of a population of
``size`` subjects, each of the range's ``size`` equal strata holds exactly one subject's value,
the strata shuffled per field from the population's seed, so every band of every stratified field
is filled in proportion to its width, whatever the other fields. A stratified value is placed
within what the subject's other fields allow (a neck circumference within its sex and BMI's band,
an artery that stays inside the neck, a bifurcation below its top), so every subject is valid;
bands beyond what some subjects allow hold fewer (the sensitivity maps count them).

A population that could produce impossible anatomy — a bifurcation above the neck, an artery
outside it — from fields that are not stratified is rejected at load, from the extremes of its
clipped ranges. An artery that would run through the trachea depends on too many fields at once
for that: such a draw is drawn again (a stratified subject's angle is first turned laterally, or
its artery raised, just enough, where that keeps it beside the trachea), so a subject whose first
draw is possible is unchanged (docs/decisions.md, 65).

Subject sets by name: ``train`` (the 21 named training subjects), ``paper`` (the paper
protocol's four unseen subjects), ``validation``, ``unseen``, ``shifted`` (four populations, one
field moved each), ``combined`` (two populations with several fields near their accepted edges at
once: heavy, deep and high; slim, shallow and low) and ``stratified`` (240 subjects spread evenly
over every field's full accepted range), all populations; ``train-wide`` (63) and
``validation-wide`` (100), stratified alike, train and choose the wide recipe (docs/policy.md);
``landmark-train`` (240, stratified alike) gives the wide landmark network more subjects' frames
than the 63 scanned for demonstrations (docs/decisions.md, 79; its model card, `weights/landmark-wide.md`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ultradp.documents import DocumentError, StrictModel, bounded
from ultradp.sim.anatomy import trachea_gap_m
from ultradp.sim.subject import (
    BRANCH_ROOM_M,
    MAX_ARTERY_DEPTH_FRACTION,
    MAX_ARTERY_DRIFT_M,
    SUBJECTS_DIR,
    HeadMotion,
    Placement,
    Subject,
    accepted_range,
    load_subject,
    neck_circumference_band_m,
)

POPULATIONS_DIR = Path(__file__).parent / "populations"
NAMED_SETS = {"train": ("train", 21), "paper": ("paper", 4)}
POPULATION_SETS = {
    "validation": ("validation",),
    "unseen": ("unseen",),
    "shifted": ("shifted-bmi", "shifted-neck", "shifted-bifurcation", "shifted-angle"),
    "combined": ("combined-heavy", "combined-slim"),
    "stratified": ("stratified",),
    "train-wide": ("train-wide",),
    "validation-wide": ("validation-wide",),
    "landmark-train": ("landmark-train",),
}
SAMPLED_FIELDS = (
    "age_years",
    "bmi",
    "neck_length_m",
    "neck_circumference_m",
    "tissue_stiffness_n_per_m",
    "breathing_amplitude_m",
    "breathing_rate_hz",
    "cca_diameter_m",
    "cca_depth_m",
    "artery_angle_rad",
    "lateral_offset_m",
    "bifurcation_height_m",
    "heart_rate_hz",
    "ijv_diameter_m",
)

PerSex = float | dict[Literal["female", "male"], float]


class PopulationError(DocumentError):
    """A population document failed validation."""


class Distribution(StrictModel):
    """One field's distribution, clipped to [low, high]."""

    dist: Literal["normal", "uniform", "intervals", "stratified"]
    low: float
    high: float
    mean: PerSex | None = None
    sd: PerSex | None = None
    intervals: list[list[float]] | None = None  # [[low, high], …]
    bmi_slope: float = 0.0  # added: slope × (BMI − 25)

    @model_validator(mode="after")
    def _complete(self) -> Distribution:
        if self.low > self.high:
            raise ValueError(f"low = {self.low} must not exceed high = {self.high}")
        if self.dist == "normal" and (self.mean is None or self.sd is None):
            raise ValueError("a normal distribution needs mean and sd")
        if self.dist == "intervals" and (not self.intervals or any(len(i) != 2 or i[0] > i[1] for i in self.intervals)):
            raise ValueError("an intervals distribution needs intervals, each [low, high]")
        return self

    def _value(self, value: PerSex, sex: str) -> float:
        return float(value[sex]) if isinstance(value, dict) else float(value)

    def draw(self, rng: np.random.Generator, sex: str, bmi: float) -> float:
        """A value (not for ``stratified``: :meth:`Population.sample` places those)."""
        if self.dist == "normal":
            x = rng.normal(self._value(self.mean, sex), self._value(self.sd, sex))
        elif self.dist == "uniform":
            x = rng.uniform(self.low, self.high)
        else:
            lo, hi = self.intervals[int(rng.integers(len(self.intervals)))]
            x = rng.uniform(lo, hi)
        return float(np.clip(x + self.bmi_slope * (bmi - 25.0), self.low, self.high))


class Population(StrictModel):
    """A cohort: distributions per field, sexes, placement and head motion, and a seed."""

    document_error: ClassVar[type[DocumentError]] = PopulationError
    document_kind: ClassVar[str] = "population document"

    name: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]*$")]
    seed: Annotated[int, Field(ge=0)]
    size: Annotated[int, bounded(1, 100000, "subjects", "how many subjects")]
    female_fraction: Annotated[float, bounded(0.0, 1.0, "", "probability of a female subject")] = 0.5
    sexes: list[Literal["female", "male"]] | None = None  # fixed sexes, one per subject, instead
    id_format: str = "{name}-{index:04d}"  # index counts from 1
    ids: list[str] | None = None  # explicit subject ids, one per subject, instead
    fields: dict[str, Distribution]
    placement: Placement = Placement()
    head_motion: HeadMotion = HeadMotion()

    @model_validator(mode="after")
    def _sound(self) -> Population:
        unknown = sorted(set(self.fields) - set(SAMPLED_FIELDS))
        if unknown:
            raise ValueError(f"fields.{unknown[0]}: not a sampled subject field (sampled: {', '.join(SAMPLED_FIELDS)})")
        missing = sorted(set(SAMPLED_FIELDS) - set(self.fields))
        if missing:
            raise ValueError(f"fields.{missing[0]}: missing; every sampled field needs a distribution")
        for name in ("sexes", "ids"):
            given = getattr(self, name)
            if given is not None and len(given) != self.size:
                raise ValueError(f"{name}: {len(given)} given for size {self.size}")
        f = self.fields
        stratified = {name for name, dist in f.items() if dist.dist == "stratified"}
        for name, dist in f.items():
            lo, hi = accepted_range(name)
            if dist.low < lo or dist.high > hi:
                raise ValueError(f"fields.{name}: range [{dist.low}, {dist.high}] leaves the allowed {lo} … {hi}")
        if (
            "bifurcation_height_m" not in stratified
            and f["bifurcation_height_m"].high > f["neck_length_m"].low - BRANCH_ROOM_M
        ):
            raise ValueError(
                f"fields.bifurcation_height_m: high = {f['bifurcation_height_m'].high} can put the bifurcation "
                f"above the shortest neck ({f['neck_length_m'].low} m); need ≤ neck_length_m.low − {BRANCH_ROOM_M}"
            )
        drift = (
            max(abs(f["lateral_offset_m"].low), abs(f["lateral_offset_m"].high))
            + math.sin(max(abs(f["artery_angle_rad"].low), abs(f["artery_angle_rad"].high)))
            * f["bifurcation_height_m"].high
        )
        if drift > MAX_ARTERY_DRIFT_M and "artery_angle_rad" not in stratified:
            raise ValueError(
                f"fields.artery_angle_rad: with lateral_offset_m and bifurcation_height_m it can take the artery "
                f"{drift * 1000:.0f} mm off the scan line, outside the neck (limit {MAX_ARTERY_DRIFT_M * 1000:.0f} mm)"
            )
        deepest = f["cca_depth_m"].high + f["cca_diameter_m"].high / 2
        thinnest = f["neck_circumference_m"].low / (2 * math.pi)
        if deepest > MAX_ARTERY_DEPTH_FRACTION * thinnest and "cca_depth_m" not in stratified:
            raise ValueError(
                f"fields.cca_depth_m: high = {f['cca_depth_m'].high} can put the artery outside the thinnest neck "
                f"({f['neck_circumference_m'].low} m); need depth + radius ≤ {MAX_ARTERY_DEPTH_FRACTION} × radius"
            )
        return self

    def sample(self, index: int) -> Subject:
        """Subject ``index`` (0-based) of the population: its first draw whose artery stays beside
        the trachea (a draw that fails is drawn again from ``SeedSequence([seed, index, attempt])``;
        a stratified subject's angle is first turned laterally, or its artery raised, just enough)."""
        if not 0 <= index < self.size:
            raise IndexError(f"population {self.name} has {self.size} subjects; no index {index}")
        for attempt in range(MAX_DRAWS):
            document = self._draw(index, attempt)
            if _trachea_gap(document) >= 0.0:
                return Subject.from_dict(document, source=f"subject {index} of population {self.name}")
        raise ValueError(
            f"population {self.name}: subject {index} runs its artery into the trachea in all {MAX_DRAWS} draws; "
            "narrow fields.artery_angle_rad, lateral_offset_m or cca_depth_m"
        )

    def _draw(self, index: int, attempt: int) -> dict:
        """One draw of subject ``index``'s document (attempt 0 from ``SeedSequence([seed, index])``)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, index] + ([attempt] if attempt else [])))
        sex = self.sexes[index] if self.sexes else ("female" if rng.uniform() < self.female_fraction else "male")
        quantiles: dict[str, float] = {}  # a stratified field's place in its range, 0–1

        def draw(name: str, bmi: float) -> float:
            dist = self.fields[name]
            if dist.dist != "stratified":
                return dist.draw(rng, sex, bmi)
            quantiles[name] = (self._strata(name)[index] + rng.uniform()) / self.size
            return math.nan  # placed below, once the fields it depends on are known

        bmi = draw("bmi", 25.0)
        if "bmi" in quantiles:
            bmi = self._place("bmi", quantiles["bmi"], (-math.inf, math.inf))
        values = {"bmi": round(bmi, 2)}
        for name in SAMPLED_FIELDS:
            if name != "bmi":
                values[name] = draw(name, bmi)
        for name in PLACEMENT_ORDER:
            if name in quantiles:
                values[name] = self._place(name, quantiles[name], _allowed(name, sex, values))
        lo, hi = neck_circumference_band_m(sex, bmi)
        values["neck_circumference_m"] = float(np.clip(values["neck_circumference_m"], lo + 1e-4, hi - 1e-4))
        length = values["neck_length_m"]
        values["bifurcation_height_m"] = min(values["bifurcation_height_m"], length - BRANCH_ROOM_M)
        document = {
            "id": self.subject_id(index),
            "sex": sex,
            **{k: round(v, 6) for k, v in values.items()},
            "head_motion": self.head_motion.model_dump(),
            "placement": self.placement.model_dump(),
        }
        if "artery_angle_rad" in quantiles:  # first turned laterally, then (if that cannot do) raised
            highest = min(_allowed("artery_angle_rad", sex, values)[1], self.fields["artery_angle_rad"].high)
            document["artery_angle_rad"] = _moved_beside_the_trachea(document, "artery_angle_rad", highest)
        if "cca_depth_m" in quantiles:
            shallowest = accepted_range("cca_depth_m")[0]
            document["cca_depth_m"] = _moved_beside_the_trachea(document, "cca_depth_m", shallowest)
        return document

    def _strata(self, name: str) -> np.ndarray:
        """Which of ``size`` equal strata of ``name``'s range each subject takes (a permutation)."""
        stream = np.random.default_rng(np.random.SeedSequence([self.seed, STRATA_STREAM, SAMPLED_FIELDS.index(name)]))
        return stream.permutation(self.size)

    def _place(self, name: str, quantile: float, allowed: tuple[float, float]) -> float:
        """A stratified field's value: ``quantile`` of its range as narrowed to ``allowed``."""
        dist = self.fields[name]
        lo, hi = max(dist.low, allowed[0]), min(dist.high, allowed[1])
        if lo > hi:  # the subject's other fields allow nothing of the range: its nearest allowed value
            return allowed[1] if allowed[1] < dist.low else allowed[0]
        return lo + quantile * (hi - lo)

    def subject_id(self, index: int) -> str:
        return self.ids[index] if self.ids else self.id_format.format(name=self.name, index=index + 1)

    def subjects(self) -> list[Subject]:
        return [self.sample(i) for i in range(self.size)]


STRATA_STREAM = 7919  # the strata's random stream, apart from the subjects' (SeedSequence([seed, index]))
# Stratified fields are placed in this order, each within what the ones before it allow.
PLACEMENT_ORDER = (
    *(name for name in SAMPLED_FIELDS if name not in ("cca_depth_m", "artery_angle_rad", "bifurcation_height_m")),
    "cca_depth_m",
    "bifurcation_height_m",
    "artery_angle_rad",
)
ALLOWANCE = 1e-6  # kept inside each bound a subject's other fields set


MAX_DRAWS = 50  # draws of one subject before a population is called unable to keep its arteries beside the trachea


def _trachea_gap(document: dict, **changes: float) -> float:
    """:func:`trachea_gap_m` (m) of the subject ``document`` describes, with ``changes``."""
    return trachea_gap_m(Subject.model_construct(**(document | changes)))


def _moved_beside_the_trachea(document: dict, field: str, limit: float) -> float:
    """The document's ``field`` moved toward ``limit`` (a value whose artery stays beside the
    trachea) just enough that it does, by bisection to 1e-6 rounded toward ``limit``; unmoved
    where it already does or ``limit`` does not."""
    value = document[field]
    if _trachea_gap(document, **{field: value}) >= 0.0 or _trachea_gap(document, **{field: limit}) < 0.0:
        return value
    clear, blocked = limit, value
    while abs(blocked - clear) > 1e-6:
        middle = 0.5 * (clear + blocked)
        clear, blocked = (middle, blocked) if _trachea_gap(document, **{field: middle}) >= 0.0 else (clear, middle)
    rounded = math.ceil(clear * 1e6) / 1e6 if limit > value else math.floor(clear * 1e6) / 1e6
    return min(rounded, limit) if limit > value else max(rounded, limit)


def _allowed(name: str, sex: str, values: dict[str, float]) -> tuple[float, float]:
    """The values of ``name`` that the subject's other fields (``values``) allow (docs/subject.md's
    rules between fields): its anatomy inside its neck."""
    if name == "neck_circumference_m":
        lo, hi = neck_circumference_band_m(sex, values["bmi"])
        return lo + 1e-4, hi - 1e-4
    if name == "cca_depth_m":
        radius = values["neck_circumference_m"] / (2 * math.pi)
        return -math.inf, MAX_ARTERY_DEPTH_FRACTION * radius - values["cca_diameter_m"] / 2 - ALLOWANCE
    if name == "bifurcation_height_m":
        return -math.inf, values["neck_length_m"] - BRANCH_ROOM_M
    if name == "artery_angle_rad":
        offset, height = values["lateral_offset_m"], values["bifurcation_height_m"]
        reach = (MAX_ARTERY_DRIFT_M - ALLOWANCE) / height
        return (
            math.asin(float(np.clip(-reach - offset / height, -1, 1))),
            math.asin(float(np.clip(reach - offset / height, -1, 1))),
        )
    return -math.inf, math.inf


def load_population(name_or_path: str | Path) -> Population:
    """A shipped population by name (``unseen``) or a population document file."""
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = POPULATIONS_DIR / f"{name_or_path}.json"
        if not path.is_file():
            names = ", ".join(sorted(p.stem for p in POPULATIONS_DIR.glob("*.json")))
            raise KeyError(f"unknown population {str(name_or_path)!r}; shipped: {names}")
    return Population.from_file(path)


def subject_set(name: str) -> list[Subject]:
    """A set of subjects by name: train, paper, validation, unseen, shifted, combined, stratified."""
    if name in NAMED_SETS:
        population, size = NAMED_SETS[name]
        named = load_population(population)
        return [load_subject(named.subject_id(i)) for i in range(size)]
    if name in POPULATION_SETS:
        return [s for population in POPULATION_SETS[name] for s in load_population(population).subjects()]
    raise KeyError(f"unknown subject set {name!r}; sets: {', '.join([*NAMED_SETS, *POPULATION_SETS])}")


def write_named_subjects() -> list[Path]:
    """(Re)write the named subjects' documents from their populations (train, paper)."""
    written = []
    for population in ("train", "paper"):
        for subject in load_population(population).subjects():
            path = SUBJECTS_DIR / f"{subject.id}.json"
            path.write_text(json.dumps(subject.model_dump(), indent=2) + "\n")
            written.append(path)
    return written


SCHEMAS = {"subject.schema.json": Subject, "population.schema.json": Population}
DOCS_DIR = Path(__file__).resolve().parents[2] / "docs"


def json_schemas() -> dict[str, str]:
    """The published JSON Schemas of the subject and population documents, by file name."""
    return {name: json.dumps(model.model_json_schema(), indent=2) + "\n" for name, model in SCHEMAS.items()}


if __name__ == "__main__":  # python -m ultradp.sim.population: regenerate what is derived
    for path in write_named_subjects():
        print(path)
    for name, text in json_schemas().items():
        (DOCS_DIR / name).write_text(text)
        print(DOCS_DIR / name)
