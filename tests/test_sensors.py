"""The F/T driver, the probe pose and the wrist RGB-D camera."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.conftest import place_probe
from ultradp.control.joint_hold import JointHold
from ultradp.geometry import matrix_from_rot6d
from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.sensors import CameraConfig, ForceTorqueConfig


def _ft(**values) -> ForceTorqueConfig:
    return ForceTorqueConfig.ideal().model_copy(update=values)


def _hold_and_record(scene, robot, q, steps):
    """Step with the robot holding ``q``; pairs (reading, contact wrench applied that step)."""
    hold = JointHold(robot, q)
    readings, applied = [], []
    for _ in range(steps):
        applied.append(scene.contact.wrench_probe.copy())
        state = scene.joint_state()
        scene.step(hold.torque(state.q, state.dq))
        readings.append(scene.wrench_reading.copy())
    return np.array(readings), np.array(applied)


def test_ideal_reading_equals_the_applied_contact_wrench(ideal_scene, robot):
    """While the tissue pushes the arm back (accelerating the probe), the driver's
    gravity and inertia compensation recovers exactly the contact wrench."""
    place_probe(ideal_scene, robot, 0.04, 0.004)
    q = ideal_scene.joint_state().q
    readings, applied = _hold_and_record(ideal_scene, robot, q, 300)
    assert np.abs(np.diff(applied[:, 2])).max() > 1e-3  # the contact really changes
    np.testing.assert_allclose(readings, applied, atol=1e-8)


def test_reading_is_zero_in_free_air_in_any_orientation(ideal_scene, robot):
    rng = np.random.default_rng(5)
    checked = 0
    while checked < 5:
        q = rng.uniform(robot.q_lower * 0.6, robot.q_upper * 0.6)
        ideal_scene.reset(q)
        if ideal_scene.contact.contact_fraction > 0 or ideal_scene.robot_contacts:
            continue
        checked += 1
        ideal_scene.step(robot.gravity(q) + rng.normal(0, 2.0, 7))  # accelerate the arm too
        raw = ideal_scene.data.sensordata[:3]
        assert np.linalg.norm(raw) > 1.0  # the probe's weight is on the sensor ...
        np.testing.assert_allclose(ideal_scene.wrench_reading, 0.0, atol=1e-8)  # ... and compensated


def test_noisy_reading_equals_the_applied_wrench_within_the_configured_noise(subject, robot):
    noise = ForceTorqueConfig.ideal().model_copy(update={"force_noise_n": 0.05, "torque_noise_nm": 0.001})
    scene = Scene(subject, seed=3, config=SceneConfig(force_torque=noise))
    place_probe(scene, robot, 0.05, 0.003)
    readings, applied = _hold_and_record(scene, robot, scene.joint_state().q, 2000)
    error = readings - applied
    std = error.std(axis=0)
    np.testing.assert_allclose(std[:3], noise.force_noise_n, rtol=0.1)
    np.testing.assert_allclose(std[3:], noise.torque_noise_nm, rtol=0.1)
    assert np.all(np.abs(error.mean(axis=0)[:3]) < 4 * noise.force_noise_n / np.sqrt(len(error)))


def test_bias_is_constant_and_drift_wanders(subject, robot):
    biased = Scene(subject, seed=4, config=SceneConfig(force_torque=_ft(force_bias_n=0.1, torque_bias_nm=0.001)))
    place_probe(biased, robot, 0.05, 0.003)
    readings, applied = _hold_and_record(biased, robot, biased.joint_state().q, 200)
    offset = readings - applied
    assert np.abs(offset[0, :3]).max() > 1e-3
    np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=1e-9)

    drifting = Scene(subject, seed=4, config=SceneConfig(force_torque=_ft(force_drift_n_per_sqrt_s=0.05)))
    place_probe(drifting, robot, 0.05, 0.003)
    readings, applied = _hold_and_record(drifting, robot, drifting.joint_state().q, 2000)
    offset = readings - applied
    assert np.abs(offset[-500:, :3]).mean() > np.abs(offset[:50, :3]).mean()


def test_probe_pose_is_the_nine_d_vector_of_the_face(ideal_scene, robot):
    target = place_probe(ideal_scene, robot, 0.06, 0.0)
    pose = ideal_scene.probe_pose()
    assert pose.shape == (9,)
    np.testing.assert_allclose(pose[:3], target[:3, 3], atol=1e-4)
    np.testing.assert_allclose(pose[3:6], target[:3, 0], atol=1e-4)  # first column of R
    np.testing.assert_allclose(pose[6:9], target[:3, 1], atol=1e-4)  # second column
    np.testing.assert_allclose(matrix_from_rot6d(pose[3:]), ideal_scene.probe_transform()[:3, :3], atol=1e-12)


def test_joint_state_reports_positions_velocities_and_torques(ideal_scene, robot):
    q = ideal_scene.joint_state().q
    tau = robot.gravity(q) + 0.5
    ideal_scene.step(tau)
    state = ideal_scene.joint_state()
    np.testing.assert_allclose(state.tau, tau)
    assert np.abs(state.dq).max() > 0


@pytest.mark.parametrize("height_m", [0.02, 0.07])
def test_depth_mask_removes_table_and_background(ideal_scene, robot, height_m):
    place_probe(ideal_scene, robot, height_m, 0.002)
    frame = ideal_scene.render_camera()
    seen = ideal_scene.camera.segmentation(ideal_scene.data)
    model = ideal_scene.model
    table, neck = model.geom("table").id, model.geom("neck").id
    assert (seen == table).mean() > 0.02 and (seen == -1).mean() > 0.02  # both are in view ...
    assert frame.mask[seen == table].mean() < 0.01  # ... and masked out
    assert frame.mask[seen == -1].mean() < 0.01
    assert frame.mask[seen == neck].mean() > 0.9  # the skin around the probe is kept
    rgbd = frame.masked_rgbd()
    assert rgbd.shape == (128, 128, 4) and rgbd.dtype == np.float32
    assert np.all(rgbd[~frame.mask] == 0.0)
    kept = rgbd[frame.mask]
    assert kept[:, 3].min() >= ideal_scene.camera.config.near_m and kept[:, :3].max() <= 1.0


def test_closing_one_camera_leaves_another_rendering(subject):
    first, second = Scene(subject, seed=0), Scene(subject, seed=0)
    first.render_camera()
    before = second.render_camera()  # the second camera's context is now the current one
    first.close()
    after = second.render_camera()
    assert after.rgb.max() > 0 and np.array_equal(after.rgb, before.rgb)
    second.close()


def test_camera_size_is_configurable(subject):
    scene = Scene(subject, seed=0, config=SceneConfig(camera=CameraConfig(width=96, height=64)))
    frame = scene.render_camera()
    assert frame.rgb.shape == (64, 96, 3) and frame.depth.shape == (64, 96)
    assert frame.rgb.std() > 5  # a real image, not a blank buffer
    scene.close()


def test_a_process_that_has_rendered_can_still_load_a_learned_policy():
    """Mesa's llvmpipe loads libLLVM with the first GL context; Triton (imported by torchvision)
    loaded after it crashed the process (SIGSEGV) until the camera loads Triton first."""
    code = textwrap.dedent("""
        from ultradp.sim.env import EnvConfig, ScanEnv
        from ultradp.sim.subject import load_subject
        assert ScanEnv(load_subject("default"), EnvConfig()).reset(0).rgbd.any()  # a rendered frame
        import torchvision  # noqa: F401
        from ultradp.policies.registry import make_policy
        make_policy("bc")
        print("loaded")
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and "loaded" in result.stdout, (result.returncode, result.stderr[-2000:])
