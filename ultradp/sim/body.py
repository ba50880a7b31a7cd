"""The subject's body on the table: torso, neck and head, sized from the subject document.

Subject frame ``subject``: origin on the neck axis at the level of the clavicles; +x cranial
along the neck axis, +y toward the subject's right, +z anterior (up when supine). The neck
occupies 0 ≤ x ≤ ``neck_length_m``.

The neck's cross-section is an ellipse whose two anterolateral regions (where the carotid is
scanned) are flattened by the arcs of larger circles: the anterolateral surface is flatter
than a cylinder (radius of curvature ≈ 3× the neck's), so that at 2–3 N a 38 mm probe rests
on it fully while a light touch or a tilt loses the edges (docs/simulation.md). The cross-section is
stored as a polar radius table r(θ), θ = atan2(y, z) (0 anterior, +π/2 the subject's right),
scaled so that its perimeter equals the documented circumference, and tapers slightly
toward the head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ultradp.geometry import rot_x, rot_y, transform

N_THETA = 2048
FLATTEN_ANGLE_RAD = 0.9  # centre of each flattened anterolateral region, from anterior
FLATTEN_DEPTH = 0.82  # the flattening arc passes at this fraction of the ellipse radius
FLATTEN_RADIUS = 3.5  # radius of the flattening arc, in mean neck radii
SMOOTH_M = 0.002  # blending length between ellipse and flattening arcs
NECK_TAPER = 0.06  # base 3 % wider, top 3 % narrower than the mean section


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid in the subject frame: centre (m), semi-axes along subject x, y, z (m)."""

    centre: tuple[float, float, float]
    semi_axes: tuple[float, float, float]


@dataclass(frozen=True)
class BodyGeometry:
    """Dimensions of the body parts (m), all in the subject frame."""

    neck_length_m: float
    neck_circumference_m: float
    neck_semi_lateral_m: float  # ellipse semi-axes before flattening and scaling
    neck_semi_ap_m: float
    axis_height_m: float  # neck axis above the table top
    torso: Ellipsoid
    head: Ellipsoid

    @classmethod
    def from_subject(cls, subject) -> BodyGeometry:
        """Sized from a subject document (``ultradp.sim.subject.Subject``, which validates with
        this geometry and so is not imported here)."""
        male = subject.sex == "male"
        r_mean = subject.neck_circumference_m / (2 * np.pi)
        fat = subject.bmi - 22.0
        torso_ap = 0.095 + 0.003 * fat + (0.01 if male else 0.0)
        torso_lat = 0.16 + 0.0025 * fat + (0.025 if male else 0.0)
        head_scale = 1.05 if male else 1.0
        head_ap = 0.09 * head_scale
        head = Ellipsoid(
            centre=(subject.neck_length_m + 0.075 * head_scale, 0.0, -torso_ap + head_ap + 0.02),
            semi_axes=(0.095 * head_scale, 0.075 * head_scale, head_ap),
        )
        torso = Ellipsoid(centre=(-0.27, 0.0, 0.0), semi_axes=(0.30, torso_lat, torso_ap))
        return cls(
            neck_length_m=subject.neck_length_m,
            neck_circumference_m=subject.neck_circumference_m,
            neck_semi_lateral_m=1.04 * r_mean,
            neck_semi_ap_m=0.96 * r_mean,
            axis_height_m=torso_ap,
            torso=torso,
            head=head,
        )


def _cross_section(geometry: BodyGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """θ grid, r(θ) and dr/dθ of the neck's mean cross-section (m)."""
    theta = np.linspace(-np.pi, np.pi, N_THETA, endpoint=False)
    a, b = geometry.neck_semi_lateral_m, geometry.neck_semi_ap_m
    ellipse = lambda t: 1.0 / np.sqrt((np.sin(t) / a) ** 2 + (np.cos(t) / b) ** 2)  # noqa: E731
    radii = [ellipse(theta)]
    big = FLATTEN_RADIUS * np.sqrt(a * b)
    for centre_angle in (FLATTEN_ANGLE_RAD, -FLATTEN_ANGLE_RAD):
        h = FLATTEN_DEPTH * ellipse(centre_angle)
        offset = big - h  # the arc's centre lies this far from the axis, opposite its region
        u_dot_c = -offset * np.cos(theta - centre_angle)
        radii.append(u_dot_c + np.sqrt(u_dot_c**2 - offset**2 + big**2))
    stacked = np.stack(radii)
    lowest = stacked.min(axis=0)
    r = lowest - SMOOTH_M * np.log(np.exp(-(stacked - lowest) / SMOOTH_M).sum(axis=0))
    step = theta[1] - theta[0]
    dr = (np.roll(r, -1) - np.roll(r, 1)) / (2 * step)
    perimeter = np.sum(np.sqrt(r**2 + dr**2)) * step
    scale = geometry.neck_circumference_m / perimeter
    return theta, r * scale, dr * scale


@numba.njit(cache=True)
def neck_point_distance(x, y, z, r_table, dr_table, step, length):  # pragma: no cover - compiled
    """First-order signed distance (m) of one subject-frame point to the neck surface
    ρ = r(θ)·s(x), and the outward unit normal there: with F = ρ − r(θ)s(x),
    d = F/|∇F| and n = ∇F/|∇F|, ∇F = (−r s'(x), e_ρ − (s r'/ρ) e_θ)."""
    rho = max(math.sqrt(y * y + z * z), 1e-9)
    f = (math.atan2(y, z) + math.pi) / step
    f0 = math.floor(f)
    w = f - f0
    n_theta = r_table.shape[0]
    i0 = int(f0)  # 0 ≤ f ≤ n_theta, so the wrap is a comparison, not an integer division
    i0 = 0 if i0 >= n_theta or i0 < 0 else i0  # (a NaN point reads row 0: its distance is NaN anyway)
    i1 = i0 + 1 if i0 + 1 < n_theta else 0
    r = (1.0 - w) * r_table[i0] + w * r_table[i1]
    dr = (1.0 - w) * dr_table[i0] + w * dr_table[i1]
    s = 1.0 + NECK_TAPER * (0.5 - min(max(x, 0.0), length) / length)
    ds = -NECK_TAPER / length if 0.0 <= x <= length else 0.0
    tangential = -s * dr / rho
    gx = -r * ds
    gy = (y + tangential * z) / rho
    gz = (z - tangential * y) / rho
    norm = math.sqrt(gx * gx + gy * gy + gz * gz)
    return (rho - r * s) / norm, gx / norm, gy / norm, gz / norm


@numba.njit(cache=True)
def neck_distance(q, r_table, dr_table, step, length, distance, normal):  # pragma: no cover - compiled
    """:func:`neck_point_distance` for points ``q`` (N×3, subject frame), into ``distance`` and
    ``normal``."""
    for i in range(q.shape[0]):
        d, nx, ny, nz = neck_point_distance(q[i, 0], q[i, 1], q[i, 2], r_table, dr_table, step, length)
        distance[i] = d
        normal[i, 0] = nx
        normal[i, 1] = ny
        normal[i, 2] = nz


DEPTH_TABLE_SPACING_M = 0.0002  # the grid of :meth:`NeckSurface.depth_table` (error ≲ 4 µm, docs/ultrasound.md)


@numba.njit(cache=True)
def _depth_grid(r_table, dr_table, step, length, half, spacing, out):  # pragma: no cover - compiled
    """D(y′, z′) on the grid y′, z′ = −half + k·spacing (m): the depth below the skin of the
    point (x, y′, z′) at a height x where the taper s(x) = 1."""
    x_unit = 0.5 * length
    for a in range(out.shape[0]):
        for b in range(out.shape[1]):
            y, z = -half + a * spacing, -half + b * spacing
            out[a, b] = -neck_point_distance(x_unit, y, z, r_table, dr_table, step, length)[0]


@numba.njit(cache=True)
def tabulated_depth(x, y, z, table, half, inverse_spacing, length):  # pragma: no cover - compiled
    """The depth below the skin (m, negative outside) of a subject-frame point with
    0 ≤ x ≤ ``length``: s(x)·D(y/s, z/s), D interpolated bilinearly in ``table``
    (:meth:`NeckSurface.depth_table`). Within the neck's length the taper's slope is one
    constant, so :func:`neck_point_distance` scales exactly with the section; beyond the
    table's square a point lies outside the skin (depth −1)."""
    s = 1.0 + NECK_TAPER * (0.5 - x / length)
    fy, fz = (y / s + half) * inverse_spacing, (z / s + half) * inverse_spacing
    a, b = int(math.floor(fy)), int(math.floor(fz))
    if a < 0 or b < 0 or a >= table.shape[0] - 1 or b >= table.shape[1] - 1:
        return -1.0
    wy, wz = fy - a, fz - b
    near = (1.0 - wz) * table[a, b] + wz * table[a, b + 1]
    far = (1.0 - wz) * table[a + 1, b] + wz * table[a + 1, b + 1]
    return s * ((1.0 - wy) * near + wy * far)


class NeckSurface:
    """The neck's skin as one geometric object, queried in world coordinates.

    ``signed_distance`` is the first-order distance used by the tissue model at 1 kHz;
    ``nearest`` refines it to the nearest surface point. Outside 0 ≤ x ≤ neck length the
    surface continues as the end cross-section (the torso and head are separate bodies).
    """

    def __init__(self, geometry: BodyGeometry, world_from_subject: np.ndarray):
        self.geometry = geometry
        self.length_m = geometry.neck_length_m
        self._theta, self._r, self._dr = _cross_section(geometry)
        self._step = self._theta[1] - self._theta[0]
        self._depth_table: tuple[np.ndarray, float, float] | None = None
        self.set_pose(world_from_subject)

    def set_pose(self, world_from_subject: np.ndarray) -> None:
        """Move the subject frame (4×4, world from subject)."""
        if not hasattr(self, "world_from_subject"):
            self.world_from_subject = np.eye(4)
            self._R = self.world_from_subject[:3, :3]
            self._p = self.world_from_subject[:3, 3]
        self.world_from_subject[:] = world_from_subject  # in place: _R and _p are views

    @property
    def kernel_args(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The section table and lengths the compiled kernels take: (r, dr/dθ, Δθ, length)."""
        return self._r, self._dr, self._step, self.length_m

    def depth_table(self) -> tuple[np.ndarray, float, float]:
        """The neck's depth field for :func:`tabulated_depth`: (D on a square grid, float32;
        its half-width, m; the inverse of its spacing, 1/m), built on first use (tens of milliseconds)."""
        if self._depth_table is None:
            half = float(self._r.max()) * (1.0 + NECK_TAPER) + 0.002  # past the widest section
            n = int(math.ceil(2.0 * half / DEPTH_TABLE_SPACING_M)) + 2
            table = np.empty((n, n), np.float32)
            _depth_grid(*self.kernel_args[:3], self.length_m, half, DEPTH_TABLE_SPACING_M, table)
            self._depth_table = (table, half, 1.0 / DEPTH_TABLE_SPACING_M)
        return self._depth_table

    def section_radius(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean-section radius r(θ) and dr/dθ (m), linearly interpolated from the table."""
        f = (np.asarray(theta) + np.pi) / self._step
        i0 = np.floor(f).astype(int) % N_THETA
        i1 = (i0 + 1) % N_THETA
        w = f - np.floor(f)
        return (1 - w) * self._r[i0] + w * self._r[i1], (1 - w) * self._dr[i0] + w * self._dr[i1]

    def taper(self, x: np.ndarray) -> np.ndarray:
        """Scale s(x) of the section at height x along the neck."""
        return 1.0 + NECK_TAPER * (0.5 - np.clip(x, 0.0, self.length_m) / self.length_m)

    def signed_distance(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First-order signed distance (m, negative inside) and outward unit normals (world)."""
        q = (np.asarray(points_world, dtype=float) - self._p) @ self._R
        distance, normal = np.empty(len(q)), np.empty_like(q)
        neck_distance(q, *self.kernel_args, distance, normal)
        return distance, normal @ self._R.T

    def nearest(self, points_world: np.ndarray, iterations: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest surface points (world), outward normals there, and signed distances (m).

        Alternates two projections: onto the surface along its local normal, and back onto
        the normal line through the query point (exact for points within the curvature
        radius, converging in a few iterations)."""
        points = np.atleast_2d(np.asarray(points_world, dtype=float))
        d, n = self.signed_distance(points)
        surface = points - d[:, None] * n
        for _ in range(iterations):
            d, n = self.signed_distance(surface)
            surface = surface - d[:, None] * n  # back onto the surface
            _, n = self.signed_distance(surface)
            distance = np.einsum("ij,ij->i", points - surface, n)
            surface = points - distance[:, None] * n  # onto the normal line through the query
        d, n = self.signed_distance(surface)
        surface = surface - d[:, None] * n
        _, normals = self.signed_distance(surface)
        return surface, normals, np.einsum("ij,ij->i", points - surface, normals)

    def surface_point(self, x_m: float, theta_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """The skin point at height ``x_m`` along the neck and angle ``theta_rad`` (world),
        and its outward normal."""
        r = self.section_radius(np.array([theta_rad]))[0][0] * self.taper(np.array([x_m]))[0]
        q = np.array([[x_m, r * np.sin(theta_rad), r * np.cos(theta_rad)]])
        point = q @ self._R.T + self._p
        _, normal = self.signed_distance(point)
        return point[0], normal[0]

    def mesh(self, n_theta: int = 96, n_x: int = 12, overhang_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """A closed triangle mesh of the neck in the subject frame: vertices (m), faces."""
        theta = np.linspace(-np.pi, np.pi, n_theta, endpoint=False)
        xs = np.linspace(-overhang_m, self.length_m + overhang_m, n_x)
        r, _ = self.section_radius(theta)
        rings = []
        for x in xs:
            s = self.taper(x)
            rings.append(np.stack([np.full(n_theta, x), r * s * np.sin(theta), r * s * np.cos(theta)], axis=1))
        vertices = np.concatenate(rings + [np.array([[xs[0], 0, 0], [xs[-1], 0, 0]])])
        faces = []
        for i in range(n_x - 1):
            for j in range(n_theta):
                a, b = i * n_theta + j, i * n_theta + (j + 1) % n_theta
                c, d = a + n_theta, b + n_theta
                faces += [(a, c, b), (b, c, d)]
        bottom, top = n_x * n_theta, n_x * n_theta + 1
        last = (n_x - 1) * n_theta
        for j in range(n_theta):
            k = (j + 1) % n_theta
            faces += [(bottom, j, k), (top, last + k, last + j)]
        return vertices, np.asarray(faces, dtype=np.int32)

    def probe_pose(
        self, x_m: float, theta_rad: float, indentation_m: float = 0.0, roll_rad: float = 0.0, pitch_rad: float = 0.0
    ) -> np.ndarray:
        """A transverse probe pose (4×4, world) on the skin point (``x_m``, ``theta_rad``).

        The face centre sits ``indentation_m`` inside the skin along the normal, +z into the
        tissue, +x cranial (the subject's +x projected on the skin's tangent plane), then
        rolled by ``roll_rad`` about the probe's +x (tilting the array) and pitched by
        ``pitch_rad`` about its +y."""
        point, normal = self.surface_point(x_m, theta_rad)
        z = -normal
        cranial = self._R[:, 0]
        x = cranial - z * (z @ cranial)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1) @ rot_x(roll_rad) @ rot_y(pitch_rad)
        return transform(R, point - indentation_m * normal)
