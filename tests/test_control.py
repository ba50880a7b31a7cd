"""The hybrid force-impedance controller in the scan environment, under harsh conditions."""

import numpy as np
import pytest

from tests.conftest import harsh_env, hold_chunk, run_for
from ultradp.control.actions import chain_targets
from ultradp.control.controller import ControlMode
from ultradp.control.robot_model import READY_Q
from ultradp.geometry import rot_x, transform
from ultradp.sim.env import EnvState
from ultradp.sim.hand import HandConfig, hand_wrench


def _subject_with(subject, **fields):
    return type(subject).from_dict({**subject.model_dump(), **fields})


@pytest.mark.parametrize("stiffness", [500.0, 3000.0])
def test_force_regulation_and_a_gentle_first_contact(subject, stiffness):
    env = harsh_env(_subject_with(subject, tissue_stiffness_n_per_m=stiffness))
    env.reset(None)  # nominal placement: the probe starts exactly 30 mm above the skin
    traces = run_for(env, 9.0, hold_chunk(env, 3.0))
    true_fz, t = traces["true_fz_n"], traces["t"]
    assert traces["mode"][-1] == ControlMode.CONTACT
    assert true_fz.max() <= 3.0 + 2.0  # first contact never spikes
    first_contact = t[np.argmax(true_fz > 0.05)]
    assert first_contact > 2.0  # it descended 30 mm slowly (≤ 10 mm/s)
    steady = true_fz[t > t[-1] - 2.0]
    assert np.abs(steady - 3.0).max() <= 0.3, (steady.min(), steady.max())


def test_approach_descends_no_faster_than_ten_millimetres_per_second(subject):
    env = harsh_env(subject)
    env.reset(None)
    traces = run_for(env, 2.0, hold_chunk(env, 3.0))
    z = traces["pose_measured"][:, :3] @ env.controller.pose[:3, 2]  # along the beam
    speed = np.diff(z) / np.diff(traces["t"])
    assert traces["mode"][-1] == ControlMode.APPROACH
    assert speed[50:].mean() > 0.004 and speed.max() <= 0.010


def _in_contact(env, seconds=6.0, force=3.0):
    env.reset(None)
    run_for(env, seconds, hold_chunk(env, force))
    assert env.controller.mode == ControlMode.CONTACT


def test_a_lateral_step_settles_within_a_second(subject):
    env = harsh_env(subject)
    _in_contact(env)
    start = env.controller.pose.copy()
    lateral = start[:3, 1]  # the probe's +y, along the array
    step = start @ transform(np.eye(3), np.array([0.0, 0.005, 0.0]))
    scene, controller = env.scene, env.controller
    positions, forces, times = [], [], []
    for _ in range(1500):  # the controller alone, given a true step of its target
        state = scene.joint_state()
        scene.step(controller.update(state.q, state.dq, float(scene.wrench_reading[2]), step, 3.0))
        positions.append((controller.pose[:3, 3] - start[:3, 3]) @ lateral)
        forces.append(scene.true_contact_force_n())
        times.append(scene.time)
    y, fz, t = np.array(positions), np.array(forces), np.array(times) - times[0]
    assert y.max() <= 0.005 * 1.2  # overshoot ≤ 20 %
    outside = np.abs(y - 0.005) > 0.0005  # settled: within 10 % of the step
    assert t[np.nonzero(outside)[0][-1]] <= 1.0
    assert np.abs(fz - 3.0).max() <= 1.0


def test_data_collection_hand_drags_the_probe_along_the_neck(subject):
    env = harsh_env(subject, mode="data_collection")
    _in_contact(env, force=2.5)
    gains = env.controller.gains
    assert gains.translational_stiffness_n_per_m == 0 and gains.nullspace_damping_nm_s_per_rad == 0
    start = env.controller.pose.copy()
    traces = run_for(env, 5.0, hold_chunk(env, 2.5, (0.0005, 0.0, 0.0)))  # the hand wants 5 mm/s cranially
    moved = (env.controller.pose[:3, 3] - start[:3, 3]) @ start[:3, 0]
    assert moved >= 0.02
    assert np.abs(traces["true_fz_n"] - 2.5).max() <= 0.5
    assert env.state == EnvState.RUNNING and env.events == []


def test_a_roll_of_the_hand_does_not_send_the_face_along_the_neck(subject):
    """A lapse's roll (6°) swings the face across the neck, as a hand gripping above the face
    does, but moves it less than 3 mm along it (gripped 140 mm up, at the mount, 9.8 mm)."""
    env = harsh_env(subject, mode="data_collection")
    _in_contact(env)
    start = env.controller.pose.copy()
    chunk = hold_chunk(env, 3.0)
    roll = rot_x(np.radians(6.0))
    chunk[0, 3:9] = np.concatenate([roll[:, 0], roll[:, 1]])
    traces = run_for(env, 1.6, chunk)
    along = (traces["pose_measured"][:, :3] - start[:3, 3]) @ start[:3, 0]
    assert np.abs(along).max() <= 0.003, np.abs(along).max()
    assert env.state == EnvState.RUNNING and env.events == []


def test_the_robot_takes_over_from_the_hand_without_a_jolt(subject):
    """At a demonstration's end the robot retracts by itself from the posture the hand left it in.
    The hand does not hold the elbow (no null-space stiffness), so that posture may be swung about
    the face's pose: 0.7 rad here. No joint's torque then steps by more than 1.6 N·m in 10 ms
    (the contact force's release, ~1.1 N·m); pulled back to the ready posture it stepped by 3.2."""
    env = harsh_env(subject, mode="data_collection")
    env.reset(None)
    q = env.scene.joint_state().q
    jacobian = env.robot.face_jacobian(q)
    swivel = (np.eye(7) - np.linalg.pinv(jacobian) @ jacobian) @ (q - READY_Q)  # the elbow's swing
    env.scene.reset(q + 0.7 * swivel / np.linalg.norm(swivel))
    run_for(env, 6.0, hold_chunk(env, 3.0))
    before = run_for(env, 2.0, hold_chunk(env, 3.0, (0.0005, 0.0, 0.0)))
    assert env.controller.mode == ControlMode.CONTACT and env.events == []
    env.finish("policy_stop")
    after = run_for(env, 1.0)
    tau = np.concatenate([before["tau"][-3:], after["tau"][:30]])  # 10 ms apart, over the switch
    step = np.abs(np.diff(tau, axis=0)).max()
    assert step <= 1.6, step
    assert after["true_fz_n"][-1] < 0.05 and env.state in (EnvState.RETRACTING, EnvState.RESTING)


def test_chunk_targets_chain_from_the_measured_pose(subject):
    env = harsh_env(subject)
    env.reset(None)
    measured = env.controller.pose.copy()
    chunk = hold_chunk(env, 0.0, (0.001, -0.002, 0.0))
    targets = chain_targets(measured, chunk[:4])
    np.testing.assert_allclose(targets[3][:3, 3], measured[:3, 3] + measured[:3, :3] @ [0.004, -0.008, 0.0])
    env.submit(chunk)
    assert env.reference.keyframe_times == pytest.approx([0.1, 0.2, 0.3, 0.4])


def test_reference_respects_the_speed_limit(subject):
    env = harsh_env(subject)
    env.reset(None)
    start = env.reference.pose.copy()
    env.submit(hold_chunk(env, 0.0, (0.02, 0.0, 0.0)))  # asks for 0.2 m/s
    speeds = []
    for _ in range(300):
        before = env.reference.pose[:3, 3].copy()
        env.tick()
        speeds.append(np.linalg.norm(env.reference.pose[:3, 3] - before) / 0.001)
    assert max(speeds) <= env.config.safety.max_speed_m_s + 1e-9
    assert np.linalg.norm(env.reference.pose[:3, 3] - start[:3, 3]) > 0.01


def test_the_oracle_reports_the_clearances_of_the_last_observation(subject):
    """A paced scan asks a demonstrator from the policy's thread while the loop steps the
    physics: its oracle reads what the loop measured when it observed, never the live MjData."""
    env = harsh_env(subject)
    env.reset(None)
    oracle = env.oracle
    observed = oracle.clearance_m("torso")
    assert observed == env.scene.probe_clearance_m("torso") < 0.05  # near the chest at the start
    env.submit(hold_chunk(env, 0.0, (-0.002, 0.0, 0.0)))  # towards the chest
    for _ in range(400):
        env.tick()
    now = env.scene.probe_clearance_m("torso")
    assert now < observed - 0.002 and oracle.clearance_m("torso") == observed
    env.observe()
    assert oracle.clearance_m("torso") == now and oracle.clearance_m("head") == env.scene.probe_clearance_m("head")


def test_the_ultrasound_observation_comes_from_the_simulator(subject):
    env = harsh_env(subject)
    obs = env.reset(None)
    assert obs.us.dtype == np.uint8 and obs.us.shape == (128, 128)
    assert obs.us.max() == 0 and env.truth.contact_fraction == 0.0  # in the air: black
    run_for(env, 6.0, hold_chunk(env, 3.0))
    obs = env.observe()
    assert obs.us.mean() > 40 and env.truth.contact_fraction >= 0.8


def _hand(height_m: float, face, target, mount_com):
    out = np.empty(6)
    hand_wrench(HandConfig(grip_height_m=height_m).kernel_params(), face, target, mount_com, np.zeros(6), out)
    return out


def test_the_hand_pulls_at_its_grip_and_turns_only_with_its_wrist():
    """The spring acts on the grip's position (grip_height_m up the probe from the face); about
    the grip, the hand's torque is its rotational spring alone, wherever the mount's mass is."""
    cfg, face, mount_com = HandConfig(), np.eye(4), np.array([0.0, 0.0, -0.15])  # the mount 15 cm up the beam
    moved = transform(np.eye(3), np.array([0.002, -0.003, 0.010]))  # across the beam, and 10 mm along it
    wrench = _hand(cfg.grip_height_m, face, moved, mount_com)
    across = cfg.stiffness_n_per_m * np.array([0.002, -0.003, 0.0])  # none along the beam
    np.testing.assert_allclose(wrench[:3], across)
    grip = np.array([0.0, 0.0, -cfg.grip_height_m])
    np.testing.assert_allclose(wrench[3:] - np.cross(grip - mount_com, wrench[:3]), 0.0, atol=1e-12)
    rolled = transform(rot_x(0.1), np.zeros(3))  # a roll about the face: the grip swings on its arc
    for height in (0.0, cfg.grip_height_m, 0.14):
        wrench = _hand(height, face, rolled, mount_com)
        arc = height * np.sin(0.1)  # the grip's sideways error: −z rolled about x goes +y
        np.testing.assert_allclose(wrench[:3], [0.0, cfg.stiffness_n_per_m * arc, 0.0], atol=1e-9)
        about_grip = wrench[3:] - np.cross(np.array([0.0, 0.0, -height]) - mount_com, wrench[:3])
        np.testing.assert_allclose(about_grip, [cfg.rotational_stiffness_nm_per_rad * 0.1, 0.0, 0.0], atol=1e-9)
