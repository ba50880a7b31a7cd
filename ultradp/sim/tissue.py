"""The probe–skin contact: an explicit elastic bed over the probe face (docs/simulation.md).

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

from dataclasses import dataclass
from typing import Annotated

import numba
import numpy as np

from ultradp.documents import StrictModel, bounded
from ultradp.robot_description import TOOL
from ultradp.sim.body import NeckSurface, neck_point_distance


class TissueParams(StrictModel):
    """Parameters of the elastic bed. SI units."""

    n_array: Annotated[int, bounded(8, 256, "elements", "elements along the array (+y)")] = 64
    n_elevation: Annotated[int, bounded(1, 9, "rows", "rows across the face (+x)")] = 3
    stiffening_onset_m: Annotated[float, bounded(0.001, 0.02, "m", "δ₀: indentation where stiffening starts")] = 0.005
    stiffening_length_m: Annotated[float, bounded(0.0005, 0.02, "m", "ℓ: stiffness doubles ℓ past δ₀")] = 0.0025
    damping_n_s_per_m: Annotated[float, bounded(0.0, 200.0, "N·s/m", "whole-face normal damping")] = 15.0
    gel_friction: Annotated[float, bounded(0.0, 1.0, "", "μ of gel-lubricated skin")] = 0.08
    slip_speed_m_s: Annotated[float, bounded(1e-4, 0.05, "m/s", "friction regularisation speed")] = 0.002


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

    @property
    def element_contact(self) -> np.ndarray:
        return self.element_coupling >= 0.5

    @property
    def contact_fraction(self) -> float:
        return float(self.element_contact.mean())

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
        self.no_contact = ContactState.none(params.n_array)  # shared: contact states are read-only
        self.kernel_params = np.array(
            [
                params.n_elevation,
                self.k_element,
                self.c_element,
                params.stiffening_onset_m,
                params.stiffening_length_m,
                params.gel_friction,
                params.slip_speed_m_s,
            ]
        )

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
        surface = self.surface
        out = np.empty(self.result_size)
        touching = _elastic_bed(
            face_pos,
            face_R,
            lin_vel,
            ang_vel,
            _ZERO3 if skin_vel is None else skin_vel,
            surface.world_from_subject,
            *surface.kernel_args,
            self.elements_local,
            self.kernel_params,
            out,
        )
        return self.state(out) if touching else self.no_contact

    @property
    def result_size(self) -> int:
        """The length of the compiled kernel's result (:func:`_elastic_bed`)."""
        return 12 + 2 * self.params.n_array

    def state(self, result: np.ndarray) -> ContactState:
        """The contact state held in a kernel's ``result`` (views of it)."""
        n = self.params.n_array
        return ContactState(
            wrench_probe=result[6:12],
            force_on_probe_world=result[:3],
            torque_on_probe_world=result[3:6],
            element_indentation_m=result[12 : 12 + n],
            element_coupling=result[12 + n :],
        )


_ZERO3 = np.zeros(3)


@numba.njit(cache=True)
def _elastic_bed(  # pragma: no cover - compiled
    face_pos,
    face_R,
    lin_vel,
    ang_vel,
    skin_vel,
    world_from_subject,
    r_table,
    dr_table,
    step,
    length,
    elements,
    params,
    out,
):
    """The elastic bed's sums into ``out``: force and torque (about the face centre) of the
    subject on the probe (world), then the probe's wrench on the subject in the probe frame;
    per array element the max indentation and the fraction of its rows touching. Returns
    whether any element touches. ``params``: :attr:`TissueModel.kernel_params`; ``out``: 12 sums,
    then the indentation and the coupling of each array element (:meth:`TissueModel.state`),
    written whole (the per-element rows zeroed, then accumulated)."""
    n_elevation = int(params[0])
    k_e, c_e, onset, stiffening_length, mu, slip_speed = params[1:7]
    n_array = (out.shape[0] - 12) // 2
    indentation = out[12 : 12 + n_array]
    coupling = out[12 + n_array :]
    indentation[:] = 0.0
    coupling[:] = 0.0
    n = elements.shape[0]
    Rs = world_from_subject[:3, :3]
    ps = world_from_subject[:3, 3]
    # Three passes over the elements, each loop doing what the one loop did for an element, in
    # the same order, so the sums are bit for bit those of one loop: the points and their
    # distances to the skin (a call per element); the springs, for every element, in a loop
    # without calls or branches that LLVM vectorises; the sums over the elements that touch.
    work = np.empty((10, n))  # offset (3), gap, normal in the subject frame (3), force (3)
    ox, oy, oz, gap, sx, sy, sz, fx, fy, fz = work
    for i in range(n):
        ex, ey = elements[i, 0], elements[i, 1]  # the face is flat: element z = 0
        ox[i] = face_R[0, 0] * ex + face_R[0, 1] * ey
        oy[i] = face_R[1, 0] * ex + face_R[1, 1] * ey
        oz[i] = face_R[2, 0] * ex + face_R[2, 1] * ey
        wx, wy, wz = face_pos[0] + ox[i] - ps[0], face_pos[1] + oy[i] - ps[1], face_pos[2] + oz[i] - ps[2]
        qx = Rs[0, 0] * wx + Rs[1, 0] * wy + Rs[2, 0] * wz  # into the subject frame
        qy = Rs[0, 1] * wx + Rs[1, 1] * wy + Rs[2, 1] * wz
        qz = Rs[0, 2] * wx + Rs[1, 2] * wy + Rs[2, 2] * wz
        distance, sx[i], sy[i], sz[i] = neck_point_distance(qx, qy, qz, r_table, dr_table, step, length)
        gap[i] = -distance  # the indentation where positive
    for i in range(n):
        d = gap[i]
        vx = lin_vel[0] + ang_vel[1] * oz[i] - ang_vel[2] * oy[i] - skin_vel[0]
        vy = lin_vel[1] + ang_vel[2] * ox[i] - ang_vel[0] * oz[i] - skin_vel[1]
        vz = lin_vel[2] + ang_vel[0] * oy[i] - ang_vel[1] * ox[i] - skin_vel[2]
        nx = Rs[0, 0] * sx[i] + Rs[0, 1] * sy[i] + Rs[0, 2] * sz[i]  # the normal back into world
        ny = Rs[1, 0] * sx[i] + Rs[1, 1] * sy[i] + Rs[1, 2] * sz[i]
        nz = Rs[2, 0] * sx[i] + Rs[2, 1] * sy[i] + Rs[2, 2] * sz[i]
        rate = -(vx * nx + vy * ny + vz * nz)  # δ̇
        extra = max(d - onset, 0.0)
        f_n = max(k_e * (d + extra * extra / (2.0 * stiffening_length)) + c_e * rate, 0.0)
        tx, ty, tz = vx + rate * nx, vy + rate * ny, vz + rate * nz
        drag = mu * f_n / np.sqrt(tx * tx + ty * ty + tz * tz + slip_speed * slip_speed)
        fx[i], fy[i], fz[i] = f_n * nx - drag * tx, f_n * ny - drag * ty, f_n * nz - drag * tz
    any_touch = False
    force_x = force_y = force_z = torque_x = torque_y = torque_z = 0.0
    for i in range(n):
        d = gap[i]
        if d <= 0.0:
            continue
        any_touch = True
        j = i // n_elevation
        coupling[j] += 1.0 / n_elevation
        indentation[j] = max(indentation[j], d)
        force_x += fx[i]
        force_y += fy[i]
        force_z += fz[i]
        torque_x += oy[i] * fz[i] - oz[i] * fy[i]
        torque_y += oz[i] * fx[i] - ox[i] * fz[i]
        torque_z += ox[i] * fy[i] - oy[i] * fx[i]
    out[0], out[1], out[2], out[3], out[4], out[5] = force_x, force_y, force_z, torque_x, torque_y, torque_z
    for axis in range(3):  # −Rᵀ·(force, torque): the probe's wrench on the subject, probe frame
        out[6 + axis] = -(face_R[0, axis] * out[0] + face_R[1, axis] * out[1] + face_R[2, axis] * out[2])
        out[9 + axis] = -(face_R[0, axis] * out[3] + face_R[1, axis] * out[4] + face_R[2, axis] * out[5])
    return any_touch
