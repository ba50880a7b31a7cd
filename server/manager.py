"""The scan manager: one robot, one scan at a time, in its own thread (brief §10).

The thread takes scans from a bounded queue and runs each through the library's one scan path,
:func:`ultradp.scan.run_scan`, with :class:`~ultradp.scan.ScanHooks` that

- pace every 1 kHz control step to the wall clock (:class:`WallClockPacer`; tests inject
  :class:`Unpaced`); the simulated clock waits for the policy as in ``ultradp scan``, so a
  console scan is the same episode as the command line's for the same seed;
- deliver an abort, a robot stop, a lost heartbeat or a shutdown at the start of the next
  step, where :meth:`ScanEnv.request_abort` turns it into a retract, and measure the wall-clock
  latency from the request's arrival to that step;
- publish the live state (state, progress, force, lag) and write it to the database at most
  twice a second; state changes are written at once.

States: ``queued → running → retracting → succeeded | aborted | failed``; ``queued → aborted``
cancels without motion; scans found non-terminal at start become ``interrupted``. Fault
injection (:class:`FaultPlan`) reaches the sensor, the policy, the client's heartbeat and the
process itself, for the tests and the reliability campaign; a server accepts it only when
started with fault injection enabled.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import signal
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, Field
from sqlalchemy import select

# The learned policies' torch and torchvision load before MuJoCo's first EGL render (decision 29).
import ultradp.policies.learned  # noqa: F401
from server.db import Database, ScanRow, utcnow
from ultradp import __version__
from ultradp.control.safety import SafetyLimits
from ultradp.policies.base import Policy, PolicyOutput
from ultradp.policies.registry import make_policy
from ultradp.scan import ScanHooks, run_scan, scan_config
from ultradp.sim.env import EnvConfig, EnvState, Observation, ScanEnv
from ultradp.sim.subject import Subject

log = logging.getLogger("ultradp.server.manager")

TERMINAL = ("succeeded", "aborted", "failed", "interrupted")
ACTIVE = ("queued", "running", "retracting")
ABORTING_REASONS = ("abort_request", "robot_stop", "shutdown")


def terminal_state(end_reason: str) -> str:
    """The terminal state of a scan that ended with ``end_reason``: ``succeeded`` when the run
    ended normally (the policy stopped), ``aborted`` when someone or something stopped it,
    ``failed`` otherwise (a safety response, the time limit, a crash)."""
    if end_reason in ("completed", "policy_stop"):
        return "succeeded"
    if end_reason in ABORTING_REASONS:
        return "aborted"
    return "failed"


def current_limits(db: Database) -> SafetyLimits:
    """The safety limits in force: brief §7's defaults, tightened by ``PUT /safety``."""
    return SafetyLimits.from_json(json.dumps(db.get_setting("safety") or {}), source="safety settings")


class Conflict(Exception):
    """The request is valid but the robot's or the scan's state refuses it (409)."""

    def __init__(self, detail: str, field: str):
        super().__init__(detail)
        self.detail, self.field = detail, field


class NotFound(Exception):
    def __init__(self, detail: str, field: str):
        super().__init__(detail)
        self.detail, self.field = detail, field


# ---------------------------------------------------------------------------------------- pacing
class Pacer(Protocol):
    def start(self) -> None:
        """A scan begins: sim time 0 is now."""

    def wait_until(self, sim_t: float) -> None:
        """Return when the wall clock has reached ``sim_t`` (s) of the scan."""

    @property
    def lag_s(self) -> float:
        """How far the simulation is behind the wall clock now (s)."""


class Unpaced:
    """No pacing: the scan runs as fast as the machine allows (tests, replays)."""

    lag_s = 0.0

    def start(self) -> None:
        pass

    def wait_until(self, sim_t: float) -> None:
        pass


class WallClockPacer:
    """Sim time follows the wall clock: each step waits until its time has come. A simulation
    that falls behind (while the policy thinks) runs unpaced until it catches up; one more than
    ``resync_s`` behind is re-anchored rather than replayed at full speed."""

    def __init__(self, resync_s: float = 0.5):
        self.resync_s = resync_s
        self.lag_s = 0.0
        self.resyncs = 0
        self._origin = 0.0

    def start(self) -> None:
        self._origin = time.perf_counter()
        self.lag_s, self.resyncs = 0.0, 0

    def wait_until(self, sim_t: float) -> None:
        ahead = self._origin + sim_t - time.perf_counter()
        if ahead > 0.0005:
            time.sleep(ahead)
            ahead = 0.0
        self.lag_s = -ahead if ahead < 0 else 0.0
        if self.lag_s > self.resync_s:
            self._origin += self.lag_s
            self.resyncs += 1


# ------------------------------------------------------------------------------- fault injection
class FaultPlan(BaseModel):
    """Faults to inject into one scan from sim time ``at_s`` (accepted only by a server started
    with fault injection enabled)."""

    model_config = {"extra": "forbid"}
    at_s: float = Field(1.0, ge=0.0, le=300.0, description="sim time when the faults begin (s)")
    sensor: Literal["wrench_nan", "wrench_frozen"] | None = Field(
        None, description="the F/T reading becomes NaN, or freezes at its last value (stale)"
    )
    policy: Literal["raise", "nan", "silent"] | None = Field(
        None, description="the policy raises, returns NaN actions, or returns nothing"
    )
    client: Literal["silent"] | None = Field(None, description="the client's heartbeats stop reaching the loop")
    process: Literal["crash", "kill"] | None = Field(
        None, description="the scan loop raises (a crash), or the server process is SIGKILLed"
    )


class FaultyPolicy:
    """A policy whose outputs turn faulty from ``at_s``: the policy fault hook."""

    def __init__(self, policy: Policy, kind: str, at_s: float):
        self.inner, self.kind, self.at_s = policy, kind, at_s
        self.name = policy.name

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def reset(self, seed: int | None) -> None:
        self.inner.reset(seed)

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        out = self.inner.act(history)
        if history[-1].t < self.at_s or out.done:
            return out
        if self.kind == "raise":
            raise RuntimeError("injected policy fault")
        if self.kind == "nan":
            return PolicyOutput(np.full_like(out.actions, np.nan))
        return PolicyOutput(None)


# ---------------------------------------------------------------------------------------- scans
class ScanOptions(BaseModel):
    """How a scan runs (the body's ``options``)."""

    model_config = {"extra": "forbid"}
    seed: int = Field(0, ge=0, le=2**31 - 1, description="the trial's seed (placement, breathing, noise)")
    max_duration_s: float = Field(90.0, ge=1.0, le=300.0, description="a scan still running then ends did_not_stop")
    heartbeat_timeout_s: float | None = Field(
        None, gt=0.0, le=60.0, description="require POST /scans/{id}/heartbeat at least this often (wall s)"
    )
    faults: FaultPlan | None = Field(None, description="fault injection (servers started with it enabled only)")


@dataclass
class ScanJob:
    id: str
    subject: Subject
    policy: str
    options: ScanOptions
    caller: str
    recording: Path


@dataclass
class LiveScan:
    """What the loop publishes about the scan it runs (read by the API)."""

    id: str
    state: str = "running"
    sim_time_s: float = 0.0
    progress: float = 0.0
    fz_n: float = 0.0
    max_fz_n: float = 0.0
    in_contact: bool = False
    lag_ms: float = 0.0
    abort_latency_ms: float | None = None
    abort_sim_delay_ms: float | None = None
    events: list[dict] = field(default_factory=list)

    def metrics(self) -> dict[str, Any]:
        keys = ("sim_time_s", "fz_n", "max_fz_n", "in_contact", "lag_ms", "abort_latency_ms", "abort_sim_delay_ms")
        return {k: _rounded(getattr(self, k)) for k in keys}


def _rounded(value: Any) -> Any:
    return round(value, 4) if isinstance(value, float) and math.isfinite(value) else value


class ScanManager:
    """See the module docstring. ``policy_factory(spec)`` makes a policy (the registry's)."""

    def __init__(self, db: Database, recordings: Path, pacer: Pacer | None = None, queue_size: int = 4,
                 policy_factory: Callable[[str], Policy] = make_policy, fault_injection: bool = False):  # fmt: skip
        self.db = db
        self.recordings = recordings
        self.pacer = pacer or WallClockPacer()
        self.policy_factory = policy_factory
        self.fault_injection = fault_injection
        self._queue: queue.Queue[ScanJob] = queue.Queue(maxsize=queue_size)
        self._lock = threading.RLock()
        self._live: LiveScan | None = None
        # (end reason, perf_counter and sim time at the request) of the abort for the running scan
        self._abort: tuple[str, float, float] | None = None
        self._env: ScanEnv | None = None
        self._heartbeat = 0.0
        self._heartbeats_lost = False  # the client fault hook: heartbeats stop reaching the loop
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._policies: dict[str, Policy] = {}

    # -------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Mark every scan left non-terminal by a previous process ``interrupted``; start the loop."""
        with self.db.session() as s:
            for row in s.scalars(select(ScanRow).where(ScanRow.state.in_(ACTIVE))):
                row.state, row.end_reason, row.ended_at = "interrupted", row.end_reason or "crash", utcnow()
                log.warning("scan %s was %s when the server stopped: now interrupted", row.id, row.state)
        self.recordings.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._loop, name="scan-loop", daemon=True)
        self._thread.start()

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Retract and end the running scan with ``shutdown``, cancel the queue, stop the loop."""
        with self._lock:
            self._closing.set()
            self._cancel_queue("shutdown")
            if self._live is not None:
                self._abort = self._abort or self._request("shutdown")
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------------- requests
    def policy(self, spec: str) -> Policy:
        """The policy of ``spec``, made once and kept (``KeyError``/``ValueError`` name the fault)."""
        with self._lock:
            if spec not in self._policies:
                if len(self._policies) >= 8:
                    self._policies.pop(next(iter(self._policies)))
                self._policies[spec] = self.policy_factory(spec)
            return self._policies[spec]

    def robot(self) -> dict[str, Any]:
        latch = self.db.get_setting("robot") or {"stopped": False}
        live = self._live
        return {"stopped": bool(latch.get("stopped")), "stopped_at": latch.get("at"), "stopped_by": latch.get("by"),
                "current_scan": live.id if live else None, "queued": self._queue.qsize(),
                "loop_alive": self.alive}  # fmt: skip

    def submit(self, subject: Subject, policy_spec: str, options: ScanOptions, caller: str) -> ScanRow:
        """Queue a scan (state ``queued``); :class:`Conflict` if the robot is stopped or the queue full."""
        if options.faults is not None and not self.fault_injection:
            raise FaultInjectionDisabled()
        policy = self.policy(policy_spec)
        with self._lock:
            if self.robot()["stopped"]:
                raise Conflict("the robot is stopped; POST /api/v1/robot/reset before starting a scan", "robot")
            if self._closing.is_set():
                raise Conflict("the server is shutting down", "robot")
            if self._queue.full():
                raise Conflict(f"the scan queue is full ({self._queue.maxsize} waiting)", "queue")
            scan_id = str(uuid.uuid4())
            row = ScanRow(id=scan_id, state="queued", subject_id=subject.id, subject=subject.model_dump(mode="json"),
                          policy=policy_spec, options=options.model_dump(mode="json"), created_by=caller,
                          software_version=__version__, checkpoint_hash=getattr(policy, "checkpoint_hash", None),
                          recording=str(self.recordings / f"{scan_id}.zarr"), progress=0.0, metrics={},
                          safety_events=[])  # fmt: skip
            with self.db.session() as s:
                s.add(row)
            self._queue.put_nowait(ScanJob(scan_id, subject, policy_spec, options, caller, Path(row.recording)))
        return row

    def abort(self, scan_id: str, reason: str = "abort_request") -> str:
        """Abort a queued (→ aborted), running or retracting scan; returns its state after the call."""
        with self._lock:
            row = self._row(scan_id)
            if row.state in TERMINAL:
                raise Conflict(f"scan {scan_id} is already {row.state}", "scan_id")
            live = self._live
            if live is not None and live.id == scan_id:
                self._abort = self._abort or self._request(reason)
                return live.state
            self._end(scan_id, "aborted", reason)
            return "aborted"

    def stop_robot(self, caller: str) -> dict[str, Any]:
        """Latch the robot stopped: cancel the queue, retract the running scan (``robot_stop``)."""
        with self._lock:
            self.db.put_setting("robot", {"stopped": True, "at": utcnow().isoformat(), "by": caller})
            self._cancel_queue("robot_stop")
            if self._live is not None:
                self._abort = self._abort or self._request("robot_stop")
        return self.robot()

    def reset_robot(self) -> dict[str, Any]:
        """Release the latch once nothing moves; :class:`Conflict` while a scan still retracts."""
        with self._lock:
            if self._live is not None:
                raise Conflict(f"scan {self._live.id} is still {self._live.state}; reset after it ends", "robot")
            self.db.put_setting("robot", {"stopped": False})
        return self.robot()

    def _request(self, reason: str) -> tuple[str, float, float]:
        env = self._env
        return reason, time.perf_counter(), env.time if env is not None else 0.0

    def heartbeat(self, scan_id: str) -> None:
        with self._lock:
            live = self._live
            if live is None or live.id != scan_id:
                self._row(scan_id)  # 404 for an unknown scan
                raise Conflict(f"scan {scan_id} is not running", "scan_id")
            if not self._heartbeats_lost:
                self._heartbeat = time.perf_counter()

    def live(self, scan_id: str) -> LiveScan | None:
        live = self._live
        return live if live is not None and live.id == scan_id else None

    # -------------------------------------------------------------------- the loop
    def _loop(self) -> None:
        while not self._closing.is_set():
            try:
                job = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            with self._lock:
                if self._row(job.id).state != "queued" or self._closing.is_set():
                    continue  # cancelled while it waited
                self._live = LiveScan(job.id)
                self._abort = None
                with self.db.session() as s:
                    row = s.scalars(select(ScanRow).where(ScanRow.id == job.id)).one()
                    row.state, row.started_at = "running", utcnow()
            try:
                self._run(job)
            except Exception as error:  # the loop survives; the scan ends as a crash, its recording kept
                log.error("scan %s crashed: %s\n%s", job.id, error, traceback.format_exc())
                self._finish(job.id, "crash", None)
            finally:
                with self._lock:
                    self._live, self._env, self._abort = None, None, None

    def _run(self, job: ScanJob) -> None:
        live, options, faults = self._live, job.options, job.options.faults
        policy = self.policy(job.policy)
        if faults and faults.policy:
            policy = FaultyPolicy(policy, faults.policy, faults.at_s)
        limits = current_limits(self.db)
        config = scan_config(policy, EnvConfig(max_duration_s=options.max_duration_s, safety=limits))
        env_ref: list[ScanEnv] = []
        self._heartbeat, self._heartbeats_lost = time.perf_counter(), False
        last_write = [0.0]
        start_offset = [math.nan]

        def on_start(env: ScanEnv) -> None:
            env_ref.append(env)
            self._env = env
            self.pacer.start()

        def before_tick(t: float) -> None:
            self.pacer.wait_until(t)
            env = env_ref[0]
            if faults and t >= faults.at_s:
                self._inject(env, faults)
            if (options.heartbeat_timeout_s and self._abort is None
                    and time.perf_counter() - self._heartbeat > options.heartbeat_timeout_s):  # fmt: skip
                self._abort = ("safety:heartbeat", time.perf_counter(), t)
            abort = self._abort
            if abort is not None and live.abort_latency_ms is None and env.state < EnvState.RETRACTING:
                env.request_abort(abort[0])  # this step commands the retract
                live.abort_latency_ms = (time.perf_counter() - abort[1]) * 1e3
                live.abort_sim_delay_ms = (t - abort[2]) * 1e3

        def on_observation(env: ScanEnv, obs: Observation) -> None:
            truth = env.truth
            if math.isnan(start_offset[0]):
                start_offset[0] = truth.bifurcation_offset_m
            if start_offset[0] < 0:
                live.progress = float(np.clip(1.0 - truth.bifurcation_offset_m / start_offset[0], 0.0, 1.0))
            live.sim_time_s, live.fz_n = obs.t, float(obs.wrench[2])
            live.max_fz_n = max(live.max_fz_n, live.fz_n) if math.isfinite(live.fz_n) else live.max_fz_n
            live.in_contact = truth.contact_fraction > 0
            live.lag_ms = self.pacer.lag_s * 1e3
            live.events = [e.as_dict() for e in env.events]
            state = "retracting" if env.state >= EnvState.RETRACTING else "running"
            changed = state != live.state
            live.state = state
            now = time.perf_counter()
            if changed or now - last_write[0] >= 0.5:
                last_write[0] = now
                self._publish(live)

        summary = run_scan(job.subject, policy, config, options.seed, job.recording,
                           ScanHooks(on_start, before_tick, on_observation))  # fmt: skip
        self._env = None
        self._finish(job.id, summary["end_reason"], summary)

    def _inject(self, env: ScanEnv, faults: FaultPlan) -> None:
        if faults.process == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if faults.process == "crash":
            raise RuntimeError("injected crash of the scan loop")
        if faults.client == "silent":
            self._heartbeats_lost = True
        if faults.sensor and "wrench" not in env._faults:
            if faults.sensor == "wrench_nan":
                env.inject_sensor_fault("wrench", lambda t, w: np.full_like(w, np.nan))
            else:
                frozen = env.last_wrench.copy()
                env.inject_sensor_fault("wrench", lambda t, w: frozen.copy())

    # -------------------------------------------------------------------- records
    def _row(self, scan_id: str) -> ScanRow:
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).first()
        if row is None:
            raise NotFound(f"no scan {scan_id!r}", "scan_id")
        return row

    def _publish(self, live: LiveScan) -> None:
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == live.id)).one()
            row.state, row.progress = live.state, live.progress
            row.metrics, row.safety_events = live.metrics(), live.events

    def _finish(self, scan_id: str, end_reason: str, summary: dict | None) -> None:
        log.info("scan %s ended: %s (%s)", scan_id, terminal_state(end_reason), end_reason)
        live = self._live
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).one()
            row.state, row.end_reason, row.ended_at = terminal_state(end_reason), end_reason, utcnow()
            if live is not None:
                row.progress, row.metrics, row.safety_events = live.progress, live.metrics(), live.events
            if summary is not None:
                row.summary = _jsonable(summary)
                row.safety_events = _jsonable(summary["safety_events"])

    def _end(self, scan_id: str, state: str, end_reason: str) -> None:
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).one()
            row.state, row.end_reason, row.ended_at = state, end_reason, utcnow()

    def _cancel_queue(self, reason: str) -> None:
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                return
            if self._row(job.id).state == "queued":
                self._end(job.id, "aborted", reason)


class FaultInjectionDisabled(Exception):
    """``options.faults`` on a server that was not started with fault injection."""


def _jsonable(value: Any) -> Any:
    from ultradp.data.episode import jsonable

    return jsonable(value)
