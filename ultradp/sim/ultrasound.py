"""A real-time B-mode simulator: a physics-inspired convolution model (after Bürger et al. 2013
and SonoGym), from the probe pose, each array element's contact and the anatomy at that instant.

Per frame, four compiled kernels over column-major work arrays ([column, row]; docs/ultrasound.md,
"Speed"): ``_tissue_map`` (steps 1 and 3), ``_echoes`` (2), ``_axial_psf`` and
``_lateral_psf_and_compress`` (4).

1. **Tissue map.** Every pixel of the image plane (the probe's x = 0 plane; column 0 at −y,
   row 0 at the face, 38 mm × 40 mm by default) is moved back to its rest position — toward
   the skin by the local indentation δ·exp(−depth / 15 mm), then untwisted by the head's motion
   — and labelled from the anatomy (:mod:`ultradp.sim.anatomy`), its depth below the skin
   read from the neck's depth table (:meth:`ultradp.sim.body.NeckSurface.depth_table`): skin, fat,
   sternocleidomastoid, muscle, arterial and venous blood, arterial wall, thyroid, tracheal
   cartilage and air, bone. Each label has an acoustic impedance Z, a scattering strength and
   an attenuation (dB/cm/MHz).
2. **Ray march** down each column (one per array element's share of the aperture): the
   transmitted amplitude starts at the element's acoustic coupling (zero out of contact, dim
   under a light touch), loses the two-way attenuation, and at each impedance step reflects
   r = (Z₂ − Z₁)/(Z₂ + Z₁) — weighted by the incidence (the boundary normal's component
   along the beam, from the impedance map's gradient) — and transmits √(1 − r²), so air and
   bone cast shadows.
3. **Scatterers** are complex Gaussian amplitudes on a lattice fixed in the tissue (subject)
   frame — 0.4 mm across the neck, 1 mm along it, standing in for the elevation beam width of
   a transverse scan — interpolated trilinearly, so speckle stays coherent as the probe moves;
   boundary echoes are added coherently. Scatterers are drawn for every pixel under a coupled
   element, in a pass of their own, and zeroed in tissue that does not scatter.
4. **Point-spread function**: a separable Gaussian (axial σ from the pulse length, lateral
   from the beam width, widening away from the focus), then **envelope** detection (the
   modulus of the complex field), electronic noise, **depth gain** (TGC) and **log
   compression** to uint8 over the dynamic range. Columns whose element has no contact
   neither send nor receive: they are black.

Limits: a single slice (no elevation thickness), no refraction, reverberation, or
multiple scattering; echogenicities are tuned by eye, not measured.
"""

from __future__ import annotations

import math
from typing import Annotated

import numba
import numpy as np

from ultradp.documents import StrictModel, bounded
from ultradp.robot_description import TOOL
from ultradp.sim.anatomy import Anatomy, AnatomyMotion, face_pressure_pa
from ultradp.sim.body import NeckSurface, neck_point_distance, tabulated_depth
from ultradp.sim.tissue import ContactState

GEL, SKIN, FAT, MUSCLE, SCM, ARTERY, WALL, VEIN, THYROID, CARTILAGE, AIR, BONE = range(12)
LABEL_NAMES = (
    "gel",
    "skin",
    "fat",
    "muscle",
    "sternocleidomastoid",
    "arterial blood",
    "arterial wall",
    "venous blood",
    "thyroid",
    "cartilage",
    "air",
    "bone",
)
#                   gel   skin   fat  muscle  scm  artery  wall  vein  thyroid cartil. air     bone
IMPEDANCE = np.array([1.50, 1.60, 1.38, 1.65, 1.66, 1.61, 1.75, 1.61, 1.65, 1.80, 0.0004, 7.80])  # MRayl
SCATTERING = np.array([0.0, 1.0, 0.30, 0.55, 0.42, 0.025, 1.1, 0.04, 0.85, 0.6, 0.0, 0.5])
ATTENUATION = np.array([0.0, 1.0, 0.5, 0.7, 0.8, 0.15, 0.8, 0.15, 0.8, 1.2, 40.0, 15.0])  # dB/cm/MHz
SPECKLE_LATTICE_M = 0.0004  # across the neck (y, z)
SPECKLE_LATTICE_X_M = 0.0010  # along the neck: the elevation beam width of a transverse scan
SOUND_SPEED_M_S = 1540.0


class UltrasoundConfig(StrictModel):
    """The ultrasound machine's settings."""

    width_px: Annotated[int, bounded(32, 512, "px", "image columns")] = 128
    height_px: Annotated[int, bounded(32, 512, "px", "image rows")] = 128
    depth_m: Annotated[float, bounded(0.02, 0.08, "m", "imaging depth")] = 0.040
    frequency_mhz: Annotated[float, bounded(3.0, 15.0, "MHz", "centre frequency")] = 7.5
    gain_db: Annotated[float, bounded(-30.0, 30.0, "dB", "overall gain")] = 0.0
    dynamic_range_db: Annotated[float, bounded(20.0, 90.0, "dB", "log-compression range")] = 50.0
    tgc_db_per_cm: Annotated[float, bounded(0.0, 20.0, "dB/cm", "depth gain")] = 7.0
    focus_m: Annotated[float, bounded(0.005, 0.08, "m", "lateral focus depth")] = 0.02
    noise_level: Annotated[float, bounded(0.0, 0.1, "", "electronic noise, relative amplitude")] = 0.0015
    specular_gain: Annotated[float, bounded(0.0, 50.0, "", "weight of boundary echoes")] = 12.0
    speckle: bool = True

    @property
    def lateral_spacing_m(self) -> float:
        """a: the lateral pixel spacing (m / column)."""
        return TOOL.face_length_m / self.width_px


class UltrasoundSimulator:
    """B-mode images of one subject's anatomy (subject frame) for a trial's seed."""

    def __init__(
        self,
        anatomy: Anatomy,
        motion: AnatomyMotion,
        neck: NeckSurface,
        stiffness_n_per_m: float,
        config: UltrasoundConfig = UltrasoundConfig(),
        speckle_seed: int = 0,
        noise_seed: int | None = 0,
    ):
        self.anatomy = anatomy
        self.motion = motion
        self.neck = neck
        self.config = config
        self.stiffness = stiffness_n_per_m
        self._packed = anatomy.packed()
        self._speckle_seed = np.uint64(speckle_seed % (2**63))
        self._noise_seed = 0 if noise_seed is None else int(noise_seed)
        self._frame = 0
        self._depth_table = neck.depth_table()
        cols, rows = config.width_px, config.height_px
        self._dz, self._dy = config.depth_m / rows, config.lateral_spacing_m
        z = (np.arange(rows) + 0.5) * self._dz  # each row's depth below the face (m)
        self._decay = np.exp(-z / self._packed[51])  # the tissue's compression, per row
        self._loss = (10.0 ** (-2.0 * config.frequency_mhz * self._dz * 100.0 / 20.0)) ** ATTENUATION  # per row crossed
        self._axial, self._lateral, self._inverse_norm = _point_spread(config, z, self._dy)
        self._gain = 10.0 ** ((config.gain_db - 12.0 + config.tgc_db_per_cm * z * 100.0) / 20.0)
        # the kernels' per-pixel fields, column-major: [column, row]
        self._labels = np.empty((cols, rows), np.int8)
        self._fields = np.empty((4, cols, rows), np.float32)  # the echo (re, im), then after the axial PSF
        self._rows = np.empty((2, rows), np.float32)
        self._work = np.empty((3, rows))  # the compression's float64 rows

    def _frame_key(self) -> int:
        """The electronic noise's key for this frame: the trial's seed and the frame count."""
        return (self._noise_seed * 1_000_003 + self._frame) % (2**62)

    def state(self, t: float, face_subject: np.ndarray, contact: ContactState) -> np.ndarray:
        """The anatomy's dynamic parameters at time ``t``: CCA scale, IJV scale, head angle."""
        ijv_pressure = _pressure_over(self.anatomy, face_subject, contact, self.stiffness)
        return np.array([self.motion.cca_scale(t), self.motion.ijv_scale(ijv_pressure), self.motion.head_angle(t)])

    def render(
        self, face_world: np.ndarray, contact: ContactState, t: float, labels: np.ndarray | None = None
    ) -> np.ndarray:
        """The B-mode image (rows × columns, uint8) for the probe face at ``face_world``
        (4×4, world) with ``contact`` at time ``t``; ``labels`` (int8, same shape) receives the
        tissue map if given."""
        cfg = self.config
        face_subject = np.linalg.inv(self.neck.world_from_subject) @ face_world
        dynamic = self.state(t, face_subject, contact)
        element = column_elements(cfg.width_px, len(contact.element_coupling))
        coupling = column_coupling(contact, cfg.width_px)
        image = np.empty((cfg.height_px, cfg.width_px), dtype=np.uint8)
        self._frame += 1
        re, im, axial_re, axial_im = self._fields
        coupling = np.ascontiguousarray(coupling)
        _tissue_map(
            np.ascontiguousarray(face_subject),
            self._packed,
            dynamic,
            *self.neck.kernel_args,
            *self._depth_table,
            np.ascontiguousarray(contact.element_indentation_m[element]),
            self._decay,
            self._dz,
            self._dy,
            coupling,
            SCATTERING,
            cfg.speckle,
            self._speckle_seed,
            self._labels,
            re,
            im,
        )
        _echoes(
            self._labels, coupling, IMPEDANCE, SCATTERING, self._loss, cfg.specular_gain, self._dz, self._dy, re, im
        )
        _axial_psf(re, im, self._axial, axial_re, axial_im)
        _lateral_psf_and_compress(
            axial_re,
            axial_im,
            self._lateral,
            self._inverse_norm,
            coupling,
            self._gain,
            10.0 ** (-cfg.dynamic_range_db / 20.0),
            cfg.dynamic_range_db,
            cfg.noise_level,
            self._speckle_seed,
            self._frame_key(),
            image,
            *self._rows,
            self._work,
        )
        if labels is not None:
            labels[:] = self._labels.T
        return image


def _point_spread(config: UltrasoundConfig, z: np.ndarray, dy: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The separable Gaussian point-spread function: the axial taps (σ from the pulse length),
    the lateral taps per row (``[tap, row]``, σ from the beam width, widening away from the
    focus; zero beyond a row's 2.5 σ) and, per pixel (``[column, row]``), the inverse of the
    lateral weight that falls inside the image."""
    wavelength = SOUND_SPEED_M_S / (config.frequency_mhz * 1e6)
    dz = config.depth_m / config.height_px
    sigma_axial = 1.2 * wavelength / dz
    half_a = max(1, math.ceil(2.5 * sigma_axial))
    axial = np.exp(-0.5 * (np.arange(-half_a, half_a + 1) / sigma_axial) ** 2)
    cols = config.width_px
    sigma_lat = (0.6 * wavelength * 2.0 + 0.04 * np.abs(z - config.focus_m)) / dy
    half_l = np.minimum(np.maximum(1, np.ceil(2.5 * sigma_lat).astype(int)), cols)
    half = int(half_l.max())
    taps = np.arange(-half, half + 1)[:, None]
    lateral = np.where(np.abs(taps) <= half_l[None, :], np.exp(-0.5 * (taps / sigma_lat[None, :]) ** 2), 0.0)
    column = np.arange(cols)[:, None]
    norm = np.zeros((cols, len(z)))
    for k in range(-half, half + 1):
        inside = (column + k >= 0) & (column + k < cols)
        norm += np.where(inside, lateral[k + half][None, :], 0.0)
    return axial.astype(np.float32), np.ascontiguousarray(lateral, dtype=np.float32), (1.0 / norm).astype(np.float32)


def column_elements(width_px: int, n_elements: int) -> np.ndarray:
    """The array element under each image column."""
    return np.minimum((np.arange(width_px) * n_elements) // width_px, n_elements - 1)


def column_coupling(contact: ContactState, width_px: int) -> np.ndarray:
    """Per image column, the acoustic coupling in [0, 1]: the element's skin contact, faded
    in over the first 0.4 mm of indentation (a touch without pressure couples poorly)."""
    element = column_elements(width_px, len(contact.element_coupling))
    return contact.element_coupling[element] * np.clip(0.35 + contact.element_indentation_m[element] / 0.0004, 0.0, 1.0)


def _pressure_over(anatomy: Anatomy, face_subject: np.ndarray, contact: ContactState, stiffness: float) -> float:
    """The probe's pressure (Pa) over the IJV: that of the element above it, decaying over
    5 mm beyond the face's ends."""
    plane_point = anatomy.cca_start + anatomy.cca_dir * ((face_subject[:3, 3] - anatomy.cca_start) @ anatomy.cca_dir)
    ijv = plane_point + anatomy.lateral * anatomy.ijv_offset[0] + anatomy.superficial * anatomy.ijv_offset[1]
    y = (ijv - face_subject[:3, 3]) @ face_subject[:3, 1]
    half = TOOL.face_length_m / 2
    n = len(contact.element_indentation_m)
    index = int(np.clip((y + half) / TOOL.face_length_m * n, 0, n - 1))
    pressure = float(face_pressure_pa(contact.element_indentation_m[index : index + 1], stiffness)[0])
    outside = max(abs(y) - half, 0.0)
    return pressure * math.exp(-outside / 0.005)


SPLITMIX_X, SPLITMIX_Y, SPLITMIX_Z = 0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9
LATTICE_OFFSET = 1048576  # keeps lattice indices positive


@numba.njit(cache=True, inline="always")
def _finalise(h):  # pragma: no cover - compiled
    """splitmix64's finaliser of ``h``, as a uniform value in [−1, 1)."""
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h = h ^ (h >> np.uint64(31))
    return np.int64(h >> np.uint64(11)) * (2.0 / 9007199254740992.0) - 1.0  # 53 bits: exact as int64


@numba.njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):  # pragma: no cover - compiled
    """A uniform value in [−1, 1) for an integer lattice point (splitmix64)."""
    h = (np.uint64(ix) * np.uint64(SPLITMIX_X)) ^ (np.uint64(iy) * np.uint64(SPLITMIX_Y))
    return _finalise(h ^ (np.uint64(iz) * np.uint64(SPLITMIX_Z)) ^ seed)


@numba.njit(cache=True, inline="always")
def _speckle(qx, qy, qz, seed, seed2):  # pragma: no cover - compiled
    """Complex scatterer amplitude at a subject-frame point: the lattice values (real part
    hashed with ``seed``, imaginary with ``seed2``) interpolated trilinearly."""
    fx, fy, fz = qx * (1.0 / SPECKLE_LATTICE_X_M), qy * (1.0 / SPECKLE_LATTICE_M), qz * (1.0 / SPECKLE_LATTICE_M)
    ix, iy, iz = math.floor(fx), math.floor(fy), math.floor(fz)
    tx, ty, tz = fx - ix, fy - iy, fz - iz
    # each axis's share of the lattice point's hash, for both corners along it
    a = np.uint64(int(ix) + LATTICE_OFFSET) * np.uint64(SPLITMIX_X)
    b = np.uint64(int(iy) + LATTICE_OFFSET) * np.uint64(SPLITMIX_Y)
    c = np.uint64(int(iz) + LATTICE_OFFSET) * np.uint64(SPLITMIX_Z)
    hx = (a, a + np.uint64(SPLITMIX_X))
    hy = (b, b + np.uint64(SPLITMIX_Y))
    hz = (c, c + np.uint64(SPLITMIX_Z))
    re = 0.0
    im = 0.0
    for dx in range(2):
        wx = tx if dx else 1.0 - tx
        for dy in range(2):
            wxy = wx * (ty if dy else 1.0 - ty)
            hxy = hx[dx] ^ hy[dy]
            for dz in range(2):
                w = wxy * (tz if dz else 1.0 - tz)
                h = hxy ^ hz[dz]
                re += w * _finalise(h ^ seed)
                im += w * _finalise(h ^ seed2)
    return re * 1.8, im * 1.8  # ≈ unit mean power after interpolation


@numba.njit(cache=True)
def _column_speckle(points, seed, seed2, re, im):  # pragma: no cover - compiled
    """The scatterers at one column's rest-frame points (``points``: 3 × rows, m)."""
    for i in range(points.shape[1]):
        re[i], im[i] = _speckle(points[0, i], points[1, i], points[2, i], seed, seed2)


@numba.njit(cache=True)
def _label(qx, qy, qz, packed, cca_scale, ijv_scale, depth, near):  # pragma: no cover - compiled
    """The tissue at rest-frame point (qx, qy, qz) whose depth below the skin is ``depth``;
    bit k of ``near`` says whether the point lies within structure k's bound
    (:func:`_structure_intervals`): a structure whose bound excludes it is not tested."""
    fat, scm_lo, scm_hi, scm_t, skin, wall = packed[43], packed[44], packed[45], packed[46], packed[47], packed[48]
    if depth < 0.0:
        return GEL
    if depth < skin:
        return SKIN
    if near:
        if near & 1:
            dy, dz = qy - packed[40], qz - packed[41]
            if dy * dy + dz * dz < packed[42] * packed[42]:
                return BONE
        if near & 2:
            dy, dz = qy - packed[37], qz - packed[38]
            rt = packed[39]
            if dy * dy + dz * dz < rt * rt:
                return AIR if dy * dy + dz * dz < (rt - 0.002) ** 2 else CARTILAGE
        vx, vy, vz = qx - packed[0], qy - packed[1], qz - packed[2]
        if near & 28:  # the CCA with its bulb, the ICA, the ECA
            best = 1e9  # (distance to the nearest lumen surface) − wall
            if near & 4:
                s = vx * packed[3] + vy * packed[4] + vz * packed[5]
                s_b, bulb_len, widen = packed[13], packed[49], packed[50]
                if s <= s_b:
                    radial2 = vx * vx + vy * vy + vz * vz - s * s
                    r = packed[12] * cca_scale
                    if s > s_b - bulb_len:
                        r *= 1.0 + widen * 0.5 * (1.0 - math.cos(math.pi * (s - (s_b - bulb_len)) / bulb_len))
                    best = min(best, math.sqrt(max(radial2, 0.0)) - r)
            for k, base in ((3, 14), (4, 21)):
                if near & (1 << k):
                    wx, wy, wz = qx - packed[base], qy - packed[base + 1], qz - packed[base + 2]
                    sb = wx * packed[base + 3] + wy * packed[base + 4] + wz * packed[base + 5]
                    if sb >= 0.0:
                        rb = packed[base + 6] * cca_scale
                        best = min(best, math.sqrt(max(wx * wx + wy * wy + wz * wz - sb * sb, 0.0)) - rb)
            if best < 0.0:
                return ARTERY
            if best < wall:
                return WALL
        if near & 32:  # the IJV: an ellipse beside the CCA's axis, flattened along its superficial axis
            a_l = vx * packed[6] + vy * packed[7] + vz * packed[8] - packed[28]
            a_s = vx * packed[9] + vy * packed[10] + vz * packed[11] - packed[29]
            r_ijv = packed[30]
            el = a_l / (1.2 * r_ijv)
            es = a_s / (0.8 * r_ijv * ijv_scale)
            if el * el + es * es < 1.0:
                return VEIN
        if near & 64:  # thyroid lobe
            tx, ty, tz = qx - packed[31], qy - packed[32], qz - packed[33]
            e1 = (tx * packed[3] + ty * packed[4] + tz * packed[5]) / packed[34]
            e2 = (tx * packed[6] + ty * packed[7] + tz * packed[8]) / packed[35]
            e3 = (tx * packed[9] + ty * packed[10] + tz * packed[11]) / packed[36]
            if e1 * e1 + e2 * e2 + e3 * e3 < 1.0:
                return THYROID
    if depth < fat:
        return FAT
    if depth < fat + scm_t:
        theta = math.atan2(qy, qz)
        if scm_lo <= theta <= scm_hi:
            return SCM
    return MUSCLE


STRUCTURE_MARGIN_M = 1e-4  # how far beyond a structure's bound a column is still tested against it


@numba.njit(cache=True, inline="always")
def _within(intervals, k, a, b, c):  # pragma: no cover - compiled
    """Row k of ``intervals``: the u with a·u² + 2b·u + c ≤ 0 (a ≥ 0: |α + β·u|² ≤ radius²
    with a = β·β, b = α·β, c = α·α − radius²), empty (lo > hi) if none."""
    if a < 1e-12:  # the column runs along the structure: all of it or none
        intervals[k, 0], intervals[k, 1] = (-1e9, 1e9) if c <= 0.0 else (1.0, -1.0)
        return
    disc = b * b - a * c
    if disc < 0.0:
        intervals[k, 0], intervals[k, 1] = 1.0, -1.0
        return
    root = math.sqrt(disc)
    intervals[k, 0], intervals[k, 1] = (-b - root) / a, (-b + root) / a


@numba.njit(cache=True, inline="always")
def _within_cylinder(intervals, k, origin, direction, packed, base, radius):  # pragma: no cover - compiled
    """Row k of ``intervals`` for the infinite cylinder of ``radius`` about the axis through
    packed[base : base + 3] along the unit vector packed[base + 3 : base + 6]."""
    wx, wy, wz = origin[0] - packed[base], origin[1] - packed[base + 1], origin[2] - packed[base + 2]
    ax, ay, az = packed[base + 3], packed[base + 4], packed[base + 5]
    w_a = wx * ax + wy * ay + wz * az
    d_a = direction[0] * ax + direction[1] * ay + direction[2] * az
    a = direction[0] ** 2 + direction[1] ** 2 + direction[2] ** 2 - d_a * d_a
    b = wx * direction[0] + wy * direction[1] + wz * direction[2] - w_a * d_a
    c = wx * wx + wy * wy + wz * wz - w_a * w_a - radius * radius
    _within(intervals, k, a, b, c)


@numba.njit(cache=True)
def _structure_intervals(origin, direction, packed, cca_scale, ijv_scale, intervals):  # pragma: no cover - compiled
    """Where along one column — the rest-frame line origin + u·direction (m) — each structure
    that :func:`_label` tests could be met, widened by STRUCTURE_MARGIN_M (rows of
    ``intervals``: vertebra, trachea, CCA with its bulb, ICA, ECA, IJV, thyroid). Outside
    them a pixel's label depends on its depth alone."""
    m = STRUCTURE_MARGIN_M
    dy, dz = direction[1], direction[2]
    for k, (cy, cz, radius) in enumerate(((packed[40], packed[41], packed[42]), (packed[37], packed[38], packed[39]))):
        wy, wz = origin[1] - cy, origin[2] - cz  # the vertebra and the trachea run along x
        _within(intervals, k, dy * dy + dz * dz, wy * dy + wz * dz, wy * wy + wz * wz - (radius + m) ** 2)
    wall, widen = packed[48], packed[50]
    for k, base, radius in ((2, 0, packed[12] * (1.0 + max(widen, 0.0))), (3, 14, packed[20]), (4, 21, packed[27])):
        _within_cylinder(intervals, k, origin, direction, packed, base, radius * cca_scale + wall + m)
    vx, vy, vz = origin[0] - packed[0], origin[1] - packed[1], origin[2] - packed[2]
    a_l = vx * packed[6] + vy * packed[7] + vz * packed[8] - packed[28]  # the IJV: across its two axes
    a_s = vx * packed[9] + vy * packed[10] + vz * packed[11] - packed[29]
    b_l = direction[0] * packed[6] + direction[1] * packed[7] + direction[2] * packed[8]
    b_s = direction[0] * packed[9] + direction[1] * packed[10] + direction[2] * packed[11]
    radius = max(1.2, 0.8 * ijv_scale) * packed[30] + m
    _within(intervals, 5, b_l * b_l + b_s * b_s, a_l * b_l + a_s * b_s, a_l * a_l + a_s * a_s - radius * radius)
    tx, ty, tz = origin[0] - packed[31], origin[1] - packed[32], origin[2] - packed[33]
    a, b, c = 0.0, 0.0, -1.0  # the thyroid: an ellipsoid along the CCA, lateral and superficial axes
    for k, axis in enumerate((3, 6, 9)):
        semi = packed[34 + k] + m
        alpha = (tx * packed[axis] + ty * packed[axis + 1] + tz * packed[axis + 2]) / semi
        beta = (direction[0] * packed[axis] + direction[1] * packed[axis + 1] + direction[2] * packed[axis + 2]) / semi
        a, b, c = a + beta * beta, b + alpha * beta, c + alpha * alpha
    _within(intervals, 6, a, b, c)


@numba.njit(cache=True)
def _tissue_map(
    face,
    packed,
    dynamic,
    r_table,
    dr_table,
    step,
    length,
    depth_table,
    table_half,
    table_inv_h,
    indentation,
    decay,
    dz,
    dy,
    coupling,
    scattering,
    speckle_on,
    seed,
    labels,
    re,
    im,
):  # pragma: no cover - compiled
    """Per pixel — column-major, [column, row] — its tissue label and, where an echo can come
    back (scattering tissue under a coupled element), its scatterer (``re``, ``im``: the
    speckle at its rest-frame point, or 1 with speckle off), from the probe face (4×4, subject
    frame) and each column's indentation (m), compressed by ``decay`` per row."""
    cols, rows = labels.shape
    width = cols * dy
    cca_scale, ijv_scale, head_angle = dynamic[0], dynamic[1], dynamic[2]
    R = face[:3, :3]
    beam = R[:, 2]
    # the head's twist, taken at the face's height for the whole image (it varies by < 1 %)
    angle = head_angle * min(max(face[0, 3] / length, 0.0), 1.0)
    c, s = math.cos(angle), math.sin(angle)
    intervals = np.empty((7, 2))
    points = np.empty((3, rows))  # one column's rest-frame points (m)
    deep = packed[43] + packed[46]  # fat + sternocleidomastoid: below it, depth decides nothing
    rotated_beam = np.array([beam[0], c * beam[1] + s * beam[2], -s * beam[1] + c * beam[2]])
    seed2 = seed ^ np.uint64(0x5DEECE66D)
    for j in range(cols):
        y = (j + 0.5) * dy - 0.5 * width
        ox = face[0, 3] + R[0, 1] * y
        oy = face[1, 3] + R[1, 1] * y
        oz = face[2, 3] + R[2, 1] * y
        rotated = np.array([ox, c * oy + s * oz, -s * oy + c * oz])
        _structure_intervals(rotated, rotated_beam, packed, cca_scale, ijv_scale, intervals)
        for i in range(rows):
            u = (i + 0.5) * dz - indentation[j] * decay[i]  # along the beam, compression undone
            px, py, pz = ox + beam[0] * u, oy + beam[1] * u, oz + beam[2] * u
            near = 0
            for k in range(7):
                if intervals[k, 0] <= u <= intervals[k, 1]:
                    near |= 1 << k
            if 0.0 <= px <= length:
                depth = tabulated_depth(px, py, pz, depth_table, table_half, table_inv_h, length)
            else:
                depth = -neck_point_distance(px, py, pz, r_table, dr_table, step, length)[0]
            ry, rz = c * py + s * pz, -s * py + c * pz  # rotated by −angle about x: the rest frame
            if near == 0 and depth >= deep:
                label = MUSCLE
            else:
                label = _label(px, ry, rz, packed, cca_scale, ijv_scale, depth, near)
            labels[j, i] = label
            points[0, i], points[1, i], points[2, i] = px, ry, rz
        # the scatterers in a pass of their own: a tight loop the labels' branches do not break up
        if speckle_on and coupling[j] != 0.0:
            _column_speckle(points, seed, seed2, re[j], im[j])
        else:
            re[j, :] = 1.0 if coupling[j] != 0.0 else 0.0
            im[j, :] = 0.0
        for i in range(rows):
            if scattering[labels[j, i]] == 0.0:
                re[j, i], im[j, i] = 0.0, 0.0


@numba.njit(cache=True)
def _echoes(labels, coupling, impedance, scattering, loss, spec_gain, dz, dy, re, im):  # pragma: no cover - compiled
    """The ray march down each column (column-major, [column, row]), in place over the
    scatterers ``re``, ``im``: the transmitted amplitude (the element's coupling, less the
    two-way attenuation ``loss`` per row of each tissue and √(1 − r²) at each impedance step)
    scales each scatterer by its tissue's strength; each step adds its specular echo,
    r = (Z₂ − Z₁)/(Z₂ + Z₁) weighted by the incidence of the impedance map's gradient."""
    cols, rows = labels.shape
    for j in range(cols):
        jl, jr = max(j - 1, 0), min(j + 1, cols - 1)
        amplitude = coupling[j]
        for i in range(rows):
            label = labels[j, i]
            a = amplitude * scattering[label]
            re[j, i] *= a
            im[j, i] *= a
            if i + 1 < rows and labels[j, i + 1] != label:
                z1, z2 = impedance[label], impedance[labels[j, i + 1]]
                if z2 != z1:
                    r = (z2 - z1) / (z2 + z1)
                    gz = (z2 - z1) / dz
                    gy = (impedance[labels[jr, i]] - impedance[labels[jl, i]]) / ((jr - jl) * dy)
                    incidence = abs(gz) / math.sqrt(gz * gz + gy * gy)
                    re[j, i] += spec_gain * abs(r) * incidence * amplitude
                    amplitude *= math.sqrt(max(1.0 - r * r, 0.0))
            amplitude *= loss[label]


@numba.njit(cache=True, inline="always")
def _accumulate(total, weight, values):  # pragma: no cover - compiled
    """total += weight · values, element by element (1-D, same length)."""
    for j in range(total.shape[0]):
        total[j] += weight * values[j]


@numba.njit(cache=True)
def _axial_psf(re, im, weights, out_re, out_im):  # pragma: no cover - compiled
    """The axial point-spread function: each column convolved with ``weights`` (2h + 1 taps),
    one tap at a time over the rows it reaches (contiguous: the loops vectorise)."""
    cols, rows = re.shape
    half = weights.shape[0] // 2
    out_re[:] = 0.0
    out_im[:] = 0.0
    for j in range(cols):
        for k in range(-half, half + 1):
            w = weights[k + half]
            i0, i1 = max(0, -k), min(rows, rows - k)
            _accumulate(out_re[j, i0:i1], w, re[j, i0 + k : i1 + k])
            _accumulate(out_im[j, i0:i1], w, im[j, i0 + k : i1 + k])


MANTISSA_BITS = 0x000FFFFFFFFFFFFF
ONE_BITS = 0x3FF0000000000000  # the exponent field of 1.0


@numba.njit(cache=True)
def _decibels(level, bits, out):  # pragma: no cover - compiled
    """20·log10 of each ``level`` (a normal float64 > 0) into ``out``, in loops that vectorise
    (``math.log10`` is a library call per value): level = m·2^e, with m in [√½, √2) from the
    float's bits (``bits``, an int64 work row of the same length), and ln m = 2·atanh(s),
    s = (m − 1)/(m + 1), |s| ≤ 0.172, from its series to s¹¹ (truncation < 2·10⁻¹¹)."""
    raw = level.view(np.int64)
    for i in range(level.shape[0]):
        bits[i] = (raw[i] & MANTISSA_BITS) | ONE_BITS
    mantissa = bits.view(np.float64)
    for i in range(level.shape[0]):
        e = ((raw[i] >> 52) & 0x7FF) - 1023
        m = mantissa[i]
        high = m > 1.4142135623730951
        m = m * 0.5 if high else m
        s = (m - 1.0) / (m + 1.0)
        s2 = s * s
        series = 1.0 + s2 * (1.0 / 3 + s2 * (1.0 / 5 + s2 * (1.0 / 7 + s2 * (1.0 / 9 + s2 * (1.0 / 11)))))
        ln = (e + (1 if high else 0)) * 0.6931471805599453 + 2.0 * s * series
        out[i] = ln * 8.685889638065037  # 20 / ln 10


@numba.njit(cache=True)
def _lateral_psf_and_compress(
    re,
    im,
    weights,
    inverse_norm,
    coupling,
    gain,
    floor,
    range_db,
    noise_level,
    seed,
    frame,
    image,
    acc_re,
    acc_im,
    work,
):  # pragma: no cover - compiled
    """The lateral point-spread function (tap k of row i weighs ``weights[k + h, i]``; a
    column's taps inside the image, normalised by ``inverse_norm[column, row]``), then the
    envelope, electronic noise, depth gain (``gain`` per row) and log compression into
    ``image`` (rows × columns, uint8); ``work`` is three float64 rows of scratch."""
    cols, rows = re.shape
    half = weights.shape[0] // 2
    noise_seed = seed ^ np.uint64(frame) * np.uint64(0x2545F4914F6CDD1D)
    level, db = work[0], work[1]
    bits = work[2].view(np.int64)
    for j in range(cols):
        if coupling[j] == 0.0:  # an element without contact receives nothing either
            image[:, j] = 0
            continue
        acc_re[:] = 0.0
        acc_im[:] = 0.0
        for k in range(max(-half, -j), min(half, cols - 1 - j) + 1):
            w = weights[k + half]
            src_re, src_im = re[j + k], im[j + k]
            for i in range(rows):
                acc_re[i] += w[i] * src_re[i]
                acc_im[i] += w[i] * src_im[i]
        for i in range(rows):
            envelope = math.sqrt(acc_re[i] * acc_re[i] + acc_im[i] * acc_im[i]) * inverse_norm[j, i]
            if noise_level > 0.0:
                nr = noise_level * _hash(i, j, 1, noise_seed)
                ni = noise_level * _hash(i, j, 2, noise_seed)
                envelope = math.sqrt((envelope + nr) ** 2 + ni * ni)
            level[i] = max(envelope * gain[i], floor)
        _decibels(level, bits, db)
        for i in range(rows):
            value = 255.0 * (db[i] + range_db) / range_db if level[i] > floor else 0.0
            image[i, j] = np.uint8(min(max(value, 0.0), 255.0))
