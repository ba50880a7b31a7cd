"""The probe–skin contact: an explicit elastic bed over the probe face (brief §3).

The face (38 mm along the array × 10 mm in elevation) is divided into ``n_array`` ×
``n_elevation`` elements. Each element's indentation δ is its penetration into the neck
surface along the local skin normal. Each carries a unilateral spring–damper

    f_n = max(0, k_e·(δ + max(0, δ − δ₀)² / (2ℓ)) + c_e·δ̇),

linear up to δ₀ ≈ 5 mm and stiffening beyond it (incremental stiffness k_e·(1 + (δ − δ₀)/ℓ)),
plus gel friction across the face, f_t = −μ·f_n·v_t / √(|v_t|² + v_s²). The element
stiffness is k_e = k / (n_array·n_elevation), so that a flat face fully engaged gives
F/δ = ``tissue_stiffness_n_per_m`` of the subject document.

The resulting wrench acts on the probe, and its opposite on the subject; the per-element
contact (which array elements touch the skin) is what the ultrasound image reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ultradp.robot_description import TOOL
from ultradp.sim.body import NeckSurface


@dataclass(frozen=True)
class TissueParams:
    """Parameters of the elastic bed. SI units."""

    n_array: int = 64  # elements along the array (+y)
    n_elevation: int = 3  # rows across the face (+x)
    stiffening_onset_m: float = 0.005  # δ₀
    stiffening_length_m: float = 0.0025  # ℓ: incremental stiffness doubles 2.5 mm past δ₀
    damping_n_s_per_m: float = 15.0  # whole-face normal damping c (c_e = c / elements)
    gel_friction: float = 0.08  # μ: gel-lubricated skin
    slip_speed_m_s: float = 0.002  # v_s


@dataclass
class ContactState:
    """The contact at one instant.

    ``wrench_probe`` is the wrench the probe exerts on the subject, in the probe frame, at the
    face centre (N, N·m; pressing gives F_z > 0). ``force_on_probe_world`` and
    ``torque_on_probe_world`` (about the face centre) are what the subject exerts on the
    probe, in world. ``element_coupling`` is, per array element, the fraction of its
    elevation rows touching the skin; an element is in contact when at least half are.
    """

    wrench_probe: np.ndarray
    force_on_probe_world: np.ndarray
    torque_on_probe_world: np.ndarray
    element_indentation_m: np.ndarray  # per array element: max over its rows (m)
    element_coupling: np.ndarray
    element_contact: np.ndarray = field(init=False)
    contact_fraction: float = field(init=False)

    def __post_init__(self) -> None:
        self.element_contact = self.element_coupling >= 0.5
        self.contact_fraction = float(self.element_contact.mean())

    @classmethod
    def none(cls, n_array: int) -> ContactState:
        zeros3 = np.zeros(3)
        return cls(np.zeros(6), zeros3, zeros3.copy(), np.zeros(n_array), np.zeros(n_array))


class TissueModel:
    """Computes the contact between the probe face and the neck surface."""

    def __init__(self, surface: NeckSurface, stiffness_n_per_m: float, params: TissueParams = TissueParams()):
        self.surface = surface
        self.params = params
        n = params.n_array * params.n_elevation
        self.k_element = stiffness_n_per_m / n
        self.c_element = params.damping_n_s_per_m / n
        ys = (np.arange(params.n_array) + 0.5) / params.n_array * TOOL.face_length_m - TOOL.face_length_m / 2
        xs = (np.arange(params.n_elevation) + 0.5) / params.n_elevation * TOOL.face_width_m - TOOL.face_width_m / 2
        gx, gy = np.meshgrid(xs, ys)  # rows: array elements, columns: elevation rows
        self.elements_local = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)

    def element_force(self, indentation_m: np.ndarray) -> np.ndarray:
        """Static spring force (N) of one element at indentation δ (m); zero for δ ≤ 0."""
        p = self.params
        d = np.maximum(indentation_m, 0.0)
        extra = np.maximum(d - p.stiffening_onset_m, 0.0)
        return self.k_element * (d + extra * extra / (2 * p.stiffening_length_m))

    def evaluate(
        self,
        face_pos: np.ndarray,
        face_R: np.ndarray,
        lin_vel: np.ndarray,
        ang_vel: np.ndarray,
        skin_vel: np.ndarray | None = None,
    ) -> ContactState:
        """Contact for the probe face at ``face_pos`` (world, m) with rotation ``face_R``
        moving at ``lin_vel`` (m/s) and ``ang_vel`` (rad/s), both world; ``skin_vel`` is the
        skin's own velocity (world, m/s), zero by default."""
        p = self.params
        offsets = self.elements_local @ face_R.T
        points = face_pos + offsets
        distance, normal = self.surface.signed_distance(points)
        indentation = -distance
        touching = indentation > 0.0
        if not touching.any():
            return ContactState.none(p.n_array)
        velocity = lin_vel + _cross_rows(np.broadcast_to(ang_vel, offsets.shape), offsets)
        if skin_vel is not None:
            velocity = velocity - skin_vel
        normal_speed = -(velocity * normal).sum(axis=1)  # δ̇
        f_n = np.maximum(self.element_force(indentation) + self.c_element * normal_speed, 0.0) * touching
        tangential = velocity + normal_speed[:, None] * normal
        slip = np.sqrt((tangential * tangential).sum(axis=1) + p.slip_speed_m_s**2)
        forces = f_n[:, None] * normal - (p.gel_friction * f_n / slip)[:, None] * tangential
        force = forces.sum(axis=0)
        torque = _cross_rows(offsets, forces).sum(axis=0)
        wrench_probe = -np.concatenate([force @ face_R, torque @ face_R])
        rows = (p.n_array, p.n_elevation)
        return ContactState(
            wrench_probe=wrench_probe,
            force_on_probe_world=force,
            torque_on_probe_world=torque,
            element_indentation_m=np.maximum(indentation, 0.0).reshape(rows).max(axis=1),
            element_coupling=touching.reshape(rows).mean(axis=1),
        )


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of two N×3 arrays (``np.cross`` is slow for small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out
