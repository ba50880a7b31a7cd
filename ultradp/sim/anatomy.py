"""The neck's internal anatomy in 3-D, built from the subject document on the neck surface.

All geometry is in the subject frame (``ultradp.sim.body``): +x cranial, +y the subject's
right, +z anterior. Facts from docs/ultrasound.md:

- **CCA**: a straight tube starting under the nominal scan line at the clavicle
  (``cca_depth_m`` below the skin along the inward normal, ``lateral_offset_m`` along the
  skin's lateral tangent), running cranially at ``artery_angle_rad`` in the coronal plane,
  lumen ``cca_diameter_m`` (6.10 ± 0.80 mm women, 6.52 ± 0.98 mm men; Krejza 2006), pulsating
  ≈7 % in diameter at ``heart_rate_hz``; it widens into the carotid bulb (≈7.6 mm; Baz 2021)
  over the last centimetre below the bifurcation, ``bifurcation_height_m`` along it.
- **ICA** (4.66 / 5.11 mm) posterolateral and **ECA** (≈0.85 × ICA) anteromedial, diverging by
  ±22° from the bulb so that their lumens part exactly at the bifurcation height.
- **IJV**: lateral and superficial to the CCA, elliptical, flattening under the local probe
  pressure p as exp(−p / 30 mmHg) (3 N over the face is ≈60 mmHg).
- **Layers**: skin (1.5 mm), subcutaneous fat (thicker with BMI), the sternocleidomastoid band
  over the vessels; the thyroid lobe medial to the CCA, the trachea (air) at the midline, the
  vertebral body deep (bone).
- **Motion**: breathing moves the whole body (``Scene``); head motion twists the neck's
  interior about its axis in proportion to the height (sway plus sudden turns drawn from the
  trial's seed); tissue under the probe compresses with indentation (the ultrasound kernel
  displaces points toward the skin by δ·exp(−depth / 15 mm)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ultradp.robot_description import TOOL
from ultradp.sim.body import FLATTEN_ANGLE_RAD, BodyGeometry, NeckSurface

SKIN_M = 0.0015
WALL_M = 0.0008  # arterial wall (intima-media) thickness
BULB_LENGTH_M = 0.010
BULB_WIDENING = 0.22  # bulb diameter / CCA diameter − 1 (7.6 / 6.3 mm)
BRANCH_ANGLE_RAD = math.radians(22.0)
PULSATION = 0.07  # peak-to-peak diameter change
IJV_COLLAPSE_PA = 30.0 * 133.322  # flattening pressure scale (30 mmHg)
COMPRESSION_DEPTH_M = 0.015


def fat_thickness_m(bmi: float) -> float:
    """Subcutaneous fat over the anterolateral neck: 2 mm at BMI 18, +0.6 mm per BMI unit."""
    return float(np.clip(0.002 + 0.0006 * (bmi - 18.0), 0.002, 0.016))


@dataclass(frozen=True)
class Anatomy:
    """Static anatomy (subject frame, m). ``packed`` feeds the ultrasound kernel."""

    cca_start: np.ndarray  # centre at x = 0
    cca_dir: np.ndarray
    lateral: np.ndarray  # unit, across the neck away from the midline, ⟂ cca_dir
    superficial: np.ndarray  # unit, toward the skin, ⟂ cca_dir
    cca_radius_m: float
    bifurcation_s_m: float  # along the CCA from its start
    ica_start: np.ndarray
    ica_dir: np.ndarray
    ica_radius_m: float
    eca_start: np.ndarray
    eca_dir: np.ndarray
    eca_radius_m: float
    ijv_offset: np.ndarray  # from the CCA axis, in (lateral, superficial) components (m)
    ijv_radius_m: float
    thyroid_centre: np.ndarray
    thyroid_semi_axes: np.ndarray  # along cca_dir, lateral, superficial
    trachea_centre_yz: np.ndarray
    trachea_radius_m: float
    vertebra_centre_yz: np.ndarray
    vertebra_radius_m: float
    fat_m: float
    scm_theta_range: tuple[float, float]  # angular extent of the sternocleidomastoid band (rad)
    scm_thickness_m: float

    @classmethod
    def from_subject(cls, subject, body: BodyGeometry) -> Anatomy:
        side = 1.0 if subject.scanned_side == "right" else -1.0
        neck = NeckSurface(body, np.eye(4))
        theta = side * FLATTEN_ANGLE_RAD
        skin, normal = neck.surface_point(0.0, theta)
        inward = -normal
        tangent = np.cross(normal, np.array([1.0, 0.0, 0.0]))  # around the neck, in the skin's plane
        if tangent[1] * side < 0:  # make it point away from the midline, toward the scanned side
            tangent = -tangent
        r_cca = subject.cca_diameter_m / 2
        start = skin + inward * subject.cca_depth_m + tangent * subject.lateral_offset_m
        # The coronal angle turns the artery across the neck: along the skin's lateral tangent,
        # so that it drifts across the image while keeping its depth.
        direction = (
            math.cos(subject.artery_angle_rad) * np.array([1.0, 0.0, 0.0])
            + math.sin(subject.artery_angle_rad) * tangent
        )
        lateral = tangent - direction * (tangent @ direction)
        lateral /= np.linalg.norm(lateral)
        superficial = np.cross(lateral, direction) * (1.0 if np.cross(lateral, direction) @ normal > 0 else -1.0)
        male = subject.sex == "male"
        r_ica = (0.00511 if male else 0.00466) / 2 * subject.cca_diameter_m / (0.00652 if male else 0.00610)
        r_eca = 0.85 * r_ica
        s_b = subject.bifurcation_height_m
        branch_start_s = s_b - (r_ica + r_eca) / (2 * math.tan(BRANCH_ANGLE_RAD))
        fork = start + direction * branch_start_s
        posterolateral = (lateral - superficial) / math.sqrt(2)
        anteromedial = (superficial - lateral) / math.sqrt(2)
        cos_b, sin_b = math.cos(BRANCH_ANGLE_RAD), math.sin(BRANCH_ANGLE_RAD)
        r_ijv = subject.ijv_diameter_m / 2
        fat = fat_thickness_m(subject.bmi)
        r_ap = body.neck_semi_ap_m
        return cls(
            cca_start=start,
            cca_dir=direction,
            lateral=lateral,
            superficial=superficial,
            cca_radius_m=r_cca,
            bifurcation_s_m=s_b,
            ica_start=fork,
            ica_dir=cos_b * direction + sin_b * posterolateral,
            ica_radius_m=r_ica,
            eca_start=fork,
            eca_dir=cos_b * direction + sin_b * anteromedial,
            eca_radius_m=r_eca,
            ijv_offset=np.array([r_cca + 1.2 * r_ijv + 0.002, 0.004]),
            ijv_radius_m=r_ijv,
            thyroid_centre=start - lateral * (r_cca + 0.011) + superficial * 0.003 + direction * 0.03,
            thyroid_semi_axes=np.array([0.022, 0.008, 0.007]),
            trachea_centre_yz=np.array([0.0, r_ap - fat - 0.012]),
            trachea_radius_m=0.009,
            vertebra_centre_yz=np.array([0.0, -0.004]),
            vertebra_radius_m=0.014,
            fat_m=fat,
            scm_theta_range=(theta - 0.45, theta + 0.35) if side > 0 else (theta - 0.35, theta + 0.45),
            scm_thickness_m=0.006,
        )

    def lumen_radius_m(self, s_m: np.ndarray) -> np.ndarray:
        """The CCA's diastolic lumen radius (m) at ``s_m`` along it: widening into the bulb over
        the last ``BULB_LENGTH_M`` below the bifurcation (the ultrasound kernel's profile)."""
        s_m = np.asarray(s_m, dtype=float)
        into_bulb = np.clip((s_m - (self.bifurcation_s_m - BULB_LENGTH_M)) / BULB_LENGTH_M, 0.0, 1.0)
        return self.cca_radius_m * (1.0 + BULB_WIDENING * 0.5 * (1.0 - np.cos(np.pi * into_bulb)))

    def trachea_gap_m(self, neck_length_m: float) -> float:
        """The least distance (m) from the arteries' lumens (diastolic) to the trachea's
        cartilage: the CCA from the clavicle to the bifurcation, its bulb included, then the ICA
        and ECA from the fork to the top of the neck (``neck_length_m``); negative where an
        artery would run through the trachea (docs/subject.md)."""

        def gap(start: np.ndarray, direction: np.ndarray, along: np.ndarray, radius) -> float:
            centres = start[None, :] + along[:, None] * direction[None, :]
            apart = np.hypot(centres[:, 1] - self.trachea_centre_yz[0], centres[:, 2] - self.trachea_centre_yz[1])
            return float(np.min(apart - self.trachea_radius_m - radius))

        s = np.linspace(0.0, self.bifurcation_s_m, 201)
        gaps = [gap(self.cca_start, self.cca_dir, s, self.lumen_radius_m(s))]
        for start, direction, radius in (
            (self.ica_start, self.ica_dir, self.ica_radius_m),
            (self.eca_start, self.eca_dir, self.eca_radius_m),
        ):
            length = max((neck_length_m - start[0]) / max(direction[0], 1e-6), 0.0)
            gaps.append(gap(start, direction, np.linspace(0.0, length, 101), radius))
        return min(gaps)

    def packed(self) -> np.ndarray:
        """The static geometry as one float64 vector (layout in ``ultrasound._unpack``)."""
        return np.concatenate(
            [
                self.cca_start,
                self.cca_dir,
                self.lateral,
                self.superficial,
                [self.cca_radius_m, self.bifurcation_s_m],
                self.ica_start,
                self.ica_dir,
                [self.ica_radius_m],
                self.eca_start,
                self.eca_dir,
                [self.eca_radius_m],
                self.ijv_offset,
                [self.ijv_radius_m],
                self.thyroid_centre,
                self.thyroid_semi_axes,
                self.trachea_centre_yz,
                [self.trachea_radius_m],
                self.vertebra_centre_yz,
                [self.vertebra_radius_m],
                [
                    self.fat_m,
                    self.scm_theta_range[0],
                    self.scm_theta_range[1],
                    self.scm_thickness_m,
                    SKIN_M,
                    WALL_M,
                    BULB_LENGTH_M,
                    BULB_WIDENING,
                    COMPRESSION_DEPTH_M,
                ],
            ]
        )


class AnatomyMotion:
    """The time-varying part: pulsation, head motion (a twist of the neck's interior) and the
    IJV's flattening under pressure. Deterministic for a trial's seed."""

    def __init__(self, subject, seed: int | None, duration_s: float = 300.0):
        rng = np.random.default_rng(np.random.SeedSequence([0xA7A7] + ([] if seed is None else [seed])))
        self.subject = subject
        self._cardiac_phase = float(rng.uniform(0, 2 * math.pi))
        self._sway_phase = float(rng.uniform(0, 2 * math.pi))
        hm = subject.head_motion
        rate = hm.sudden_turns_per_min / 60.0
        times = np.cumsum(rng.exponential(1.0 / rate, size=64)) if rate > 0 else np.array([])
        self._turns = [(float(t), float(rng.choice([-1.0, 1.0]) * hm.sudden_turn_rad)) for t in times if t < duration_s]

    def cca_scale(self, t: float) -> float:
        """Lumen radius / its diastolic value at time t (s): 1 … 1 + 7 %."""
        phase = 2 * math.pi * self.subject.heart_rate_hz * t + self._cardiac_phase
        return 1.0 + PULSATION * 0.5 * (1.0 + math.sin(phase))

    def add_turn(self, at_s: float, size_rad: float) -> None:
        """A sudden head turn of ``size_rad`` from ``at_s`` (fault injection), shaped like the
        subject's own (:meth:`head_angle`)."""
        self._turns = sorted([*self._turns, (float(at_s), float(size_rad))])

    def head_angle(self, t: float) -> float:
        """Head rotation about the neck axis (rad): sway plus sudden turns (each ramps over
        0.3 s, is held 2 s and returns over 1 s)."""
        hm = self.subject.head_motion
        angle = hm.amplitude_rad * math.sin(2 * math.pi * hm.rate_hz * t + self._sway_phase)
        for start, size in self._turns:
            if start > t:
                break
            dt = t - start
            if dt < 0.3:
                angle += size * dt / 0.3
            elif dt < 2.3:
                angle += size
            elif dt < 3.3:
                angle += size * (3.3 - dt)
        return angle

    @staticmethod
    def ijv_scale(pressure_pa: float) -> float:
        """IJV thickness along the beam / its uncompressed value under a probe pressure (Pa)."""
        return max(math.exp(-max(pressure_pa, 0.0) / IJV_COLLAPSE_PA), 0.05)


def trachea_gap_m(subject) -> float:
    """:meth:`Anatomy.trachea_gap_m` of the anatomy a subject document builds (m). The document
    (``ultradp.sim.subject.Subject``) validates with this, so this module does not import it."""
    anatomy = Anatomy.from_subject(subject, BodyGeometry.from_subject(subject))
    return anatomy.trachea_gap_m(subject.neck_length_m)


def face_pressure_pa(indentation_m: np.ndarray, stiffness_n_per_m: float) -> np.ndarray:
    """Per array element, the pressure (Pa) of the elastic bed: k·δ over the face's area."""
    return stiffness_n_per_m * np.maximum(indentation_m, 0.0) / (TOOL.face_length_m * TOOL.face_width_m)
