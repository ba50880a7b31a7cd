"""The elastic bed: stiffness, stiffening, and which array elements touch the skin."""

import numpy as np
import pytest

from tests.conftest import place_probe

ZERO = np.zeros(3)


def _contact(scene, height_m, indentation_m, roll_rad=0.0, lin_vel=ZERO):
    pose = scene.neck.probe_pose(height_m, scene.scan_line_angle_rad, indentation_m, roll_rad=roll_rad)
    return scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], lin_vel, ZERO), pose


def _indentation_for_force(scene, force_n, roll_rad=0.0, height_m=0.05):
    lo, hi = 0.0, 0.02
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        contact, _ = _contact(scene, height_m, mid, roll_rad)
        lo, hi = (mid, hi) if contact.wrench_probe[2] < force_n else (lo, mid)
    return mid, contact


@pytest.mark.parametrize("height_m", [0.02, 0.05, 0.09])
@pytest.mark.parametrize("roll_rad", [0.0, np.radians(4.0)])
def test_force_over_indentation_matches_the_document(ideal_scene, robot, subject, height_m, roll_rad):
    """At three postures of the robot and two tilts, F/δ is within ±20 % of the stiffness."""
    indentation = 0.003
    place_probe(ideal_scene, robot, height_m, indentation, roll_rad)
    ratio = ideal_scene.true_contact_force_n() / indentation / subject.tissue_stiffness_n_per_m
    assert 0.8 <= ratio <= 1.2, ratio
    assert ideal_scene.contact.contact_fraction == 1.0


def test_stiffens_beyond_five_millimetres(ideal_scene):
    def incremental(d):
        f1 = _contact(ideal_scene, 0.05, d)[0].wrench_probe[2]
        f2 = _contact(ideal_scene, 0.05, d + 1e-4)[0].wrench_probe[2]
        return (f2 - f1) / 1e-4

    k2, k4, k7, k9 = (incremental(d) for d in (0.002, 0.004, 0.007, 0.009))
    assert k4 == pytest.approx(k2, rel=0.05)  # linear below the onset
    assert k7 > 1.5 * k2
    assert k9 > k7 * 1.3


def test_three_newtons_put_the_whole_array_in_contact(ideal_scene):
    _, contact = _indentation_for_force(ideal_scene, 3.0)
    assert contact.contact_fraction == 1.0


def test_a_light_touch_loses_the_edges(ideal_scene):
    _, contact = _indentation_for_force(ideal_scene, 0.5)
    assert contact.contact_fraction < 1.0
    assert not contact.element_contact[0] and not contact.element_contact[-1]
    assert contact.element_contact[len(contact.element_contact) // 2]


def test_a_ten_degree_roll_loses_one_edge(ideal_scene):
    _, contact = _indentation_for_force(ideal_scene, 3.0, roll_rad=np.radians(10.0))
    assert contact.contact_fraction < 1.0
    assert contact.element_contact[0] != contact.element_contact[-1]


def test_no_force_above_the_skin(ideal_scene):
    contact, _ = _contact(ideal_scene, 0.05, -0.002)
    assert contact.contact_fraction == 0.0
    np.testing.assert_array_equal(contact.wrench_probe, np.zeros(6))


def test_damping_resists_motion_and_never_pulls(ideal_scene):
    static, pose = _contact(ideal_scene, 0.05, 0.002)
    beam = pose[:3, 2]
    pressing, _ = _contact(ideal_scene, 0.05, 0.002, lin_vel=0.01 * beam)
    leaving, _ = _contact(ideal_scene, 0.05, 0.002, lin_vel=-0.01 * beam)
    fast_leaving, _ = _contact(ideal_scene, 0.05, 0.0002, lin_vel=-5.0 * beam)
    assert pressing.wrench_probe[2] > static.wrench_probe[2] > leaving.wrench_probe[2]
    assert fast_leaving.wrench_probe[2] >= 0.0


def test_sliding_meets_gel_friction(ideal_scene):
    static, pose = _contact(ideal_scene, 0.05, 0.003)
    sliding, _ = _contact(ideal_scene, 0.05, 0.003, lin_vel=0.02 * pose[:3, 0])
    assert sliding.wrench_probe[0] > 0.0  # the probe drags the skin along +x
    assert abs(sliding.wrench_probe[0]) < 0.15 * sliding.wrench_probe[2]
    assert abs(static.wrench_probe[0]) < 1e-3


def test_wrenches_on_probe_and_subject_are_equal_and_opposite(ideal_scene):
    contact, pose = _contact(ideal_scene, 0.05, 0.003, roll_rad=0.05)
    R = pose[:3, :3]
    np.testing.assert_allclose(R @ contact.wrench_probe[:3], -contact.force_on_probe_world, atol=1e-12)
    np.testing.assert_allclose(R @ contact.wrench_probe[3:], -contact.torque_on_probe_world, atol=1e-12)
