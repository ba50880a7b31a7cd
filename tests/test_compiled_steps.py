"""The compiled runs of 1 kHz steps against ScanEnv.tick, the reference implementation, step for
step. The runs take the controller's kinematics from MuJoCo (ultradp.sim.kinematics), tick from
Pinocchio: the two agree to round-off, and so must the scans (docs/control.md, "Compiled steps":
within ROUND_OFF; the same events at the same steps)."""

import os
import re
import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import harsh_env, hold_chunk
from ultradp import COMPILED_SOURCES, STALE_CACHE_S, faults, numba_cache_dir
from ultradp.control.robot_model import READY_Q, RobotModel
from ultradp.policies.scripted import ScriptedPolicy
from ultradp.robot_description import TOOL, scanning_robot_urdf
from ultradp.sim.env import ScanEnv
from ultradp.sim.kinematics import ControllerKinematics

# How far a compiled scan may be from the reference one (joint states rad and rad/s, F/T readings
# and contact wrenches N and N·m, traces in their units): scans differ by ≈ 1e-12, and a link
# striking the head (a stiff MuJoCo contact) amplifies that to ≈ 1e-8 for a few steps.
ROUND_OFF = 1e-6


def _scan(subject, compiled: bool, seconds: float, policy=None, chunk=None, setup=None, seed=3, **config):
    """Step a harsh scan for ``seconds``, asking ``policy`` (or submitting ``chunk`` while any
    action is left to run); every observation's state, the traces, the events, how many steps
    ran compiled, and when each compiled run that ended early ended (sim s)."""
    env = harsh_env(subject, compiled_steps=compiled, **config)
    history = [env.reset(seed)]
    if policy is not None:
        policy.reset(seed)
    if setup is not None:
        setup(env)
    ran = {"compiled": 0, "ended": []}
    run = env._compiled_ticks

    def counted(n):
        t0 = env.time
        steps = run(n)
        ran["compiled"] += steps
        if steps < n and not env.done:
            ran["ended"].append(t0 + steps * 0.001)
        return steps

    env._compiled_ticks = counted
    states = []
    while env.time < seconds and not env.done:
        if env.actions_left == 0 and env.state.name in ("RUNNING", "HOLDING"):
            if policy is not None:
                out = policy.act(history)
                env.finish("policy_stop") if out.done else env.submit(out.actions)
            elif chunk is not None:
                env.submit(chunk)
        history.append(env.step())
        scene = env.scene
        states.append(np.r_[scene.data.qpos, scene.data.qvel, scene.wrench_reading, scene.contact.wrench_probe])
    events = [(e.t, e.kind, e.response) for e in env.events]
    return env, np.array(states), env.drain_traces(), events, ran["compiled"], ran["ended"]


def _assert_same(reference, compiled, tolerance: float = ROUND_OFF):
    """The same scan: states and traces within ``tolerance`` (0: bit for bit), the same events
    at the same times, the same clock."""
    env_a, states_a, traces_a, events_a = reference[:4]
    env_b, states_b, traces_b, events_b = compiled[:4]
    assert env_a.time == env_b.time and states_a.shape == states_b.shape
    np.testing.assert_allclose(states_b, states_a, rtol=0, atol=tolerance)
    for name in traces_a:
        np.testing.assert_allclose(traces_b[name], traces_a[name], rtol=0, atol=tolerance, err_msg=name)
    assert events_a == events_b


def test_the_runs_kinematics_are_pinocchios_to_round_off():
    """MuJoCo's model of the controller's URDF (probe mass 10 % off, as under HARSH) against
    RobotModel: the face's pose, its Jacobian and C q̇ + g at random states."""
    urdf = scanning_robot_urdf(replace(TOOL, probe_mass_kg=TOOL.probe_mass_kg * 1.1))
    robot, kinematics = RobotModel(urdf), ControllerKinematics(urdf)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q, dq = READY_Q + rng.normal(0.0, 0.3, 7), rng.normal(0.0, 0.5, 7)
        for ours, pinocchio in zip(kinematics(q, dq), robot.kinematics(q, dq), strict=True):
            np.testing.assert_allclose(ours, pinocchio, rtol=0, atol=1e-12)
    heavier = ControllerKinematics(scanning_robot_urdf(replace(TOOL, probe_mass_kg=TOOL.probe_mass_kg * 1.5)))
    assert np.abs(heavier(q, dq)[2] - kinematics(q, dq)[2]).max() > 1e-3  # the probe's mass is in it


@pytest.mark.parametrize("mode", ["autonomous", "data_collection"])
def test_a_scan_is_the_same_compiled_or_not_and_bit_for_bit_run_twice(subject, mode):
    """In the data-collection mode a sonographer's hand (here the scripted sweep's) moves the probe."""
    reference = _scan(subject, False, 6.0, policy=ScriptedPolicy(), mode=mode)
    compiled = _scan(subject, True, 6.0, policy=ScriptedPolicy(), mode=mode)
    assert reference[4] == 0 and compiled[4] == 6000  # every step of this scan is nominal
    _assert_same(reference, compiled)
    _assert_same(compiled, _scan(subject, True, 6.0, policy=ScriptedPolicy(), mode=mode), tolerance=0.0)


def _push_into_the_probe(env: ScanEnv) -> None:  # the force limit: a retract
    toward_the_probe = lambda: -env.scene.probe_transform()[:3, 2]  # noqa: E731  (read at the onset)
    env.scene.perturb(displacement=faults.excursion(3.0, 0.03, 0.15, None, toward_the_probe))


def _raise_the_head(env: ScanEnv) -> None:  # a robot contact: a retract
    env.scene.perturb(head_rise=(2.0, 0.2))


@pytest.mark.parametrize("setup", [_push_into_the_probe, _raise_the_head], ids=["force_limit", "robot_contact"])
def test_a_perturbation_leaves_the_steps_compiled_until_its_onset(subject, setup):
    """The subject moved otherwise than by its breathing (a fault of the reliability campaign):
    the steps before the perturbation's onset run compiled, those after it through tick."""
    reference = _scan(subject, False, 8.0, chunk=hold_chunk_for(subject), setup=setup)
    compiled = _scan(subject, True, 8.0, chunk=hold_chunk_for(subject), setup=setup)
    assert any(response == "retract" for _, _, response in compiled[3]), compiled[3]
    onset = compiled[0].scene.perturbation_onset()
    assert onset in (2.0 - 0.002, 3.0 - 0.002) and 1000 * onset - 100 <= compiled[4] <= 1000 * onset + 1
    _assert_same(reference, compiled)


@pytest.mark.parametrize("along_mm", [2.0, -2.0], ids=["into-the-jaw", "into-the-chest"])
def test_a_robot_contact_ends_the_compiled_run_at_the_step_it_occurs(subject, along_mm):
    """The probe driven along the neck (20 mm/s) until its housing touches the head or the
    chest: the compiled run ends at the step whose contact the check finds, and tick retracts."""
    chunk = hold_chunk(harsh_env(subject), 3.0, (along_mm / 1000, 0.0, 0.0))
    reference = _scan(subject, False, 12.0, chunk=chunk)
    compiled = _scan(subject, True, 12.0, chunk=chunk)
    (t, kind, response), *_ = compiled[3]
    assert (kind, response) == ("robot_contact", "retract") and compiled[4] >= 1000 * t - 1
    assert compiled[5] and compiled[5][0] == pytest.approx(t, abs=1e-9)  # a run ended there
    _assert_same(reference, compiled)


def _lower_the_abort_force_mid_scan(env: ScanEnv) -> None:
    """At 2 s, the abort force (the array the checks read) just above the F_z held then: the
    noisy reading crosses it within a few steps, inside a compiled run."""
    submit = env.submit

    def submit_and_lower(actions):
        if env.time >= 2.0 and env.monitor.reading_limits[2] == env.config.safety.abort_force_n:
            env.monitor.reading_limits[2] = env.last_wrench[2] + 0.02
        return submit(actions)

    env.submit = submit_and_lower


def test_a_force_over_the_abort_force_ends_the_compiled_run_at_the_step_it_occurs(subject):
    reference = _scan(subject, False, 4.0, chunk=hold_chunk_for(subject), setup=_lower_the_abort_force_mid_scan)
    compiled = _scan(subject, True, 4.0, chunk=hold_chunk_for(subject), setup=_lower_the_abort_force_mid_scan)
    (t, kind, response), *_ = compiled[3]
    assert (kind, response) == ("force_limit", "retract") and 2.0 < t < 2.4
    assert compiled[5] and compiled[5][0] == pytest.approx(t, abs=1e-9) and compiled[5][0] % 0.1 > 0.0005
    _assert_same(reference, compiled)


def test_a_dry_action_stream_trips_the_watchdog_at_the_same_step(subject):
    def one_chunk(env):
        env.submit(hold_chunk(env, 3.0))

    reference = _scan(subject, False, 3.0, setup=one_chunk)
    compiled = _scan(subject, True, 3.0, setup=one_chunk)
    assert [kind for _, kind, _ in compiled[3]][:2] == ["watchdog", "watchdog"]  # the hold, then the retract
    _assert_same(reference, compiled)


def test_an_abort_requested_from_another_thread_during_a_compiled_run_retracts_at_the_next_step(subject):
    """The request lands while a compiled run holds no GIL: the retract begins at the first step
    that starts after it, between the sim times read just before and just after the request."""
    env = harsh_env(subject)
    env.reset(3)
    chunk, asked = hold_chunk(env, 3.0), {}

    def abort_at_one_second():
        while env.time < 1.0:
            time.sleep(0.0005)
        asked["before"] = env.time
        env.request_abort("abort_request")
        asked["after"] = env.time

    requester = threading.Thread(target=abort_at_one_second)
    requester.start()
    while not env.done:
        if env.actions_left == 0 and env.state.name == "RUNNING":
            env.submit(chunk)
        env.step()
    requester.join()
    assert env.end_reason == "abort_request"
    assert asked["before"] <= env.stop_time <= asked["after"] + 0.001 + 1e-9
    assert env.events[-1].kind == "abort" and env.events[-1].t == pytest.approx(env.stop_time)


def hold_chunk_for(subject):
    """A chunk holding 3 N in place, for any of these scans."""
    return hold_chunk(harsh_env(subject), 3.0)


WRENCH_SPIKE = ("wrench", faults.spike(2.0, 0.001, [0.0, 0.0, 40.0, 0.0, 0.0, 0.0]), "force_limit")
JOINT_NAN = ("q", faults.nan(2.0, 0.02), "sensor_fault")  # holds with gravity at the last finite reading


@pytest.mark.parametrize("sensor, fault, kind", [WRENCH_SPIKE, JOINT_NAN], ids=["wrench-spike", "joint-nan"])
def test_a_sensor_fault_leaves_the_steps_compiled_until_its_onset(subject, sensor, fault, kind):
    """A fault of ultradp.faults says when it begins: the steps before it run compiled, those
    from it on through ScanEnv.tick, which reads the faulty sensor; the scan is the same."""

    def inject(env):
        env.inject_sensor_fault(sensor, fault)

    reference = _scan(subject, False, 4.0, chunk=hold_chunk_for(subject), setup=inject)
    compiled = _scan(subject, True, 4.0, chunk=hold_chunk_for(subject), setup=inject)
    assert compiled[3][0][:2] == (pytest.approx(2.001, abs=1e-9), kind)  # reported at its step's end
    # every step before the onset, none after (the 1 kHz clock accumulates in floating point:
    # the step it reads as 2.0 − 1e-13 still comes before)
    assert 1900 <= compiled[4] <= 2001
    _assert_same(reference, compiled)


def test_a_fault_that_does_not_say_when_it_begins_keeps_every_step_in_tick(subject):
    untimed = _scan(
        subject,
        True,
        1.0,
        chunk=hold_chunk_for(subject),
        setup=lambda env: env.inject_sensor_fault("wrench", lambda t, w: w),
    )
    assert untimed[4] == 0


def test_machine_code_is_cached_per_version_of_every_compiled_source(tmp_path):
    """Numba checks a cached function only against the file that defines it, and the compiled
    steps inline offsets from other modules (decision 73): the cache folder is keyed by all of
    them, so an edit to any one is never run with the machine code of before."""
    source = Path(__file__).resolve().parents[1] / "ultradp"
    importing = re.compile(r"^(import|from) numba\b", re.MULTILINE)
    compiled = {str(p.relative_to(source)) for p in source.rglob("*.py") if importing.search(p.read_text())}
    assert compiled <= set(COMPILED_SOURCES)  # every module with compiled code is keyed
    package = tmp_path / "ultradp"
    for name in (*COMPILED_SOURCES, "cli.py"):
        (package / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source / name, package / name)
    first = numba_cache_dir(package)
    assert first.parent == package / "__pycache__" and first.name.startswith("numba-")
    (package / "cli.py").write_text("# no compiled code\n")
    assert numba_cache_dir(package) == first
    scene = package / "sim" / "scene.py"
    scene.write_text(scene.read_text() + "\nBUFFER_SIZE_CHANGED = True\n")
    second = numba_cache_dir(package)
    assert second != first and first.is_dir() and second.is_dir()
    old = package / "__pycache__" / "numba-0000000000000000"  # another version's, not imported for two days
    old.mkdir()
    for folder in (old, second):
        os.utime(folder, (time.time() - 2 * STALE_CACHE_S,) * 2)
    assert numba_cache_dir(package) == second and not old.exists()  # removed; `first`, used lately, kept
    assert first.is_dir() and time.time() - second.stat().st_mtime < STALE_CACHE_S  # the current one renewed
    if os.environ.get("ULTRADP_NUMBA_CACHE_DIR") == os.environ.get("NUMBA_CACHE_DIR"):  # not the user's own
        assert os.environ["NUMBA_CACHE_DIR"] == str(numba_cache_dir())  # this process's folder
