"""The safety envelope in the loop: each trip is an event and a hold or a retract."""

import math

import numpy as np
import pytest

from tests.conftest import harsh_env, hold_chunk, run_for
from ultradp.control.controller import ControlMode
from ultradp.control.safety import SafetyLimits
from ultradp.documents import DocumentError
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


class _Failing:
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
