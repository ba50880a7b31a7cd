"""The B-mode simulator and the anatomy behind it."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from bmode_reference import CASES, render_case

from ultradp.eval.metrics import ssim
from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.subject import Subject
from ultradp.sim.truth import arterial_lumens
from ultradp.sim.ultrasound import ARTERY, VEIN, WALL, UltrasoundConfig, _decibels

ZERO = np.zeros(3)


@pytest.fixture(scope="module")
def scene(subject):
    return Scene(subject, seed=None, config=SceneConfig(breathing=False))


def _image(scene, pose, t=0.0):
    scene_contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], ZERO, ZERO)
    labels = np.empty((128, 128), np.int8)
    image = scene.ultrasound.render(pose, scene_contact, t, labels)
    return image, labels, scene_contact


def _centroid(labels, label=ARTERY):
    rows, cols = np.nonzero(labels == label)
    return rows.mean(), cols.mean(), len(rows)


def test_a_probe_centred_over_the_cca_sees_it_centred(scene):
    for s in (0.02, 0.05):
        image, labels, _ = _image(scene, scene.probe_pose_over_artery(s, 0.0025))
        _, column, area = _centroid(labels)
        assert area > 100
        assert abs(column - 63.5) <= 2.0
        core = cv2.erode((labels == ARTERY).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert image[core].mean() < 25 < 60 < image.mean()  # the lumen is dark, the tissue is not


def test_moving_the_probe_along_y_shifts_the_artery_by_minus_dy_over_a(scene):
    a = scene.config.ultrasound.lateral_spacing_m
    _, base, _ = _centroid(_image(scene, scene.probe_pose_over_artery(0.04, 0.0025))[1])
    for dy in (0.003, -0.006):
        _, moved, _ = _centroid(_image(scene, scene.probe_pose_over_artery(0.04, 0.0025, lateral_m=dy))[1])
        assert moved - base == pytest.approx(-dy / a, rel=0.10)


def test_the_bifurcation_comes_into_view_at_the_subjects_height(scene, subject):
    heights = np.arange(0.03, 0.105, 0.001)
    seen = [
        scene.ground_truth(_image(scene, scene.probe_pose_over_artery(s, 0.002))[1]).bifurcation_in_view
        for s in heights
    ]
    first = heights[int(np.argmax(seen))]
    assert any(seen) and not seen[0]
    assert abs(first - subject.bifurcation_height_m) <= 0.005


def test_lumens_are_4_connected_arterial_regions_of_at_least_six_pixels():
    labels = np.zeros((128, 128), np.int8)
    assert arterial_lumens(labels) == 0
    labels[40:50, 30:40] = ARTERY  # one lumen of 100 px
    labels[60:62, 30:32] = ARTERY  # a 4 px speck: not a lumen
    labels[10:20, 90:100] = WALL  # tissue of another kind
    assert arterial_lumens(labels) == 1
    labels[60:62, 32:34] = ARTERY  # the speck grows to 8 px
    assert arterial_lumens(labels) == 2
    labels[50, 40] = ARTERY  # touches the first lumen at a corner only: a lone pixel
    labels[51:54, 41:43] = ARTERY  # and a 6 px region touching that pixel at a corner
    assert arterial_lumens(labels) == 3
    labels[49:51, 40] = ARTERY  # now edge to edge: the first lumen, the pixel and the region are one
    labels[50, 41] = ARTERY
    assert arterial_lumens(labels) == 2


def _pressed(scene, s_m, force_n):
    lo, hi = 0.0, 0.02
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        pose = scene.probe_pose_over_artery(s_m, mid)
        fz = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], ZERO, ZERO).wrench_probe[2]
        lo, hi = (mid, hi) if fz < force_n else (lo, mid)
    return pose


def test_the_vein_collapses_under_pressure_and_the_artery_does_not(scene):
    areas = {}
    for force in (1.0, 4.0):
        _, labels, contact = _image(scene, _pressed(scene, 0.03, force), t=0.0)  # matched cardiac phase
        areas[force] = ((labels == VEIN).sum(), (labels == ARTERY).sum(), contact.wrench_probe[2])
    (vein_1, artery_1, f1), (vein_4, artery_4, f4) = areas[1.0], areas[4.0]
    assert f1 == pytest.approx(1.0, abs=0.01) and f4 == pytest.approx(4.0, abs=0.01)
    assert vein_1 > 30 and vein_4 <= 0.5 * vein_1
    assert artery_4 == pytest.approx(artery_1, rel=0.15)


def test_lifting_the_probe_blanks_the_image(scene):
    image, _, contact = _image(scene, scene.probe_pose_over_artery(0.04, -0.003))
    assert contact.contact_fraction == 0.0
    assert image.max() == 0


def test_columns_out_of_contact_are_black(scene):
    image, _, contact = _image(scene, scene.probe_pose_over_artery(0.04, 0.0025, roll_rad=np.radians(10)))
    lost = ~contact.element_contact
    assert 0 < lost.sum() < len(lost)
    columns = np.arange(128) * len(lost) // 128
    dark = image[:, lost[columns] & (contact.element_coupling[columns] == 0)]
    assert dark.size and dark.max() == 0
    assert image[:, ~lost[columns]].mean() > 40


def test_speckle_is_coherent_and_anatomy_tells_subjects_apart(scene, subject):
    pose = scene.probe_pose_over_artery(0.04, 0.0025)
    near = pose.copy()
    near[:3, 3] += pose[:3, 0] * 0.0001  # 0.1 mm along the neck
    assert ssim(_image(scene, pose)[0], _image(scene, near)[0]) > 0.9
    other = Subject.from_dict(
        {
            **subject.model_dump(),
            "id": "other",
            "cca_depth_m": 0.024,
            "cca_diameter_m": 0.0075,
            "bmi": 30.0,
            "neck_circumference_m": 0.37,
            "lateral_offset_m": -0.008,
        }
    )
    plain = SceneConfig(breathing=False, ultrasound=UltrasoundConfig(speckle=False))
    a, b = Scene(subject, seed=None, config=plain), Scene(other, seed=None, config=plain)
    place = a.neck.probe_pose(0.04, a.scan_line_angle_rad, 0.0025)
    place_b = b.neck.probe_pose(0.04, b.scan_line_angle_rad, 0.0025)
    assert ssim(_image(a, place)[0], _image(b, place_b)[0]) < 0.75


def test_one_seed_gives_identical_images(subject):
    frames = []
    for _ in range(2):
        scene = Scene(subject, seed=5)
        pose = scene.probe_pose_over_artery(0.04, 0.0025)
        frames.append([_image(scene, pose, t)[0] for t in (0.0, 0.1, 0.2)])
    for a, b in zip(*frames, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(frames[0][0], frames[0][1])  # the electronic noise changes per frame


def test_the_artery_pulsates_seven_percent(scene, subject):
    pose = scene.probe_pose_over_artery(0.03, 0.002)
    period = 1.0 / subject.heart_rate_hz
    areas = [(_image(scene, pose, t)[1] == ARTERY).sum() for t in np.linspace(0, period, 12, endpoint=False)]
    swing = np.sqrt(max(areas) / min(areas)) - 1.0  # diameter ratio from the area ratio
    assert 0.04 < swing < 0.10


@pytest.mark.parametrize("case", sorted(CASES))
def test_frames_are_those_of_the_per_pixel_kernel_within_the_stated_tolerance(case):
    """The fast kernels (docs/ultrasound.md, "Speed") change a frame only where the neck's
    depth table moves a tissue boundary across a pixel centre (a label) or float32 rounds an
    echo across a grey level: against the frames of the per-pixel kernel
    (tests/bmode_reference.py), at most 1 pixel in 2,000 of the tissue map differs, no grey
    level moves by more than 1 beyond the point-spread function's reach of a changed label,
    and 99.9 % of the image's pixels are unchanged."""
    reference = np.load(Path(__file__).parent / "data" / "bmode_reference.npz")
    image, labels = render_case(case)
    assert image.max() > 0
    changed = labels != reference[f"{case}/labels"]
    assert changed.mean() <= 1 / 2000
    rows, cols = image.shape  # the PSF's reach: ±5 rows and ±10 columns at 128 × 128
    psf = np.ones((2 * (rows // 24) + 1, 2 * (cols // 12) + 1), np.uint8)
    reach = cv2.dilate(changed.astype(np.uint8), psf).astype(bool)
    difference = np.abs(image.astype(int) - reference[f"{case}/image"])
    assert difference[~reach].max(initial=0) <= 1
    assert (difference == 0).mean() >= 0.999


def test_the_compression_logarithm_from_the_floats_bits_is_log10_to_a_billionth_of_a_grey_level():
    """_decibels (docs/ultrasound.md, "Speed") against numpy's log10, over every binade a
    level can take, the mantissas on either side of √2 and the powers of two themselves."""
    rng = np.random.default_rng(0)
    root2 = np.sqrt(2.0)
    mantissas = np.r_[rng.uniform(1.0, 2.0, 400), 1.0, root2, np.nextafter(root2, 3.0), np.nextafter(2.0, 0.0)]
    exponents = np.arange(-1000, 1001, 7)
    level = (mantissas[None, :] * np.ldexp(1.0, exponents)[:, None]).ravel()
    db = np.empty_like(level)
    _decibels(level, np.empty(level.shape, np.int64), db)
    expected = 20.0 * np.log10(level)
    grey_levels = np.abs(db - expected) * 255.0 / UltrasoundConfig().dynamic_range_db
    assert grey_levels.max() < 1e-9
