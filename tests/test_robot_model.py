"""Pinocchio (the controller's model) and MuJoCo (the simulator) agree on the robot."""

import mujoco
import numpy as np
import pytest

from ultradp.control.robot_model import IKError
from ultradp.geometry import transform

CONFIGURATIONS = 25


@pytest.fixture(scope="module")
def random_states(robot):
    rng = np.random.default_rng(1234)
    return [(rng.uniform(robot.q_lower, robot.q_upper), rng.normal(0.0, 1.5, robot.nq)) for _ in range(CONFIGURATIONS)]


def _mujoco_at(scene, q, v):
    m, d = scene.model, scene.data
    d.qpos[scene.qpos_adr], d.qvel[scene.dof_adr] = q, v
    mujoco.mj_forward(m, d)
    return m, d


def test_probe_face_pose_agrees(ideal_scene, robot, random_states):
    for q, v in random_states:
        _mujoco_at(ideal_scene, q, v)
        np.testing.assert_allclose(ideal_scene.probe_transform(), robot.frame_pose(q), atol=1e-10)


def test_probe_face_jacobian_agrees(ideal_scene, robot, random_states):
    for q, v in random_states:
        m, d = _mujoco_at(ideal_scene, q, v)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, ideal_scene.face_site)
        np.testing.assert_allclose(np.vstack([jp, jr]), robot.face_jacobian(q), atol=1e-10)


def test_mass_matrix_agrees_including_armature(ideal_scene, robot, random_states):
    for q, v in random_states:
        m, d = _mujoco_at(ideal_scene, q, v)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(M, robot.mass_matrix(q), atol=1e-10)
        assert np.all(np.diag(M) > 0.1)  # the armature is in both


def test_gravity_and_coriolis_agree(ideal_scene, robot, random_states):
    for q, v in random_states:
        _, d = _mujoco_at(ideal_scene, q, np.zeros_like(v))
        gravity = d.qfrc_bias.copy()
        np.testing.assert_allclose(gravity, robot.gravity(q), atol=1e-9)
        _, d = _mujoco_at(ideal_scene, q, v)
        np.testing.assert_allclose(d.qfrc_bias, robot.nonlinear_effects(q, v), atol=1e-9)
        np.testing.assert_allclose(d.qfrc_bias - gravity, robot.coriolis_matrix(q, v) @ v, atol=1e-9)


def test_probe_face_axes_follow_the_brief(ideal_scene, robot, subject):
    """+z of the face frame is the beam: along the flange axis, the face beyond the flange."""
    from ultradp.robot_description import FLANGE_LINK

    q = robot.inverse_kinematics(ideal_scene.neck.probe_pose(0.05, ideal_scene.scan_line_angle_rad)).q
    face, flange = robot.frame_pose(q), robot.frame_pose(q, FLANGE_LINK)
    beam = face[:3, 2]
    np.testing.assert_allclose(beam, flange[:3, 2], atol=1e-12)
    assert (face[:3, 3] - flange[:3, 3]) @ beam > 0.15  # the face is beyond the flange along +z


def test_inverse_kinematics_reaches_the_scan_line(ideal_scene, robot):
    for height in np.linspace(0.0, ideal_scene.subject.neck_length_m, 4):
        target = ideal_scene.neck.probe_pose(height, ideal_scene.scan_line_angle_rad, 0.002)
        result = robot.inverse_kinematics(target)
        assert result.position_error_m < 1e-5
        assert np.all(result.q >= robot.q_lower) and np.all(result.q <= robot.q_upper)


def test_inverse_kinematics_refuses_an_unreachable_target(robot):
    with pytest.raises(IKError, match="did not converge"):
        robot.inverse_kinematics(transform(np.eye(3), np.array([1.5, 0.0, 0.3])))
