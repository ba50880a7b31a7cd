"""The compiled 1 kHz steps against ScanEnv.tick, the reference implementation, step for step."""

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import harsh_env, hold_chunk
from ultradp import COMPILED_SOURCES, STALE_CACHE_S, faults, numba_cache_dir
from ultradp.policies.scripted import ScriptedPolicy
from ultradp.sim.env import ScanEnv


def _scan(subject, compiled: bool, seconds: float, policy=None, chunk=None, setup=None, seed=3, **config):
    """Step a harsh scan for ``seconds``, asking ``policy`` (or submitting ``chunk`` while any
    action is left to run); every observation's state, the traces, the events, and how many
    steps ran compiled."""
    env = harsh_env(subject, compiled_steps=compiled, **config)
    history = [env.reset(seed)]
    if policy is not None:
        policy.reset(seed)
    if setup is not None:
        setup(env)
    ran = {"compiled": 0}
    run = env._compiled_ticks

    def counted(n):
        steps = run(n)
        ran["compiled"] += steps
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
    return env, np.array(states), env.drain_traces(), events, ran["compiled"]


def _assert_same(reference, compiled):
    _, states_a, traces_a, events_a, _ = reference
    env, states_b, traces_b, events_b, _ = compiled
    np.testing.assert_array_equal(states_a, states_b)
    for name in traces_a:
        np.testing.assert_array_equal(traces_a[name], traces_b[name], err_msg=name)
    assert events_a == events_b


@pytest.mark.parametrize("mode", ["autonomous", "data_collection"])
def test_a_scan_is_the_same_bit_for_bit_compiled_or_not_and_run_twice(subject, mode):
    """In the data-collection mode a sonographer's hand (here the scripted sweep's) moves the probe."""
    reference = _scan(subject, False, 6.0, policy=ScriptedPolicy(), mode=mode)
    compiled = _scan(subject, True, 6.0, policy=ScriptedPolicy(), mode=mode)
    assert reference[4] == 0 and compiled[4] > 5000  # most steps of a running scan are nominal
    _assert_same(reference, compiled)
    _assert_same(compiled, _scan(subject, True, 6.0, policy=ScriptedPolicy(), mode=mode))


def _push_into_the_probe(env: ScanEnv) -> None:  # the force limit: a retract
    toward_the_probe = lambda: -env.scene.probe_transform()[:3, 2]  # noqa: E731  (read at the onset)
    env.scene.perturb(displacement=faults.excursion(3.0, 0.03, 0.15, None, toward_the_probe))


def _raise_the_head(env: ScanEnv) -> None:  # a robot contact: a retract
    env.scene.perturb(head_rise=(2.0, 0.2))


@pytest.mark.parametrize("setup", [_push_into_the_probe, _raise_the_head], ids=["force_limit", "robot_contact"])
def test_a_safety_event_ends_the_compiled_run_at_the_step_it_occurs(subject, setup):
    reference = _scan(subject, False, 8.0, chunk=hold_chunk_for(subject), setup=setup)
    compiled = _scan(subject, True, 8.0, chunk=hold_chunk_for(subject), setup=setup)
    assert any(response == "retract" for _, _, response in compiled[3]), compiled[3]
    assert compiled[4] > 1000
    _assert_same(reference, compiled)


def test_a_dry_action_stream_trips_the_watchdog_at_the_same_step(subject):
    def one_chunk(env):
        env.submit(hold_chunk(env, 3.0))

    reference = _scan(subject, False, 3.0, setup=one_chunk)
    compiled = _scan(subject, True, 3.0, setup=one_chunk)
    assert [kind for _, kind, _ in compiled[3]][:2] == ["watchdog", "watchdog"]  # the hold, then the retract
    _assert_same(reference, compiled)


def test_an_abort_requested_during_a_compiled_run_retracts_at_the_next_step(subject):
    env = harsh_env(subject)
    env.reset(3)
    chunk = hold_chunk(env, 3.0)
    prepare, asked = env.scene.prepare_run_step, {}

    def prepare_and_abort():  # as another thread's request arriving between two steps
        prepare()
        if env.time >= 2.0 and not asked:
            asked["t"] = env.time
            env.request_abort("abort_request")

    env.scene.prepare_run_step = prepare_and_abort
    while not env.done and env.time < 5.0:
        if env.actions_left == 0 and env.state.name == "RUNNING":
            env.submit(chunk)
        env.step()
    assert env.end_reason == "abort_request"
    assert env.stop_time == pytest.approx(asked["t"] + 0.001, abs=1e-9)  # the first step after the request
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
