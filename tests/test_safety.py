"""The safety envelope in the loop: each trip is an event and a hold or a retract."""

import math

import numpy as np
import pytest

from tests.conftest import harsh_env, hold_chunk, run_for
from ultradp import faults
from ultradp.control.controller import ControlMode
from ultradp.control.safety import SafetyLimits
from ultradp.documents import DocumentError
from ultradp.policies.base import Policy
from ultradp.sim.env import EnvState


@pytest.fixture
def env(subject):
    env = harsh_env(subject)
    env.reset(None)
    run_for(env, 6.0, hold_chunk(env, 3.0))
    assert env.controller.mode == ControlMode.CONTACT and env.events == []
    return env


def _tick_until(env, condition, limit_s=3.0):
    for _ in range(int(limit_s * 1000)):
        env.tick()
        if condition():
            return env.time
    raise AssertionError("condition not reached")


def test_a_twenty_newton_reading_starts_the_retract_at_the_next_step(env):
    env.submit(hold_chunk(env, 3.0))
    t_spike = env.time + 0.0205
    env.inject_sensor_fault("wrench", lambda t, w: np.r_[w[:2], 20.0, w[3:]] if abs(t - t_spike) < 5e-4 else w)
    _tick_until(env, lambda: env.time > t_spike - 5e-4)
    assert env.state == EnvState.RUNNING
    env.tick()  # the step that reads 20 N
    assert env.state == EnvState.RETRACTING and env.end_reason == "safety:force_limit"
    [event] = env.events
    assert event.kind == "force_limit" and event.values["fz_n"] == 20.0
    assert event.t == pytest.approx(t_spike, abs=1e-3)
    start = env.controller.pose.copy()
    traces = run_for(env, 3.0)
    assert env.done
    lifted = (start[:3, 3] - env.controller.pose[:3, 3]) @ start[:3, 2]
    assert lifted >= 0.02 and env.scene.true_contact_force_n() == 0.0
    assert traces["true_fz_n"].max() < 5.0


def test_a_nan_wrench_holds_and_recovers(env):
    t0 = env.time
    env.inject_sensor_fault("wrench", lambda t, w: np.full(6, np.nan) if t0 + 0.05 <= t < t0 + 0.35 else w)
    traces = run_for(env, 1.2, hold_chunk(env, 3.0))  # the loop keeps asking the policy
    states, modes = traces["state"], traces["mode"]
    assert EnvState.HOLDING in states and states[-1] == EnvState.RUNNING
    assert set(modes[states == EnvState.HOLDING]) == {ControlMode.FREE}  # no force feedback from a faulty sensor
    assert modes[-1] == ControlMode.CONTACT
    assert traces["true_fz_n"].max() < 5.0
    assert [e.kind for e in env.events] == ["sensor_fault"]


def test_a_nan_wrench_that_persists_retracts(env):
    env.inject_sensor_fault("wrench", lambda t, w: np.full(6, np.nan))
    run_for(env, 3.0, hold_chunk(env, 3.0))
    assert env.end_reason == "safety:sensor_fault" and env.done


def test_a_dry_action_stream_holds_then_retracts_after_one_second(env):
    env.submit(hold_chunk(env, 3.0))
    due = env.stream_due_s
    t_hold = _tick_until(env, lambda: env.state == EnvState.HOLDING)
    assert t_hold == pytest.approx(due, abs=2.5e-3)  # the first step after the last action was due
    assert env.controller.mode == ControlMode.CONTACT  # holding with force control
    t_retract = _tick_until(env, lambda: env.state == EnvState.RETRACTING)
    assert t_retract - t_hold == pytest.approx(1.0, abs=2e-3)
    assert env.end_reason == "safety:watchdog"
    assert [(e.kind, e.response) for e in env.events] == [("watchdog", "hold"), ("watchdog", "retract")]


def test_a_target_outside_the_workspace_is_refused(env):
    before = env.controller.pose[:3, 3].copy()
    accepted = env.submit(hold_chunk(env, 3.0, (0.0, 0.0, -0.2)))  # 20 cm up per action
    assert not accepted
    [event] = env.events
    assert (event.kind, event.response) == ("workspace", "refuse")
    run_for(env, 0.5)
    assert np.linalg.norm(env.controller.pose[:3, 3] - before) < 0.003


def test_a_nan_action_is_refused(env):
    chunk = hold_chunk(env, 3.0)
    chunk[2, 0] = math.nan
    assert not env.submit(chunk)
    assert env.events[-1].values["reason"] == "not finite" and env.state == EnvState.HOLDING


def test_the_desired_force_is_clamped(env):
    env.submit(hold_chunk(env, 30.0))
    traces = run_for(env, 3.0)
    assert traces["force_desired_n"].max() <= 8.0 + 1e-9
    assert env.events[0].kind == "force_clamp" and env.events[0].values["clamped_n"] == 8.0


def test_a_link_touching_the_subject_retracts(env):
    # Slide cranially off the neck toward the jaw: the probe's housing meets the head.
    run_for(env, 8.0, hold_chunk(env, 2.0, (0.004, 0.0, 0.0)))
    assert env.end_reason == "safety:robot_contact"
    event = next(e for e in env.events if e.kind == "robot_contact")
    assert event.response == "retract" and "head" in event.values["parts"]
    assert env.done


def test_abort_takes_effect_at_the_next_step(env):
    env.submit(hold_chunk(env, 3.0))
    env.tick()
    env.request_abort()
    env.tick()
    assert env.state == EnvState.RETRACTING and env.end_reason == "abort_request"


def test_limits_only_tighten():
    limits = SafetyLimits()
    tighter = limits.tightened({"abort_force_n": 12.0, "workspace_max_m": (0.8, 0.3, 0.6)})
    assert tighter.abort_force_n == 12.0
    with pytest.raises(DocumentError, match="abort_force_n = 14.0 would loosen"):
        tighter.tightened({"abort_force_n": 14.0})
    with pytest.raises(DocumentError, match="retract_clearance_m"):
        limits.tightened({"retract_clearance_m": 0.01})  # below its minimum: a range error
    with pytest.raises(DocumentError, match="workspace_min_m"):
        limits.tightened({"workspace_min_m": (0.3, -0.15, 0.33)})


class _Failing(Policy):
    name = "failing"

    def reset(self, seed):
        self.calls = 0

    def act(self, history):
        self.calls += 1
        raise RuntimeError("model exploded")


def test_a_policy_that_raises_holds_then_retracts(subject, tmp_path):
    from ultradp.scan import run_scan
    from ultradp.sim.env import EnvConfig

    policy = _Failing()
    summary = run_scan(subject, policy, EnvConfig(render_camera=False), 0, tmp_path / "e.zarr")
    assert summary["end_reason"] == "safety:watchdog"
    kinds = [(e["kind"], e["response"]) for e in summary["safety_events"]]
    assert kinds[0] == ("policy_output", "refuse") and ("watchdog", "retract") in kinds
    assert summary["duration_s"] < 3.0 and policy.calls >= 10


def test_a_tightened_approach_speed_limit_slows_the_descent(subject):
    env = harsh_env(subject, safety={"approach_speed_m_s": 0.004})
    env.reset(None)
    traces = run_for(env, 2.0, hold_chunk(env, 3.0))
    z = traces["pose_measured"][:, :3] @ env.controller.pose[:3, 2]
    speed = np.diff(z) / np.diff(traces["t"])
    assert env.controller.gains.approach_speed_m_s == 0.004
    assert 0.002 < speed[100:].mean() <= 0.0045


def test_a_brief_nan_from_the_joint_encoders_holds_the_robot_where_it_is(env):
    """While the joint readings are NaN the command is gravity compensation at the last finite
    joint angles (not at a made-up configuration), so the probe stays put, then the scan goes on."""
    true_pose = lambda: env.robot.frame_pose(env.scene.joint_state().q)[:3, 3]  # noqa: E731 - the unfaulted truth
    before, t0 = true_pose(), env.time
    env.inject_sensor_fault("q", lambda t, q: np.full_like(q, np.nan) if t0 <= t < t0 + 0.02 else q)
    moved = 0.0
    for _ in range(120):  # the 20 ms fault and 100 ms after it
        env.tick()
        moved = max(moved, float(np.linalg.norm(true_pose() - before)))
    assert moved < 0.002, f"the probe moved {moved * 1000:.1f} mm"
    assert [e.kind for e in env.events] == ["sensor_fault"] and env.state != EnvState.RETRACTING


def test_a_retract_ends_even_when_the_force_reading_never_shows_the_lift_off(env):
    """A drifting F/T reading (here +5 N of bias) never falls below the contact threshold; the
    retract still rests once it has risen its clearance beyond the deepest possible indentation."""
    env.inject_sensor_fault("wrench", lambda t, w: w + np.array([0, 0, 5.0, 0, 0, 0]))
    start = env.controller.pose.copy()
    env.request_abort("abort_request")
    run_for(env, 6.0)
    assert env.done and env.state == EnvState.RESTING
    risen = (start[:3, 3] - env.controller.pose[:3, 3]) @ start[:3, 2]
    assert 0.02 <= risen <= 0.06, risen


def test_a_frozen_force_reading_is_a_sensor_fault_that_holds_then_retracts(env):
    frozen = []

    def freeze(t, w):
        frozen.append(frozen[0] if frozen else w.copy())
        return frozen[0].copy()

    t0 = env.time
    env.inject_sensor_fault("wrench", freeze)
    run_for(env, 0.1, hold_chunk(env, 3.0))
    [event] = env.events
    assert (event.kind, event.response, event.values["stale"]) == ("sensor_fault", "hold", True)
    assert event.t - t0 < 0.011  # within 10 readings
    run_for(env, 5.0, hold_chunk(env, 3.0))  # 1 s of hold, then a retract the stuck reading cannot end early
    assert env.end_reason == "safety:sensor_fault" and env.done


# ---------------------------------------------------------------- images (docs/control.md: a stale input is a fault)
def test_an_ultrasound_image_that_stops_updating_holds_and_resumes_when_fresh(env):
    t0 = env.time
    env.inject_sensor_fault("us", faults.withhold(t0 + 0.05, 0.5))
    record = []
    traces = run_for(env, 1.5, hold_chunk(env, 3.0), record)
    [event] = env.events
    assert (event.kind, event.response, event.values["sources"]) == ("stale_image", "hold", ["us"])
    age = env.config.safety.max_image_age_s
    assert t0 + age < event.t <= t0 + age + 0.1 + 1e-6  # the first observation whose image is over 3 Δt old
    withheld = [o for o in record if t0 + 0.05 <= o.t < t0 + 0.55]
    assert len(withheld) == 5 and all(np.array_equal(o.us, withheld[0].us) for o in withheld)  # the last delivered
    states = traces["state"]
    assert EnvState.HOLDING in states and states[-1] == EnvState.RUNNING
    assert set(traces["mode"][states == EnvState.HOLDING]) == {ControlMode.CONTACT}  # the force reading is fine


def test_an_ultrasound_stream_that_stops_retracts_after_the_fault_time(env):
    env.inject_sensor_fault("us", faults.withhold(env.time))
    run_for(env, 4.0, hold_chunk(env, 3.0))
    hold, retract = env.events
    assert [(e.kind, e.response) for e in (hold, retract)] == [("stale_image", "hold"), ("stale_image", "retract")]
    assert retract.t - hold.t == pytest.approx(env.config.safety.fault_retract_s, abs=2e-3)
    assert env.end_reason == "safety:stale_image" and env.done


def test_a_depth_frame_with_nan_is_refused_and_the_scan_resumes(env):
    t0 = env.time
    env.inject_sensor_fault("rgbd", faults.nan_depth(t0 + 0.05, 0.1))  # the one frame at t0 + 0.1 s
    record = []
    traces = run_for(env, 1.0, hold_chunk(env, 3.0), record)
    assert all(np.isfinite(o.rgbd).all() for o in record)  # never handed to a policy
    [event] = env.events
    assert (event.kind, event.response, event.values["sources"]) == ("image_fault", "hold", ["rgbd"])
    assert traces["state"][-1] == EnvState.RUNNING


def test_overlapping_faults_hold_for_the_most_serious_and_an_image_cannot_end_a_sensor_fault(env):
    """A NaN wrench from t0 (the rest of the scan) and the ultrasound withheld for 0.5 s meanwhile:
    the fresh image must not resume the scan, and the sensor fault retracts 1 s after it began."""
    t0 = env.time
    env.inject_sensor_fault("wrench", faults.nan(t0 + 0.01))
    env.inject_sensor_fault("us", faults.withhold(t0 + 0.01, 0.5))
    traces = run_for(env, 4.0, hold_chunk(env, 3.0))
    assert env.end_reason == "safety:sensor_fault" and env.done
    retract = next(e for e in env.events if e.response == "retract")
    assert retract.kind == "sensor_fault" and retract.t - t0 == pytest.approx(1.01, abs=0.005)
    assert "stale_image" in [e.kind for e in env.events]
    held = traces["state"] == EnvState.HOLDING
    assert set(traces["mode"][held]) == {ControlMode.FREE}  # never force control on the faulty reading


def test_an_image_going_stale_after_the_sensor_fault_clears_keeps_holding_from_the_start(env):
    t0 = env.time
    env.inject_sensor_fault("wrench", faults.nan(t0 + 0.01, 0.5))
    env.inject_sensor_fault("us", faults.withhold(t0 + 0.01))  # stale from t0 + 0.4 s, for good
    run_for(env, 4.0, hold_chunk(env, 3.0))
    retract = next(e for e in env.events if e.response == "retract")
    assert retract.kind == "stale_image" and env.end_reason == "safety:stale_image"
    assert retract.t - t0 == pytest.approx(1.01, abs=0.005)  # one hold, timed from the sensor fault


def test_image_age_limit_only_tightens():
    with pytest.raises(DocumentError, match="max_image_age_s"):
        SafetyLimits().tightened({"max_image_age_s": 0.5})


# ---------------------------------------------------------------- the subject moving (fault injection)
def _along_beam(env, sign, distance_m, out_s, back_s):
    return faults.excursion(env.time, distance_m, out_s, back_s, lambda: sign * env.scene.probe_transform()[:3, 2])


def test_a_cough_toward_the_probe_is_ridden_out_under_the_hard_limit(env):
    env.scene.perturb(displacement=_along_beam(env, -1.0, 0.008, 0.15, 0.3))
    traces = run_for(env, 2.0, hold_chunk(env, 3.0))
    assert traces["true_fz_n"].max() > 4.0  # the cough pressed the neck into the probe
    assert env.peak_true_fz_n < SafetyLimits().abort_force_n
    assert traces["state"][-1] == EnvState.RUNNING and traces["mode"][-1] == ControlMode.CONTACT
    assert abs(traces["true_fz_n"][-50:].mean() - 3.0) < 1.0  # back to the requested force


def test_a_subject_that_moves_away_is_approached_again_at_the_approach_speed(env):
    env.scene.perturb(displacement=_along_beam(env, 1.0, 0.015, 0.2, None))
    traces = run_for(env, 4.0, hold_chunk(env, 3.0))
    lost = np.flatnonzero(traces["mode"] != ControlMode.CONTACT)
    assert lost.size and traces["mode"][-1] == ControlMode.CONTACT and env.events == []
    position = traces["pose_measured"][lost[0] :, :3]
    speed = np.linalg.norm(np.diff(position, axis=0), axis=1) / 0.01  # traces every 10 ms
    limits = SafetyLimits()
    # The probe leaves the skin while following it (under the speed limit) and is slowed to the
    # approach speed within 0.2 s; the re-approach never goes faster.
    assert speed.max() < limits.max_speed_m_s and speed[20:].max() <= limits.approach_speed_m_s * 1.05


def test_a_swallow_slides_the_neck_under_the_probe_while_the_torso_and_head_stay(env):
    scene = env.scene
    cranial = scene.probe_transform()[:3, 0]
    parts = {name: scene.model.geom(name).id for name in ("torso", "neck", "head")}
    before = {name: scene.data.geom_xpos[g].copy() for name, g in parts.items()}
    body, neck = scene.world_from_subject[:3, 3].copy(), scene.neck.world_from_subject[:3, 3].copy()
    scene.perturb(displacement=faults.excursion(env.time, 0.015, 0.4, 0.4, lambda: cranial), neck_only=True)
    run_for(env, 0.4, hold_chunk(env, 3.0))  # the neck is 15 mm cranial now
    breathing = scene.world_from_subject[:3, 3] - body  # the whole body moves by its breathing alone
    moved = {name: scene.data.geom_xpos[g] - before[name] for name, g in parts.items()}
    np.testing.assert_allclose(moved["torso"], breathing, atol=1e-9)
    np.testing.assert_allclose(moved["head"], breathing, atol=1e-9)
    np.testing.assert_allclose(moved["neck"] - breathing, 0.015 * cranial, atol=1e-4)
    np.testing.assert_allclose(scene.neck.world_from_subject[:3, 3] - neck - breathing, 0.015 * cranial, atol=1e-4)
    traces = run_for(env, 1.0, hold_chunk(env, 3.0))  # and back: the scan rides it out
    assert env.events == [] and traces["state"][-1] == EnvState.RUNNING and traces["mode"][-1] == ControlMode.CONTACT
    assert env.peak_true_fz_n < SafetyLimits().abort_force_n
    np.testing.assert_allclose(
        scene.neck.world_from_subject[:3, 3] - scene.world_from_subject[:3, 3], neck - body, atol=1e-9
    )


def test_a_head_that_rises_into_the_robot_retracts_and_stays_where_it_touched(env):
    env.scene.perturb(head_rise=(env.time, 0.1))
    run_for(env, 6.0, hold_chunk(env, 3.0))
    touch = next(e for e in env.events if e.kind == "robot_contact")
    assert touch.response == "retract" and "head" in touch.values["parts"]
    assert env.end_reason == "safety:robot_contact" and env.done
    assert env.peak_true_fz_n < SafetyLimits().abort_force_n


def test_a_breathing_surge_scales_the_breathing_and_a_head_turn_adds_to_the_anatomys(subject):
    from ultradp.sim.anatomy import AnatomyMotion
    from ultradp.sim.scene import Scene

    calm, surging = Scene(subject, seed=3), Scene(subject, seed=3)
    surging.perturb(breathing_gain=lambda t: 3.0)
    rest = calm._rest_pose[:3, 3].copy()  # the body before breathing
    for _ in range(700):
        calm.step(np.zeros(7)), surging.step(np.zeros(7))
    rise = (calm.world_from_subject[:3, 3] - rest) @ calm.world_from_subject[:3, 2]
    surge = (surging.world_from_subject[:3, 3] - rest) @ surging.world_from_subject[:3, 2]
    assert abs(rise) > 1e-4 and surge == pytest.approx(3.0 * rise, rel=1e-6)
    calm.close(), surging.close()
    motion, turned = AnatomyMotion(subject, 5), AnatomyMotion(subject, 5)
    turned.add_turn(8.0, 0.35)
    assert turned.head_angle(7.9) == motion.head_angle(7.9)
    assert turned.head_angle(8.5) - motion.head_angle(8.5) == pytest.approx(0.35)


def test_every_safety_limit_declares_which_way_is_safer():
    """Tightening reads each limit's direction from its own field metadata (a field without one
    is refused): every limit moves the safer way and never back."""
    from ultradp.control.safety import safer_direction

    assert [
        safer_direction(n)
        for n in ("abort_force_n", "max_speed_m_s", "retract_clearance_m", "workspace_min_m", "workspace_max_m")
    ] == ["lower", "lower", "higher", "higher", "lower"]
    defaults = SafetyLimits()
    for name in SafetyLimits.model_fields:
        value, sign = getattr(defaults, name), (-1.0 if safer_direction(name) == "lower" else 1.0)
        if isinstance(value, tuple):  # a corner of the workspace box, moved 1 mm inwards per axis
            tighter = tuple(v + sign * 0.001 for v in value)
        else:
            tighter = value * (1.0 + sign * 0.05)
        tightened = defaults.tightened({name: tighter})
        with pytest.raises(DocumentError, match=f"{name} = .* would loosen"):
            tightened.tightened({name: value})


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"max_desired_force_n": 0.0}, "max_desired_force_n"),  # below the contact a scan requests
        ({"abort_force_n": 9.0}, "abort_force_n"),  # the 8 N request and breathing would reach it
        ({"sensor_force_range_n": 14.0}, "sensor_force_range_n"),  # the abort force would read as a fault
        ({"max_speed_m_s": 0.02, "retract_speed_m_s": 0.03}, "retract_speed_m_s"),  # a retract would hold itself
        ({"workspace_max_m": (0.85, 0.35, 0.50)}, "workspace_max_m[2]"),  # the box would cut the scan region
        ({"max_image_age_s": 0.1}, "max_image_age_s"),  # one frame period: every observation would hold
    ],
)  # fmt: skip
def test_a_limit_cannot_tighten_past_where_a_scan_still_runs(changes, field):
    with pytest.raises(DocumentError) as refused:
        SafetyLimits().tightened(changes)
    assert [f for f, _ in refused.value.problems] == [field], refused.value.problems
