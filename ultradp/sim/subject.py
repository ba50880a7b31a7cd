"""The subject document (docs/subject.md): one validated model of the person being scanned.

A subject is a JSON document. It is validated strictly on load: unknown keys, wrong types,
out-of-range values and impossible combinations raise :class:`SubjectDocumentError`, whose
message names each offending field and its allowed range. Named subjects ship as JSON files
in ``ultradp/sim/subjects/``; ``load_subject("default")`` or ``load_subject(path)`` reads one.

Units are SI (m, rad, N/m); see ``docs/subject.md`` for each field and the consistency rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ultradp.documents import DocumentError, StrictModel, bounded
from ultradp.sim.anatomy import trachea_gap_m

SUBJECTS_DIR = Path(__file__).parent / "subjects"

# Half-extent of the region of the table where a neck can lie and the robot still reach it,
# relative to the nominal neck position (m). Placement offsets plus their jitter must fit.
TABLE_REACH_X_M = 0.06
TABLE_REACH_Y_M = 0.10
HEAD_TURN_LIMIT_RAD = 0.9


@dataclass(frozen=True)
class PlacementSample:
    """One trial's placement of the subject on the table (m, rad)."""

    x_m: float
    y_m: float
    yaw_rad: float
    head_turn_rad: float


class Placement(StrictModel):
    """Where the subject lies on the table, and how much that varies from trial to trial.

    Offsets are of the neck base from the table's nominal neck position: ``x_m`` across the
    table (world +x, away from the robot), ``y_m`` along it (world +y, toward the head end),
    ``yaw_rad`` about world +z, ``head_turn_rad`` the head's rotation about the neck axis away
    from the scanned side. Each trial draws offset ± jitter uniformly from its seed."""

    x_m: Annotated[float, bounded(-TABLE_REACH_X_M, TABLE_REACH_X_M, "m", "offset across the table")] = 0.0
    y_m: Annotated[float, bounded(-TABLE_REACH_Y_M, TABLE_REACH_Y_M, "m", "offset along the table")] = 0.0
    yaw_rad: Annotated[float, bounded(-0.35, 0.35, "rad", "yaw of the body on the table")] = 0.0
    head_turn_rad: Annotated[
        float, bounded(0.0, HEAD_TURN_LIMIT_RAD, "rad", "head turned away from the scanned side")
    ] = 0.35
    jitter_x_m: Annotated[float, bounded(0.0, TABLE_REACH_X_M, "m", "trial-to-trial spread of x_m")] = 0.02
    jitter_y_m: Annotated[float, bounded(0.0, TABLE_REACH_Y_M, "m", "trial-to-trial spread of y_m")] = 0.03
    jitter_yaw_rad: Annotated[float, bounded(0.0, 0.35, "rad", "trial-to-trial spread of yaw_rad")] = 0.12
    jitter_head_turn_rad: Annotated[float, bounded(0.0, 0.5, "rad", "trial-to-trial spread of head_turn_rad")] = 0.15

    @model_validator(mode="after")
    def _fits_the_table(self) -> Placement:
        for name, limit in (("x_m", TABLE_REACH_X_M), ("y_m", TABLE_REACH_Y_M), ("yaw_rad", 0.35)):
            value, jitter = getattr(self, name), getattr(self, f"jitter_{name}")
            if abs(value) + jitter > limit + 1e-12:
                raise ValueError(
                    f"placement.{name} = {value} with placement.jitter_{name} = {jitter} can place the subject "
                    f"outside the reachable table region; need |{name}| + jitter_{name} ≤ {limit}"
                )
        lo, hi = self.head_turn_rad - self.jitter_head_turn_rad, self.head_turn_rad + self.jitter_head_turn_rad
        if lo < -0.2 or hi > HEAD_TURN_LIMIT_RAD:
            raise ValueError(
                f"placement.head_turn_rad = {self.head_turn_rad} ± placement.jitter_head_turn_rad = "
                f"{self.jitter_head_turn_rad} leaves the allowed head turn −0.2 … {HEAD_TURN_LIMIT_RAD} rad"
            )
        return self

    def sample(self, seed: int | None) -> PlacementSample:
        """The placement of the trial with this seed; ``None`` gives the nominal placement."""
        if seed is None:
            return PlacementSample(self.x_m, self.y_m, self.yaw_rad, self.head_turn_rad)
        u = np.random.default_rng(np.random.SeedSequence([0x5CA7, seed])).uniform(-1.0, 1.0, size=4)
        return PlacementSample(
            x_m=float(self.x_m + u[0] * self.jitter_x_m),
            y_m=float(self.y_m + u[1] * self.jitter_y_m),
            yaw_rad=float(self.yaw_rad + u[2] * self.jitter_yaw_rad),
            head_turn_rad=float(self.head_turn_rad + u[3] * self.jitter_head_turn_rad),
        )


def neck_circumference_band_m(sex: str, bmi: float) -> tuple[float, float]:
    """The neck circumferences (m) possible for a sex and BMI.

    Neck circumference rises with BMI (r ≈ 0.7; Ben-Noun et al. 2001, whose cut-offs of 37 cm
    for men and 34 cm for women match BMI 25): centre 24.0 + 0.52·BMI cm for men and
    21.5 + 0.50·BMI cm for women, ± 6 cm, well beyond the population's spread."""
    centre_cm = 24.0 + 0.52 * bmi if sex == "male" else 21.5 + 0.50 * bmi
    return (centre_cm - 6.0) / 100.0, (centre_cm + 6.0) / 100.0


class HeadMotion(StrictModel):
    """Small head movements (a sinusoidal sway about the neck axis) and sudden turns."""

    amplitude_rad: Annotated[float, bounded(0.0, 0.15, "rad", "sway amplitude")] = 0.02
    rate_hz: Annotated[float, bounded(0.0, 0.5, "Hz", "sway rate")] = 0.1
    sudden_turns_per_min: Annotated[float, bounded(0.0, 3.0, "1/min", "rate of sudden turns")] = 0.0
    sudden_turn_rad: Annotated[float, bounded(0.0, 0.35, "rad", "size of a sudden turn")] = 0.15


# Where the artery may run: its centre's lateral drift from the nominal scan line over the
# scan (offset plus angle × bifurcation height) and its depth relative to the neck's radius.
MAX_ARTERY_DRIFT_M = 0.032
MAX_ARTERY_DEPTH_FRACTION = 0.6
BRANCH_ROOM_M = 0.012  # the ICA and ECA need this much neck above the bifurcation


class SubjectDocumentError(DocumentError):
    """A subject document failed validation."""


class Subject(StrictModel):
    """A synthetic person to be scanned (docs/subject.md). SI units."""

    document_error: ClassVar[type[DocumentError]] = SubjectDocumentError
    document_kind: ClassVar[str] = "subject document"

    id: Annotated[
        str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="unique name")
    ]
    sex: Literal["female", "male"]
    age_years: Annotated[float, bounded(18, 90, "years", "age")]
    bmi: Annotated[float, bounded(16, 40, "kg/m²", "body-mass index; drives fat thickness and tissue stiffness")]
    neck_length_m: Annotated[float, bounded(0.08, 0.16, "m", "clavicle to mandible angle along the neck")]
    neck_circumference_m: Annotated[float, bounded(0.28, 0.46, "m", "neck circumference")]
    tissue_stiffness_n_per_m: Annotated[
        float, bounded(500, 3000, "N/m", "skin–probe stiffness F/δ at small indentation")
    ]
    breathing_amplitude_m: Annotated[float, bounded(0.0, 0.004, "m", "anterior skin excursion of breathing")] = 0.002
    breathing_rate_hz: Annotated[float, bounded(0.15, 0.4, "Hz", "breathing rate")] = 0.25
    cca_diameter_m: Annotated[float, bounded(0.0045, 0.0085, "m", "CCA lumen diameter")] = 0.0061
    cca_depth_m: Annotated[float, bounded(0.010, 0.030, "m", "skin to CCA centre at the start")] = 0.017
    artery_angle_rad: Annotated[float, bounded(-0.35, 0.35, "rad", "CCA to neck axis, coronal plane")] = 0.08
    lateral_offset_m: Annotated[float, bounded(-0.015, 0.015, "m", "CCA offset from the nominal scan line")] = 0.003
    bifurcation_height_m: Annotated[float, bounded(0.04, 0.11, "m", "clavicle to bifurcation along the CCA")] = 0.075
    heart_rate_hz: Annotated[float, bounded(0.8, 1.8, "Hz", "CCA pulsation")] = 1.1
    ijv_diameter_m: Annotated[float, bounded(0.006, 0.018, "m", "internal jugular vein, uncompressed")] = 0.011
    head_motion: HeadMotion = HeadMotion()
    scanned_side: Literal["right", "left"] = "right"
    placement: Placement = Placement()

    @model_validator(mode="after")
    def _artery_inside_the_neck(self) -> Subject:
        if self.bifurcation_height_m > self.neck_length_m - BRANCH_ROOM_M:
            raise ValueError(
                f"bifurcation_height_m = {self.bifurcation_height_m} puts the bifurcation above the neck "
                f"(neck_length_m = {self.neck_length_m}); need bifurcation_height_m ≤ neck_length_m − {BRANCH_ROOM_M}"
            )
        drift = self.lateral_offset_m + math.sin(self.artery_angle_rad) * self.bifurcation_height_m
        if abs(drift) > MAX_ARTERY_DRIFT_M:
            raise ValueError(
                f"artery_angle_rad = {self.artery_angle_rad} with lateral_offset_m = {self.lateral_offset_m} and "
                f"bifurcation_height_m = {self.bifurcation_height_m} takes the artery {drift * 1000:.0f} mm off "
                f"the scan line, outside the neck; need |offset + sin(angle)·height| ≤ {MAX_ARTERY_DRIFT_M} m"
            )
        radius = self.neck_circumference_m / (2 * math.pi)
        if self.cca_depth_m + self.cca_diameter_m / 2 > MAX_ARTERY_DEPTH_FRACTION * radius:
            raise ValueError(
                f"cca_depth_m = {self.cca_depth_m} puts the artery too deep for a neck of circumference "
                f"{self.neck_circumference_m} m; need cca_depth_m + cca_diameter_m/2 ≤ {MAX_ARTERY_DEPTH_FRACTION} × "
                f"{radius:.4f} m"
            )
        return self

    @model_validator(mode="after")
    def _plausible_body(self) -> Subject:
        lo, hi = neck_circumference_band_m(self.sex, self.bmi)
        if not lo <= self.neck_circumference_m <= hi:
            raise ValueError(
                f"neck_circumference_m = {self.neck_circumference_m} is impossible for a {self.sex} subject with "
                f"bmi = {self.bmi}; allowed {lo:.3f} ≤ neck_circumference_m ≤ {hi:.3f} m"
            )
        return self

    @model_validator(mode="after")
    def _artery_beside_the_trachea(self) -> Subject:
        gap = trachea_gap_m(self)
        if gap < 0.0:
            raise ValueError(
                f"artery_angle_rad = {self.artery_angle_rad} with lateral_offset_m = {self.lateral_offset_m}, "
                f"cca_depth_m = {self.cca_depth_m} and bifurcation_height_m = {self.bifurcation_height_m} takes "
                f"an artery (the CCA or a branch) {-gap * 1000:.1f} mm into the trachea of a neck of "
                f"circumference {self.neck_circumference_m} m; the arteries must stay beside the trachea over their "
                "whole course (a less medial angle or offset, a shallower artery or a lower bifurcation)"
            )
        return self


def accepted_range(field: str) -> tuple[float, float]:
    """The [low, high] a subject document accepts for the numeric ``field`` (SI units)."""
    metadata = Subject.model_fields[field].metadata
    return next(m.ge for m in metadata if hasattr(m, "ge")), next(m.le for m in metadata if hasattr(m, "le"))


def band_edges(field: str, bands: int = 4) -> np.ndarray:
    """The edges of ``field``'s bands: its accepted range cut into ``bands`` equal parts (the
    sensitivity maps' and the landmark network's per-band figures; artery depth: 5 mm, BMI: 6)."""
    low, high = accepted_range(field)
    return np.linspace(low, high, bands + 1)


def band_of(value: float, edges: np.ndarray) -> int:
    """The band holding ``value`` (the top edge belongs to the last band)."""
    return int(np.clip(np.searchsorted(edges, value, side="right") - 1, 0, len(edges) - 2))


def subject_names() -> list[str]:
    """Names of the subjects shipped with the package."""
    return sorted(path.stem for path in SUBJECTS_DIR.glob("*.json"))


def load_subject(name_or_path: str | Path) -> Subject:
    """A named subject (``"default"``) or a subject document file."""
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = SUBJECTS_DIR / f"{name_or_path}.json"
        if not path.is_file():
            raise KeyError(f"unknown subject {str(name_or_path)!r}; named subjects: {', '.join(subject_names())}")
    return Subject.from_file(path)
