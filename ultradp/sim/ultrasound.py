"""A real-time B-mode simulator: a physics-inspired convolution model (after Bürger et al. 2013
and SonoGym), from the probe pose, each array element's contact and the anatomy at that instant.

Per frame (one compiled kernel, ``_render``):

1. **Tissue map.** Every pixel of the image plane (the probe's x = 0 plane; column 0 at −y,
   row 0 at the face, 38 mm × 40 mm by default) is moved back to its rest position — toward
   the skin by the local indentation δ·exp(−depth / 15 mm), then untwisted by the head's motion
   — and labelled from the anatomy (:mod:`ultradp.sim.anatomy`): skin, fat,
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
   boundary echoes are added coherently. Scatterers are drawn only where an echo can return
   (scattering tissue under a coupled element).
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
from ultradp.sim.body import NECK_TAPER, NeckSurface, neck_point_distance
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
        cfg = config
        self._work = np.empty((10, cfg.height_px, cfg.width_px))  # the kernel's per-pixel fields
        self._settings = np.array(
            [
                TOOL.face_length_m,
                cfg.depth_m,
                cfg.frequency_mhz,
                cfg.gain_db,
                cfg.dynamic_range_db,
                cfg.tgc_db_per_cm,
                cfg.focus_m,
                cfg.noise_level,
                cfg.specular_gain,
                1.0 if cfg.speckle else 0.0,
            ]
        )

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
        label_map = labels if labels is not None else np.empty((cfg.height_px, cfg.width_px), dtype=np.int8)
        self._frame += 1
        _render(
            np.ascontiguousarray(face_subject),
            self._packed,
            dynamic,
            *self.neck.kernel_args,
            np.ascontiguousarray(coupling),
            np.ascontiguousarray(contact.element_indentation_m[element]),
            self._settings,
            self._speckle_seed,
            self._frame_key(),
            IMPEDANCE,
            SCATTERING,
            ATTENUATION,
            image,
            label_map,
            self._work,
        )
        return image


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


@numba.njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):  # pragma: no cover - compiled
    """A uniform value in [−1, 1) for an integer lattice point (splitmix64)."""
    h = (np.uint64(ix) * np.uint64(0x9E3779B97F4A7C15)) ^ (np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F))
    h = h ^ (np.uint64(iz) * np.uint64(0x165667B19E3779F9)) ^ seed
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)) * (2.0 / 9007199254740992.0) - 1.0


@numba.njit(cache=True)
def _speckle(qx, qy, qz, seed):  # pragma: no cover - compiled
    """Complex scatterer amplitude at a subject-frame point: lattice values interpolated."""
    fx, fy, fz = qx / SPECKLE_LATTICE_X_M, qy / SPECKLE_LATTICE_M, qz / SPECKLE_LATTICE_M
    ix, iy, iz = math.floor(fx), math.floor(fy), math.floor(fz)
    tx, ty, tz = fx - ix, fy - iy, fz - iz
    re = 0.0
    im = 0.0
    seed2 = seed ^ np.uint64(0x5DEECE66D)
    for dx in range(2):
        wx = tx if dx else 1.0 - tx
        for dy in range(2):
            wy = ty if dy else 1.0 - ty
            for dz in range(2):
                w = wx * wy * (tz if dz else 1.0 - tz)
                a, b, c = ix + dx + 1048576, iy + dy + 1048576, iz + dz + 1048576
                re += w * _hash(a, b, c, seed)
                im += w * _hash(a, b, c, seed2)
    return re * 1.8, im * 1.8  # ≈ unit mean power after interpolation


@numba.njit(cache=True)
def _label(qx, qy, qz, packed, cca_scale, ijv_scale, depth):  # pragma: no cover - compiled
    """The tissue at rest-frame point (qx, qy, qz) whose depth below the skin is ``depth``."""
    fat, scm_lo, scm_hi, scm_t, skin, wall = packed[43], packed[44], packed[45], packed[46], packed[47], packed[48]
    if depth < 0.0:
        return GEL
    if depth < skin:
        return SKIN
    # bone and air
    dy, dz = qy - packed[40], qz - packed[41]
    if dy * dy + dz * dz < packed[42] * packed[42]:
        return BONE
    dy, dz = qy - packed[37], qz - packed[38]
    rt = packed[39]
    if dy * dy + dz * dz < rt * rt:
        return AIR if dy * dy + dz * dz < (rt - 0.002) ** 2 else CARTILAGE
    # arteries: the CCA with its bulb, then the ICA and ECA
    vx, vy, vz = qx - packed[0], qy - packed[1], qz - packed[2]
    s = vx * packed[3] + vy * packed[4] + vz * packed[5]
    radial2 = vx * vx + vy * vy + vz * vz - s * s
    s_b, bulb_len, widen = packed[13], packed[49], packed[50]
    best = 1e9  # (distance to the nearest lumen surface) − wall
    if s <= s_b:
        r = packed[12] * cca_scale
        if s > s_b - bulb_len:
            r *= 1.0 + widen * 0.5 * (1.0 - math.cos(math.pi * (s - (s_b - bulb_len)) / bulb_len))
        best = min(best, math.sqrt(max(radial2, 0.0)) - r)
    for base in (14, 21):
        wx, wy, wz = qx - packed[base], qy - packed[base + 1], qz - packed[base + 2]
        sb = wx * packed[base + 3] + wy * packed[base + 4] + wz * packed[base + 5]
        if sb >= 0.0:
            rb = packed[base + 6] * cca_scale
            best = min(best, math.sqrt(max(wx * wx + wy * wy + wz * wz - sb * sb, 0.0)) - rb)
    if best < 0.0:
        return ARTERY
    if best < wall:
        return WALL
    # the IJV: an ellipse beside the CCA's axis, flattened along its superficial axis
    a_l = vx * packed[6] + vy * packed[7] + vz * packed[8] - packed[28]
    a_s = vx * packed[9] + vy * packed[10] + vz * packed[11] - packed[29]
    r_ijv = packed[30]
    el = a_l / (1.2 * r_ijv)
    es = a_s / (0.8 * r_ijv * ijv_scale)
    if el * el + es * es < 1.0:
        return VEIN
    # thyroid lobe
    tx, ty, tz = qx - packed[31], qy - packed[32], qz - packed[33]
    e1 = (tx * packed[3] + ty * packed[4] + tz * packed[5]) / packed[34]
    e2 = (tx * packed[6] + ty * packed[7] + tz * packed[8]) / packed[35]
    e3 = (tx * packed[9] + ty * packed[10] + tz * packed[11]) / packed[36]
    if e1 * e1 + e2 * e2 + e3 * e3 < 1.0:
        return THYROID
    if depth < fat:
        return FAT
    theta = math.atan2(qy, qz)
    if depth < fat + scm_t and scm_lo <= theta <= scm_hi:
        return SCM
    return MUSCLE


STRUCTURE_MARGIN_M = 1e-4  # how far beyond a structure's bound a column is still tested against it


@numba.njit(cache=True, inline="always")
def _within(alpha, beta, radius, intervals, k):  # pragma: no cover - compiled
    """Row k of ``intervals``: the u for which |alpha + beta·u| ≤ radius (vectors), empty
    (lo > hi) if none."""
    a = beta[0] * beta[0] + beta[1] * beta[1] + beta[2] * beta[2]
    b = alpha[0] * beta[0] + alpha[1] * beta[1] + alpha[2] * beta[2]
    c = alpha[0] * alpha[0] + alpha[1] * alpha[1] + alpha[2] * alpha[2] - radius * radius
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
def _off_axis(v, axis):  # pragma: no cover - compiled
    """v without its component along the unit vector ``axis``."""
    along = v[0] * axis[0] + v[1] * axis[1] + v[2] * axis[2]
    return np.array([v[0] - along * axis[0], v[1] - along * axis[1], v[2] - along * axis[2]])


@numba.njit(cache=True)
def _structure_intervals(origin, direction, packed, cca_scale, ijv_scale, intervals):  # pragma: no cover - compiled
    """Where along one column — the rest-frame line origin + u·direction (m) — each structure
    that :func:`_label` tests could be met, widened by STRUCTURE_MARGIN_M (rows of
    ``intervals``: vertebra, trachea, CCA with its bulb, ICA, ECA, IJV, thyroid). Outside
    them a pixel's label depends on its depth alone."""
    m = STRUCTURE_MARGIN_M
    x_axis = np.array([1.0, 0.0, 0.0])
    for k, (cy, cz, radius) in enumerate(((packed[40], packed[41], packed[42]), (packed[37], packed[38], packed[39]))):
        w = np.array([0.0, origin[1] - cy, origin[2] - cz])
        _within(_off_axis(w, x_axis), _off_axis(direction, x_axis), radius + m, intervals, k)
    wall, widen = packed[48], packed[50]
    for k, base, radius in ((2, 0, packed[12] * (1.0 + max(widen, 0.0))), (3, 14, packed[20]), (4, 21, packed[27])):
        axis = packed[base + 3 : base + 6]
        w = origin - packed[base : base + 3]
        _within(_off_axis(w, axis), _off_axis(direction, axis), radius * cca_scale + wall + m, intervals, k)
    v = origin - packed[0:3]
    lateral, superficial = packed[6:9], packed[9:12]
    alpha = np.array([v @ lateral - packed[28], v @ superficial - packed[29], 0.0])
    beta = np.array([direction @ lateral, direction @ superficial, 0.0])
    _within(alpha, beta, max(1.2, 0.8 * ijv_scale) * packed[30] + m, intervals, 5)
    t = origin - packed[31:34]
    semi = packed[34:37] + m
    axes = (packed[3:6], lateral, superficial)
    alpha = np.array([t @ axes[k] / semi[k] for k in range(3)])
    beta = np.array([direction @ axes[k] / semi[k] for k in range(3)])
    _within(alpha, beta, 1.0, intervals, 6)


@numba.njit(cache=True)
def _section_bounds(origin, direction, u_first, u_last, r_table, dr_table, step):  # pragma: no cover - compiled
    """Over one column — origin + u·direction, u_first ≤ u ≤ u_last, subject frame — the
    least r(θ), the largest r(θ) and the largest |dr/dθ| of the neck's section table entries
    that :func:`neck_point_distance` could interpolate between (every entry where the column
    passes within 5 mm of the neck's axis)."""
    n = r_table.shape[0]
    y0, z0 = origin[1] + direction[1] * u_first, origin[2] + direction[2] * u_first
    y1, z1 = origin[1] + direction[1] * u_last, origin[2] + direction[2] * u_last
    dy, dz = y1 - y0, z1 - z0
    span = dy * dy + dz * dz
    t = min(max(-(y0 * dy + z0 * dz) / span, 0.0), 1.0) if span > 0.0 else 0.0
    if (y0 + t * dy) ** 2 + (z0 + t * dz) ** 2 < 0.005**2:
        first, count = 0, n
    else:  # θ runs monotonically along a straight segment that misses the axis: its two ends bound it
        f0 = (math.atan2(y0, z0) + math.pi) / step
        f1 = (math.atan2(y1, z1) + math.pi) / step
        if f1 < f0:
            f0, f1 = f1, f0
        if f1 - f0 > n / 2:  # the short way round crosses θ = ±π
            f0, f1 = f1, f0 + n
        # the entries floor(f) and floor(f) + 1 for every f between, and one more each side
        # for the rounding of θ
        first, count = int(math.floor(f0)) - 1, min(int(math.floor(f1)) - int(math.floor(f0)) + 4, n)
    r_lo, r_hi, dr_hi = 1e9, 0.0, 0.0
    for k in range(first, first + count):
        r, dr = r_table[k % n], abs(dr_table[k % n])
        r_lo, r_hi, dr_hi = min(r_lo, r), max(r_hi, r), max(dr_hi, dr)
    return r_lo, r_hi, dr_hi


@numba.njit(cache=True, inline="always")
def _accumulate(total, weight, values):  # pragma: no cover - compiled
    """total += weight · values, element by element (1-D, same length)."""
    for j in range(total.shape[0]):
        total[j] += weight * values[j]


@numba.njit(cache=True)
def _render(
    face,
    packed,
    dynamic,
    r_table,
    dr_table,
    step,
    length,
    coupling,
    indentation,
    settings,
    seed,
    frame,
    impedance,
    scattering,
    attenuation,
    image,
    labels,
    work,
):  # pragma: no cover - compiled
    rows, cols = image.shape
    width, depth_m, f_mhz, gain_db, range_db, tgc, focus, noise_level, spec_gain, speckle_on = settings
    cca_scale, ijv_scale, head_angle = dynamic[0], dynamic[1], dynamic[2]
    dz = depth_m / rows
    dy = width / cols
    R = face[:3, :3]
    beam = R[:, 2]
    # C-contiguous views, one by one (unpacking the 3-D array would type them as strided: no SIMD)
    re, im, Z, scat, passed = work[0], work[1], work[2], work[3], work[4]
    qx, qy, qz, tre, tim = work[5], work[6], work[7], work[8], work[9]
    loss_per_px = 10.0 ** (-2.0 * f_mhz * dz * 100.0 / 20.0)  # two-way, per dB/cm/MHz unit
    loss = np.empty(attenuation.shape[0])  # the amplitude that crosses one row of each tissue
    for label in range(attenuation.shape[0]):
        loss[label] = loss_per_px ** attenuation[label]
    decay = np.empty(rows)
    for i in range(rows):
        decay[i] = math.exp(-(i + 0.5) * dz / packed[51])
    # the head's twist, taken at the face's height for the whole image (it varies by < 1 %)
    angle = head_angle * min(max(face[0, 3] / length, 0.0), 1.0)
    c, s = math.cos(angle), math.sin(angle)
    # Each column is a straight line, face + y·R_y + u·beam with u = z − shift (m): where it
    # may meet a structure (_structure_intervals), and bounds on the neck's section along it,
    # let a pixel far below the sternocleidomastoid and clear of every structure be muscle
    # without its depth or its label computed — the same label the full test gives.
    intervals = np.empty((7, 2))
    deep = packed[43] + packed[46] + 1e-9  # fat + SCM: below it, depth decides nothing
    rotated_beam = np.array([beam[0], c * beam[1] + s * beam[2], -s * beam[1] + c * beam[2]])
    for j in range(cols):
        y = (j + 0.5) * dy - 0.5 * width
        origin = face[:3, 3] + R[:, 1] * y
        rotated = np.array([origin[0], c * origin[1] + s * origin[2], -s * origin[1] + c * origin[2]])
        _structure_intervals(rotated, rotated_beam, packed, cca_scale, ijv_scale, intervals)
        u_first = 0.5 * dz - indentation[j] * decay[0]
        u_last = (rows - 0.5) * dz
        r_lo, r_hi, dr_hi = _section_bounds(origin, beam, u_first, u_last, r_table, dr_table, step)
        for i in range(rows):
            z = (i + 0.5) * dz
            shift = indentation[j] * decay[i]
            px = face[0, 3] + R[0, 1] * y + R[0, 2] * z - beam[0] * shift
            py = face[1, 3] + R[1, 1] * y + R[1, 2] * z - beam[1] * shift
            pz = face[2, 3] + R[2, 1] * y + R[2, 2] * z - beam[2] * shift
            ry, rz = c * py + s * pz, -s * py + c * pz  # rotated by −angle about x: the rest frame
            label = -1
            u = z - shift
            clear = True
            for k in range(7):
                if intervals[k, 0] <= u <= intervals[k, 1]:
                    clear = False
                    break
            if clear:  # depth ≥ (r_lo·s − ρ) / |∇F|max (docs/ultrasound.md)
                rho = math.sqrt(py * py + pz * pz)
                taper = 1.0 + NECK_TAPER * (0.5 - min(max(px, 0.0), length) / length)
                slope = NECK_TAPER / length if 0.0 <= px <= length else 0.0
                gradient = math.sqrt((r_hi * slope) ** 2 + 1.0 + (taper * dr_hi / max(rho, 1e-9)) ** 2)
                if (r_lo * taper - rho) / gradient > deep:
                    label = MUSCLE
            if label < 0:
                depth = -neck_point_distance(px, py, pz, r_table, dr_table, step, length)[0]
                label = _label(px, ry, rz, packed, cca_scale, ijv_scale, depth)
            labels[i, j] = label
            Z[i, j] = impedance[label]
            passed[i, j] = loss[label]
            scat[i, j] = scattering[label]
            qx[i, j], qy[i, j], qz[i, j] = px, ry, rz
    # ray march: transmission, attenuation, scatterers (only where they are heard), specular echoes
    for j in range(cols):
        amplitude = coupling[j]
        for i in range(rows):
            a = amplitude * scat[i, j]
            if a == 0.0:
                re[i, j], im[i, j] = 0.0, 0.0
            elif speckle_on > 0.5:
                s_re, s_im = _speckle(qx[i, j], qy[i, j], qz[i, j], seed)
                re[i, j], im[i, j] = s_re * a, s_im * a
            else:
                re[i, j], im[i, j] = a, 0.0
            if i + 1 < rows and Z[i + 1, j] != Z[i, j]:
                r = (Z[i + 1, j] - Z[i, j]) / (Z[i + 1, j] + Z[i, j])
                gz = (Z[i + 1, j] - Z[i, j]) / dz
                jl, jr = max(j - 1, 0), min(j + 1, cols - 1)
                gy = (Z[i, jr] - Z[i, jl]) / ((jr - jl) * dy) if jr > jl else 0.0
                incidence = abs(gz) / math.sqrt(gz * gz + gy * gy)
                re[i, j] += spec_gain * abs(r) * incidence * amplitude
                amplitude *= math.sqrt(max(1.0 - r * r, 0.0))
            amplitude *= passed[i, j]
    # point-spread function: separable Gaussian, beam widening away from the focus
    wavelength = SOUND_SPEED_M_S / (f_mhz * 1e6)
    sigma_axial = 1.2 * wavelength / dz
    half_a = max(1, int(math.ceil(2.5 * sigma_axial)))
    tre[:] = 0.0
    tim[:] = 0.0
    for i in range(rows):
        for k in range(-half_a, half_a + 1):
            ii = i + k
            if 0 <= ii < rows:
                w = math.exp(-0.5 * (k / sigma_axial) ** 2)
                for j in range(cols):
                    tre[i, j] += w * re[ii, j]
                    tim[i, j] += w * im[ii, j]
    floor = 10.0 ** (-range_db / 20.0)
    receive = np.empty(cols)  # an element without contact receives nothing either
    for j in range(cols):
        receive[j] = 1.0 if coupling[j] > 0.0 else 0.0
    weights = np.empty(2 * cols + 1)
    sum_re = np.empty(cols)
    sum_im = np.empty(cols)
    norm = np.empty(cols)
    noise_seed = seed ^ np.uint64(frame) * np.uint64(0x2545F4914F6CDD1D)
    for i in range(rows):
        z = (i + 0.5) * dz
        sigma_lat = (0.6 * wavelength * 2.0 + 0.04 * abs(z - focus)) / dy
        half_l = min(max(1, int(math.ceil(2.5 * sigma_lat))), cols)
        for k in range(-half_l, half_l + 1):
            weights[k + half_l] = math.exp(-0.5 * (k / sigma_lat) ** 2)
        gain = 10.0 ** ((gain_db - 12.0 + tgc * z * 100.0) / 20.0)
        sum_re[:] = 0.0
        sum_im[:] = 0.0
        norm[:] = 0.0
        # each column's sum over its taps inside the image in ascending order, as one tap at a
        # time over all the columns it reaches (contiguous slices: the loops vectorise)
        for k in range(-half_l, half_l + 1):
            w = weights[k + half_l]
            j0, j1 = max(0, -k), min(cols, cols - k)
            _accumulate(sum_re[j0:j1], w, tre[i, j0 + k : j1 + k])
            _accumulate(sum_im[j0:j1], w, tim[i, j0 + k : j1 + k])
            norm[j0:j1] += w
        for j in range(cols):
            envelope = math.sqrt(sum_re[j] * sum_re[j] + sum_im[j] * sum_im[j]) / norm[j]
            if noise_level > 0.0:
                nr = noise_level * _hash(i, j, 1, noise_seed)
                ni = noise_level * _hash(i, j, 2, noise_seed)
                envelope = math.sqrt((envelope + nr) ** 2 + ni * ni)
            level = envelope * gain * receive[j]
            value = 0.0 if level <= floor else 255.0 * (20.0 * math.log10(level) + range_db) / range_db
            image[i, j] = np.uint8(min(max(value, 0.0), 255.0))
