"""The scene: the subject's body from its document, placement by seed, reported contacts."""

import copy

import mujoco
import numpy as np
import pytest

from tests.conftest import place_probe
from ultradp.control.joint_hold import JointHold
from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.sensors import ForceTorqueConfig


def test_neck_perimeter_and_length_follow_the_document(ideal_scene, subject):
    neck = ideal_scene.neck
    theta = np.linspace(-np.pi, np.pi, 4000, endpoint=False)
    mid = subject.neck_length_m / 2
    points = np.array([neck.surface_point(mid, t)[0] for t in theta])
    perimeter = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1).sum()
    assert perimeter == pytest.approx(subject.neck_circumference_m, rel=0.01)
    base, _ = neck.surface_point(0.0, 0.0)
    top, _ = neck.surface_point(subject.neck_length_m, 0.0)
    axis = ideal_scene.world_from_subject[:3, 0]
    assert (top - base) @ axis == pytest.approx(subject.neck_length_m, abs=1e-9)


def test_anterolateral_neck_is_flatter_than_a_cylinder(ideal_scene, subject):
    """Over the probe's 38 mm the skin deviates from a chord by less than a cylinder of the
    same circumference would (r − √(r² − 19²) ≈ 3.3 mm for a 34 cm neck)."""
    neck = ideal_scene.neck
    centre, normal = neck.surface_point(0.05, ideal_scene.scan_line_angle_rad)
    offsets = np.linspace(-0.019, 0.019, 39)
    pose = neck.probe_pose(0.05, ideal_scene.scan_line_angle_rad)
    chord = centre + offsets[:, None] * pose[:3, 1]
    depth, _ = neck.signed_distance(chord)
    r = subject.neck_circumference_m / (2 * np.pi)
    cylinder_sagitta = r - np.sqrt(r**2 - 0.019**2)
    assert 0.0003 < depth.max() < 0.5 * cylinder_sagitta


def test_nearest_surface_point_and_normal(ideal_scene):
    """A point moved off the skin along the normal has that skin point as its nearest."""
    neck = ideal_scene.neck
    rng = np.random.default_rng(0)
    on_skin = [neck.surface_point(x, t) for x, t in rng.uniform([0.01, -2.5], [0.1, 2.5], (30, 2))]
    surface_points = np.array([p for p, _ in on_skin])
    normals = np.array([n for _, n in on_skin])
    offsets = rng.uniform(-0.01, 0.01, 30)
    nearest, found_normals, distance = neck.nearest(surface_points + offsets[:, None] * normals)
    np.testing.assert_allclose(distance, offsets, atol=2e-5)
    np.testing.assert_allclose(nearest, surface_points, atol=5e-5)
    np.testing.assert_allclose(found_normals, normals, atol=2e-3)


def test_two_scenes_from_one_seed_are_identical(subject, robot):
    a, b = Scene(subject, seed=11), Scene(subject, seed=11)
    assert a.placement == b.placement
    np.testing.assert_array_equal(a.world_from_subject, b.world_from_subject)
    np.testing.assert_array_equal(a.model.geom_pos, b.model.geom_pos)
    np.testing.assert_array_equal(a.model.mesh_vert, b.model.mesh_vert)
    for scene in (a, b):
        place_probe(scene, robot, 0.04, 0.002)
        hold = JointHold(robot, scene.joint_state().q)
        for _ in range(200):
            state = scene.joint_state()
            scene.step(hold.torque(state.q, state.dq))
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.wrench_reading, b.wrench_reading)  # same sensor noise too


def test_the_compiled_step_is_mujocos_step_with_the_tissue_wrench_applied(subject, robot):
    """The one compiled call (scene._physics_step) against MuJoCo's own Python bindings on a copy
    of the state: the same torques and tissue wrench applied, mj_step2, the subject moved as
    breathing has it, mj_step1; then the tissue contact of the new state."""
    scene = Scene(subject, seed=4)
    place_probe(scene, robot, 0.04, 0.002)
    hold = JointHold(robot, scene.joint_state().q)
    for _ in range(150):
        state = scene.joint_state()
        tau = hold.torque(state.q, state.dq)
        twin = copy.copy(scene.data)
        twin.xfrc_applied[:] = 0.0
        c = scene.contact
        lever = twin.site_xpos[scene.face_site] - twin.xipos[scene.probe_body]
        twin.xfrc_applied[scene.probe_body] = np.r_[
            c.force_on_probe_world, c.torque_on_probe_world + np.cross(lever, c.force_on_probe_world)
        ]
        twin.ctrl[:] = tau
        scene.step(tau)
        mujoco.mj_step2(scene.model, twin)
        twin.mocap_pos[:] = scene.data.mocap_pos  # the breathing subject where the scene put it
        mujoco.mj_step1(scene.model, twin)
        np.testing.assert_allclose(twin.qpos, scene.data.qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(twin.qvel, scene.data.qvel, rtol=0, atol=1e-9)
        assert twin.time == scene.data.time
        face = scene.probe_transform()
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(scene.model, twin, mujoco.mjtObj.mjOBJ_SITE, scene.face_site, velocity, 0)
        expected = scene.tissue.evaluate(face[:3, 3], face[:3, :3], velocity[3:], velocity[:3], scene.skin_velocity)
        np.testing.assert_allclose(scene.contact.wrench_probe, expected.wrench_probe, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(scene.contact.element_coupling, expected.element_coupling)
    assert scene.contact.contact_fraction > 0.5  # it stepped in contact


def test_two_seeds_place_the_subject_differently(subject):
    a, b = Scene(subject, seed=1), Scene(subject, seed=2)
    assert a.placement != b.placement
    moved = np.linalg.norm(a.world_from_subject[:3, 3] - b.world_from_subject[:3, 3])
    assert moved > 1e-3
    assert not np.array_equal(a.model.body("subject").pos, b.model.body("subject").pos)
    head_a, head_b = a.model.geom("head"), b.model.geom("head")
    assert not np.allclose(head_a.quat, head_b.quat)  # the head turn differs too


def test_the_subject_lies_on_the_table(subject):
    from ultradp.sim.scene import TABLE_TOP_Z_M

    scene = Scene(subject, seed=0, config=SceneConfig(breathing=False))
    torso = scene.model.geom("torso")
    bottom = scene.data.geom_xpos[torso.id][2] - scene.body.torso.semi_axes[2]
    assert bottom == pytest.approx(TABLE_TOP_Z_M, abs=1e-6)


def test_breathing_moves_the_neck_with_the_documented_amplitude_and_rate(subject, robot):
    scene = Scene(subject, seed=0)
    rest = scene._rest_pose[:3, 3].copy()
    q = scene.joint_state().q
    heights, velocities = [], []
    period_steps = int(round(1000 / subject.breathing_rate_hz))
    for _ in range(period_steps):
        scene.step(robot.gravity(q))
        heights.append((scene.world_from_subject[:3, 3] - rest) @ scene._rest_pose[:3, 2])
        velocities.append(scene.skin_velocity @ scene._rest_pose[:3, 2])
    heights = np.array(heights)
    assert heights.max() == pytest.approx(subject.breathing_amplitude_m, rel=0.01)
    assert heights.min() == pytest.approx(-subject.breathing_amplitude_m, rel=0.01)
    np.testing.assert_allclose(np.gradient(heights, 0.001)[1:-1], np.array(velocities)[1:-1], atol=1e-5)
    np.testing.assert_allclose(scene.model.body("subject").pos, rest)  # the model's rest pose is unchanged
    np.testing.assert_allclose(scene.data.mocap_pos[0], scene.world_from_subject[:3, 3])


def test_a_gentle_scan_posture_touches_nothing_but_the_skin(ideal_scene, robot):
    place_probe(ideal_scene, robot, 0.03, 0.003)
    assert ideal_scene.contact.contact_fraction == 1.0
    assert ideal_scene.robot_contacts == []
    assert ideal_scene.data.sensor("subject_contacts").data[0] == 0  # what compiled runs check


def test_a_robot_link_touching_the_subject_is_reported(subject, robot):
    scene = Scene(subject, seed=0, config=SceneConfig(force_torque=ForceTorqueConfig.ideal()))
    place_probe(scene, robot, 0.05, 0.035)  # far too deep: the probe housing enters the neck
    touching = [c for c in scene.robot_contacts if c.touches_subject]
    assert touching, "the housing inside the neck must be reported"
    assert {c.link for c in touching} <= {"probe", "wrist_camera", "tool_mount", "ft_sensor"}
    assert all(c.other in ("neck", "torso", "head") and c.depth_m > 0 for c in touching)
    assert scene.data.sensor("subject_contacts").data[0] > 0  # the compiled runs see them too


def test_a_link_touching_the_jaw_is_reported(subject, robot):
    scene = Scene(subject, seed=0, config=SceneConfig(force_torque=ForceTorqueConfig.ideal()))
    top = subject.neck_length_m + 0.02  # over the jaw: the head is in the way
    target = scene.neck.probe_pose(top, scene.scan_line_angle_rad, 0.0)
    scene.reset(robot.inverse_kinematics(target).q)
    assert any(c.other == "head" for c in scene.robot_contacts)
    assert scene.data.sensor("subject_contacts").data[0] > 0


def test_the_body_meshes_cover_the_simulated_geoms(subject):
    """What the 3D view draws is where the physics has the subject: every mesh vertex lies on
    its geom's surface (ellipsoids, box), the neck on the neck surface's own mesh."""
    from ultradp.sim.scene import Scene

    scene = Scene(subject, seed=5)
    try:
        meshes = scene.body_meshes()
        assert set(meshes) == {"torso", "neck", "head", "table"}
        m, d = scene.model, scene.data
        for name in ("torso", "head"):
            g = m.geom(name).id
            vertices, faces = meshes[name]
            local = (vertices - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)  # world → geom frame
            assert np.allclose(np.sum((local / m.geom_size[g]) ** 2, axis=1), 1.0)
            assert faces.max() < len(vertices) and faces.shape[1] == 3
        g = m.geom("table").id
        local = (meshes["table"][0] - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        assert np.allclose(np.abs(local), m.geom_size[g])
        neck, _ = meshes["neck"]
        assert np.allclose(
            neck.mean(axis=0),
            scene.world_from_subject[:3, :3] @ scene.neck.mesh()[0].mean(axis=0) + scene.world_from_subject[:3, 3],
        )
    finally:
        scene.close()
