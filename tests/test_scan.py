"""The scan loop paced to the wall clock (docs/control.md, §7): the policy thinks while the robot moves,
a chunk skips the actions whose time has passed and chains the rest from the pose where it takes
over, a late chunk is the watchdog's, and a loop that falls too far behind holds instead of running late."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ultradp.data.episode import Episode
from ultradp.geometry import matrix_from_rot6d, rot6d_from_matrix, so3_exp, so3_log
from ultradp.policies.base import Policy, PolicyOutput, constant_chunk
from ultradp.scan import ScanHooks, WallClockPacer, run_scan, warm_up
from ultradp.sim.env import EnvConfig

FAST = EnvConfig(render_camera=False, render_ultrasound=False, max_duration_s=2.0)


@pytest.fixture(autouse=True)
def warm(subject):
    warm_up(subject)  # as the console does before its first scan


class IndexedPolicy(Policy):
    """Descends slowly; action k of every chunk asks for F_z = 1 + 0.1·k, so the executed actions
    show which index of their chunk ran. Each answer takes ``think_s`` of wall time."""

    name = "indexed"

    def __init__(self, think_s: float):
        self.think_s = think_s
        self.threads: set[str] = set()
        self.asked_at: list[float] = []

    def reset(self, seed):
        pass

    def act(self, history):
        self.threads.add(threading.current_thread().name)
        self.asked_at.append(history[-1].t)
        time.sleep(self.think_s)
        chunk = constant_chunk(16, np.array([0.0, 0.0, 0.0005]), 1.0)
        chunk[:, 9 + 2] = 1.0 + 0.1 * np.arange(16)
        return PolicyOutput(chunk)


def test_a_paced_policy_thinks_while_the_robot_moves(subject, tmp_path):
    policy = IndexedPolicy(think_s=0.04)  # UltraDP's ≈40 ms on two cores (benchmarks/policy_latency.py)
    pacer = WallClockPacer()
    started = time.perf_counter()
    summary = run_scan(subject, policy, FAST, 0, tmp_path / "paced.zarr", pacer=pacer)
    wall_s = time.perf_counter() - started
    episode = Episode(tmp_path / "paced.zarr")
    assert policy.threads == {"policy_0"}  # not the loop's thread
    assert summary["end_reason"] == "did_not_stop"
    assert not [e for e in summary["safety_events"] if e["kind"] in ("watchdog", "lag")]
    # Asked three Δt before a chunk's 4 actions are spent; the next chunk runs from its index 3 on.
    assert np.allclose(np.diff(policy.asked_at[1:]), 0.4)
    fz = episode["action/executed"][:, 11]
    ran = fz[np.isfinite(fz)]
    assert len(ran) >= 15 and set(np.round(ran[4:], 3)) == {1.3, 1.4, 1.5, 1.6}
    assert np.allclose(ran[:4], [1.0, 1.1, 1.2, 1.3])  # the first chunk, asked before the clock started
    assert episode.attrs["paced"] is True
    assert wall_s >= 2.0 and pacer.skipped_steps == 0  # paced: at least its sim time, nothing skipped
    # How closely it keeps to the clock is a speed figure, measured by benchmarks/, not asserted here.


def test_the_lockstep_loop_runs_every_chunk_from_its_first_action(subject, tmp_path):
    policy = IndexedPolicy(think_s=0.0)
    run_scan(subject, policy, FAST, 0, tmp_path / "lockstep.zarr")
    fz = Episode(tmp_path / "lockstep.zarr")["action/executed"][:, 11]
    assert set(np.round(fz[np.isfinite(fz)], 3)) == {1.0, 1.1, 1.2, 1.3}
    assert policy.threads == {threading.current_thread().name}


def test_a_chunk_later_than_its_lead_is_held_by_the_watchdog_and_skips_what_has_passed(subject, tmp_path):
    policy = IndexedPolicy(think_s=0.35)  # asked three Δt ahead, it takes four: the stream runs dry
    summary = run_scan(subject, policy, FAST, 0, tmp_path / "late.zarr", pacer=WallClockPacer())
    kinds = [e["kind"] for e in summary["safety_events"]]
    assert "watchdog" in kinds
    fz = Episode(tmp_path / "late.zarr")["action/executed"][:, 11]
    ran = set(np.round(fz[np.isfinite(fz)][4:], 3))
    # A chunk that arrived k steps after its request starts at index k: 4 on an idle machine (asked
    # 3 Δt ahead, it takes 3.5), never under 3 once the stream ran dry (a loaded machine's slower
    # simulation may see fewer steps pass in the same wall time); index 0–2 never run again.
    assert ran and min(ran) >= 1.3


class TiltOncePresser(Policy):
    """Descends to the skin, then holds it at 3 N without moving, except for one chunk, 1 s after
    touching, that tilts the probe by 0.5° per action. Each answer takes ``think_s``."""

    name = "tilt-once"

    def __init__(self, think_s: float):
        self.think_s = think_s
        self.touched_at: float | None = None
        self.tilted = False

    def reset(self, seed):
        pass

    def act(self, history):
        time.sleep(self.think_s)
        obs = history[-1]
        touching = obs.wrench[2] > 0.5
        chunk = constant_chunk(16, np.array([0.0, 0.0, 0.0 if touching else 0.002]), 3.0)
        if touching and self.touched_at is None:
            self.touched_at = obs.t
        if touching and not self.tilted and obs.t > self.touched_at + 1.0:
            self.tilted = True
            chunk[:, 3:9] = rot6d_from_matrix(so3_exp(np.array([np.radians(0.5), 0.0, 0.0])))
        return PolicyOutput(chunk)


def test_a_paced_chunk_chained_from_where_it_takes_over_lets_a_tilt_settle(subject, tmp_path):
    """Regression (docs/reliability.md, `speed → hold` on paced scans): chained from the pose
    measured at its request, the lead's Δt before it took over, each chunk pulled the reference
    back to where the compliant probe had lagged then, and a tilt grew into an oscillation of
    several degrees at the angular-speed limit. Chained from the pose where it takes over, it
    settles (decision 50)."""
    policy = TiltOncePresser(think_s=0.15)  # answers within its lead
    config = FAST.model_copy(update={"max_duration_s": 8.0})
    summary = run_scan(subject, policy, config, 0, tmp_path / "tilt.zarr", pacer=WallClockPacer())
    assert policy.tilted and summary["end_reason"] == "did_not_stop"
    assert not [e for e in summary["safety_events"] if e["kind"] in ("speed", "watchdog")]
    episode = Episode(tmp_path / "tilt.zarr")
    t = episode["trace/t"]
    rotations = [matrix_from_rot6d(p[3:9]) for p in episode["trace/pose_desired"]]
    steps = zip(rotations[:-1], rotations[1:], np.diff(t), strict=True)
    angular_speed = [np.linalg.norm(so3_log(a.T @ b)) / dt for a, b, dt in steps]
    assert np.percentile(angular_speed, 99) < 0.2  # rad/s (0.5, the limit, when it oscillated)
    measured = episode["trace/pose_measured"][t > t[-1] - 2.0]
    late = [matrix_from_rot6d(p[3:9]) for p in measured]
    wobble = max(np.degrees(np.linalg.norm(so3_log(late[-1].T @ R))) for R in late)
    assert wobble < 1.0  # degrees over the last 2 s (3.6 when it oscillated)


def test_a_loop_past_the_lag_bound_holds_and_skips_instead_of_running_late(subject, tmp_path):
    policy = IndexedPolicy(think_s=0.0)
    stalled = []

    def stall(t: float) -> None:  # the machine stalls the loop once, for 0.3 s, at 1 s of sim time
        if t >= 1.0 and not stalled:
            stalled.append(t)
            time.sleep(0.3)

    pacer = WallClockPacer()
    config = FAST.model_copy(update={"max_duration_s": 3.0})
    summary = run_scan(subject, policy, config, 0, tmp_path / "lag.zarr", ScanHooks(before_tick=stall), pacer)
    lag_events = [e for e in summary["safety_events"] if e["kind"] == "lag"]
    assert len(lag_events) == 1 and lag_events[0]["response"] == "hold"
    assert lag_events[0]["values"]["lag_s"] > config.safety.max_lag_s
    assert 250 <= pacer.skipped_steps <= 400  # the stall was skipped, not caught up at full speed
    assert sum(lag > config.safety.max_lag_s for lag in pacer.lags_s) == 1  # the next step was on time again
    states = Episode(tmp_path / "lag.zarr")["trace/state"]
    assert 1 in states  # it held (EnvState.HOLDING) and then went on
    assert summary["end_reason"] == "did_not_stop"


def test_a_remote_policy_answers_as_the_policy_itself(subject):
    from ultradp.policies.registry import make_policy
    from ultradp.policies.remote import RemotePolicy
    from ultradp.sim.env import ScanEnv

    env = ScanEnv(subject, EnvConfig(render_camera=False))
    history = [env.reset(3)]
    local, remote = make_policy("vs"), RemotePolicy("vs")  # stateful, with a landmark detector
    try:
        local.reset(3)
        remote.reset(3)
        for _ in range(12):
            a, b = local.act(history), remote.act(history)
            assert a.done == b.done and np.array_equal(a.actions, b.actions)
            assert remote.last_diagnostics == local.last_diagnostics
            if not a.done:
                env.submit(a.actions)
            history.append(env.step())
        assert remote.name == local.name and remote.recorded_config() == local.recorded_config()
        assert (remote.n_exec, remote.mode, remote.checkpoint_hash) == (local.n_exec, local.mode, None)
    finally:
        remote.close()
        env.scene.close()


def test_a_demonstrator_is_not_run_remotely_and_a_bad_spec_names_itself():
    from ultradp.policies.remote import RemotePolicy

    with pytest.raises(ValueError, match="demonstrator"):
        RemotePolicy("expert")
    with pytest.raises(KeyError, match="no-such-policy"):
        RemotePolicy("no-such-policy")


def test_a_recording_that_fails_mid_scan_retracts_and_keeps_what_was_flushed(subject, tmp_path, monkeypatch):
    """The disk fills 3 s into the scan: the next flush fails, the robot retracts (a safety fault,
    not a crash of the loop with the probe on the skin) and the episode opens up to its last flush."""
    import errno

    from ultradp.data.episode import EpisodeWriter
    from ultradp.policies.registry import make_policy

    write = EpisodeWriter._write

    def failing(self, batch, attrs):
        if len(batch.get("obs/t", ())) and batch["obs/t"][-1] > 3.0:
            self._write_error = OSError(errno.ENOSPC, "No space left on device")
            return
        write(self, batch, attrs)

    monkeypatch.setattr(EpisodeWriter, "_write", failing)
    path = tmp_path / "full.zarr"
    summary = run_scan(subject, make_policy("expert"), EnvConfig(max_duration_s=12.0), 0, path)
    assert summary["end_reason"] == "safety:recording" and "No space left" in summary["recording_error"]
    retract = next(e for e in summary["safety_events"] if e["kind"] == "recording")
    assert retract["response"] == "retract" and 3.0 < retract["t"] < 4.35  # the observation after the failed flush
    assert summary["true_peak_fz_n"] < 15.0
    episode = Episode(path)
    assert not episode.complete and 20 <= len(episode) <= 40  # rows up to the last flush that succeeded (≤ 3 s)
    assert episode["obs/t"][-1] <= 3.0 + 1e-9 and len(episode["trace/t"]) == episode.committed["trace/t"]


def test_a_paced_console_scan_of_ultradp_stops_on_its_own_where_the_lockstep_one_does(tmp_path):
    """The shipped UltraDP on one subject and seed, once in lockstep and once paced as the console
    runs it (its policy in a process of its own, asked three Δt ahead): both stop on their own,
    within a few millimetres of each other and of the bifurcation."""
    from ultradp.policies.registry import make_policy
    from ultradp.policies.remote import RemotePolicy
    from ultradp.sim.subject import load_subject

    subject = load_subject("unseen-f1")
    config = EnvConfig(max_duration_s=60.0)
    lockstep = run_scan(subject, make_policy("ultradp"), config, 3, tmp_path / "lockstep.zarr")
    remote = RemotePolicy("ultradp")
    try:
        pacer = WallClockPacer()
        paced = run_scan(subject, remote, config, 3, tmp_path / "paced.zarr", pacer=pacer)
    finally:
        remote.close()
    assert lockstep["end_reason"] == paced["end_reason"] == "policy_stop", (lockstep["end_reason"], paced["end_reason"])
    offsets = [s["verdict"]["stop_offset_m"] for s in (lockstep, paced)]
    assert abs(offsets[0] - offsets[1]) < 0.005 and max(map(abs, offsets)) < 0.010, offsets
    assert not [e for e in paced["safety_events"] if e["response"] == "retract"]
