"""Labelled ultrasound frames for the landmark network, from the simulator's ground truth.

Each frame is one probe placement on one subject, drawn to cover what a scan and its failures
show (the fractions are the defaults of :class:`FrameMix`):

- **on the artery** (55 %): transverse over the CCA anywhere from just above the clavicle to
  20 mm past the bifurcation, up to ±12 mm across it, 0.8–6 N, small roll, yaw and tilt;
- **beside it** (30 %): 16–40 mm across the CCA to either side, so the image shows the IJV,
  the thyroid, the trachea or muscle, and the CCA at most at an edge or not at all;
- **poor contact** (15 %): placed as "on the artery" but lifted off the skin, touching lightly
  (0.05–0.4 N) or rolled 8–20°, so part or all of the array is out of contact;
- **near the bifurcation** (0 % by default; the bifurcation heads' extra frames): as "on the
  artery" but within ``NEAR_BIFURCATION_M`` of the bifurcation along the CCA, both sides.

A frame's time is random in [0, 30] s, so pulsation, breathing and head motion vary.

Labels (``ultradp.sim.truth``): ``present`` when the CCA's centre is in the image
(``FrameTruth.cca_in_image``: in the image's width and depth, at most 10 mm past the
bifurcation) **and** the array couples sound at its column (coupling ≥ 0.5, as
``ultrasound.column_coupling``): an artery under a lifted element is not visible. ``column``
is the centre's image column (NaN when absent). ``bifurcation`` when the tissue map shows two
separate arterial lumens (``FrameTruth.bifurcation_in_view``) and the array couples sound over
the arterial columns (mean coupling ≥ 0.5); ``offset`` is the plane's signed distance along the
CCA to the bifurcation (m; ``FrameTruth.bifurcation_offset_m``), whatever the image shows.

Frames are written to a zarr group (``ultradp.landmark-frames/2``): ``image`` (N × H × W
uint8), ``present``, ``column``, ``bifurcation``, ``offset``, ``coupling``, ``force_n``,
``contact_fraction``, ``kind`` (0 on, 1 beside, 2 poor, 3 near the bifurcation) and ``subject``
(index into the ``subjects`` attribute).
"""

from __future__ import annotations

import hashlib
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

import numpy as np
import zarr

from ultradp.geometry import rot_y, rot_z
from ultradp.sim.population import load_population
from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.subject import Subject
from ultradp.sim.truth import frame_truth
from ultradp.sim.ultrasound import ARTERY, UltrasoundConfig, column_coupling

SCHEMA = "ultradp.landmark-frames/2"  # /1 had no bifurcation labels
KINDS = ("on", "beside", "poor", "near")
VISIBLE_COUPLING = 0.5
NEAR_BIFURCATION_M = 0.025  # "near the bifurcation" frames lie this far below to this far past it


@dataclass(frozen=True)
class FrameMix:
    on: float = 0.55
    beside: float = 0.30
    poor: float = 0.15
    near: float = 0.0

    def probabilities(self) -> list[float]:
        """The kinds' probabilities (a mix without "near" frames draws exactly as before it existed)."""
        return [self.on, self.beside, self.poor] + ([self.near] if self.near else [])


@dataclass(frozen=True)
class FrameSet:
    """Which frames: ``subjects`` subjects of ``population`` from index ``first``, ``per_subject`` each."""

    population: str
    first: int
    subjects: int
    per_subject: int
    seed: int
    size_px: int = 128
    mix: FrameMix = FrameMix()


def _force_pose(scene: Scene, base: np.ndarray, force_n: float) -> np.ndarray:
    """``base`` moved along its +z until the tissue pushes back with ``force_n`` (bisection)."""
    zero = np.zeros(3)
    lo, hi = -0.01, 0.02
    pose = base.copy()
    for _ in range(28):
        mid = 0.5 * (lo + hi)
        pose[:3, 3] = base[:3, 3] + base[:3, 2] * mid
        fz = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero).wrench_probe[2]
        lo, hi = (mid, hi) if fz < force_n else (lo, mid)
    return pose


def _placement(scene: Scene, rng: np.random.Generator, kind: int) -> tuple[np.ndarray, float]:
    """A probe pose (4×4, world) and its target force (N; ≤ 0 means lifted by that many mm)."""
    s = scene.subject
    top = min(s.bifurcation_height_m + 0.02, s.neck_length_m - 0.008)
    roll = float(np.clip(rng.normal(0.0, np.radians(3.0)), -np.radians(8), np.radians(8)))
    if kind == 1:
        along = rng.uniform(0.0, s.neck_length_m - 0.01)
        lateral = rng.choice([-1.0, 1.0]) * rng.uniform(0.016, 0.040)
    elif kind == 3:
        bifurcation = scene.anatomy.bifurcation_s_m
        along = rng.uniform(bifurcation - NEAR_BIFURCATION_M, min(bifurcation + NEAR_BIFURCATION_M, top))
        lateral = rng.uniform(-0.012, 0.012)
    else:
        along = rng.uniform(-0.005, top)
        lateral = rng.uniform(-0.012, 0.012)
    force = rng.uniform(0.8, 6.0)
    if kind == 2:
        mode = rng.integers(3)
        if mode == 0:
            force = -rng.uniform(0.5, 4.0)
        elif mode == 1:
            force = rng.uniform(0.05, 0.4)
        else:
            roll = rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(8.0, 20.0))
            force = rng.uniform(1.0, 4.0)
    base = scene.probe_pose_over_artery(along, 0.0, lateral_m=lateral, roll_rad=roll)
    base[:3, :3] = base[:3, :3] @ rot_z(rng.uniform(-0.17, 0.17)) @ rot_y(rng.uniform(-0.10, 0.10))
    return base, force


def subject_frames(subject: Subject, n: int, seed: int, size_px: int = 128, mix: FrameMix = FrameMix()) -> dict:
    """``n`` labelled frames of one subject (arrays keyed as the store's)."""
    config = SceneConfig(ultrasound=UltrasoundConfig(width_px=size_px, height_px=size_px))
    scene = Scene(subject, seed=seed, config=config)
    rng = np.random.default_rng(np.random.SeedSequence([0x1A4D, seed]))
    cfg = config.ultrasound
    zero = np.zeros(3)
    out = {
        k: []
        for k in (
            "image",
            "present",
            "column",
            "bifurcation",
            "offset",
            "coupling",
            "force_n",
            "contact_fraction",
            "kind",
        )
    }
    p = mix.probabilities()
    kinds = rng.choice(len(p), size=n, p=p)
    for kind in kinds:
        base, force = _placement(scene, rng, int(kind))
        if force > 0:
            pose = _force_pose(scene, base, force)
        else:
            pose = base.copy()
            pose[:3, 3] -= base[:3, 2] * (-force * 1e-3)
        contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero)
        t = float(rng.uniform(0.0, 30.0))
        labels = np.empty((cfg.height_px, cfg.width_px), dtype=np.int8)
        image = scene.ultrasound.render(pose, contact, t, labels)
        truth = frame_truth(scene.anatomy, scene.motion, scene.neck, pose, contact, t, labels, cfg)
        coupling = column_coupling(contact, cfg.width_px)
        at = float(coupling[int(round(truth.cca_column))]) if truth.cca_in_image else 0.0
        present = truth.cca_in_image and at >= VISIBLE_COUPLING
        arterial = np.any(labels == ARTERY, axis=0)
        bifurcation = truth.bifurcation_in_view and float(coupling[arterial].mean()) >= VISIBLE_COUPLING
        out["image"].append(image)
        out["present"].append(present)
        out["column"].append(truth.cca_column if present else np.nan)
        out["bifurcation"].append(bifurcation)
        out["offset"].append(truth.bifurcation_offset_m)
        out["coupling"].append(at)
        out["force_n"].append(float(contact.wrench_probe[2]))
        out["contact_fraction"].append(contact.contact_fraction)
        out["kind"].append(int(kind))
    scene.close()
    dtypes = {"image": np.uint8, "present": bool, "bifurcation": bool, "kind": np.int8}
    return {k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in out.items()}


def _job(args: tuple[dict, int, int, int, FrameMix]) -> dict:
    document, n, seed, size_px, mix = args
    return subject_frames(Subject.from_dict(document), n, seed, size_px, mix)


def generate_frames(frame_set: FrameSet, out: Path, workers: int = 2, overwrite: bool = False) -> zarr.Group:
    """Write the frame set to ``out`` (a zarr group); deterministic for the set's seed."""
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; pass overwrite to replace it")
    population = load_population(frame_set.population)
    wanted = frame_set.first + frame_set.subjects
    if wanted > population.size and any(d.dist == "stratified" for d in population.fields.values()):
        raise ValueError(  # its strata are cut for its size: more subjects would be other subjects
            f"population {population.name} is stratified over {population.size} subjects; a frame set of "
            f"subjects {frame_set.first}–{wanted - 1} needs more"
        )
    subjects = frame_subjects(frame_set)
    jobs = [
        (s.model_dump(), frame_set.per_subject, frame_set.seed * 100_000 + i, frame_set.size_px, frame_set.mix)
        for i, s in enumerate(subjects)
    ]
    group = zarr.open_group(str(out), mode="w")
    group.attrs.put(
        {
            "schema": SCHEMA,
            "frame_set": frame_set_key(frame_set),
            "subjects": [s.id for s in subjects],
            "complete": False,
        }
    )
    arrays = None
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for index, frames in enumerate(pool.map(_job, jobs)):
            frames["subject"] = np.full(len(frames["kind"]), index, dtype=np.int16)
            if arrays is None:
                arrays = {
                    k: group.create_array(k, shape=(0, *v.shape[1:]), chunks=(256, *v.shape[1:]), dtype=v.dtype)
                    for k, v in frames.items()
                }
            for k, v in frames.items():
                start = arrays[k].shape[0]
                arrays[k].resize((start + len(v), *v.shape[1:]))
                arrays[k][start:] = v
    group.attrs.update({"complete": True})
    return group


def open_frames(path: Path) -> dict[str, np.ndarray]:
    """A complete frame set, in memory."""
    group = zarr.open_group(str(path), mode="r")
    if group.attrs.get("schema") != SCHEMA:
        raise ValueError(f"{path} holds something else (schema {group.attrs.get('schema')!r}, expected {SCHEMA!r})")
    if not group.attrs.get("complete"):
        raise ValueError(f"the frame set at {path} is incomplete (its writer stopped); generate it again")
    return {
        k: group[k][:] for k in ("image", "present", "column", "bifurcation", "offset", "subject", "kind", "force_n")
    }


@cache
def frame_subjects(frame_set: FrameSet) -> list[Subject]:
    """The subjects whose frames the set holds (beyond a population's size, more of its draws; cached
    per frame set, as its key and its frames both need them)."""
    population = load_population(frame_set.population)
    population = population.model_copy(update={"size": max(population.size, frame_set.first + frame_set.subjects)})
    return [population.sample(frame_set.first + i) for i in range(frame_set.subjects)]


def frame_set_key(frame_set: FrameSet) -> dict:
    """The frame set as a JSON-able document (its cache key), with the sha256 of its subjects'
    documents: frames of a population redrawn since (docs/decisions.md, 65) are made again."""
    documents = "".join(s.model_dump_json() for s in frame_subjects(frame_set))
    return {
        **frame_set.__dict__,
        "mix": asdict(frame_set.mix),
        "subjects_sha256": hashlib.sha256(documents.encode()).hexdigest(),
    }
