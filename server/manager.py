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
import signal
import threading
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, Field
from sqlalchemy import select

# The learned policies' torch and torchvision load before MuJoCo's first EGL render (decision 29).
import ultradp.policies.learned  # noqa: F401
from server.db import AuditRow, Database, IdempotencyRow, ScanRow, utcnow
from server.telemetry import Telemetry, jpeg_base64
from ultradp import __version__
from ultradp.control.safety import SafetyLimits
from ultradp.data.episode import jsonable, rgb_uint8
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
    max_lag_ms: float = 0.0
    abort_latency_ms: float | None = None
    abort_sim_delay_ms: float | None = None
    events: list[dict] = field(default_factory=list)

    def metrics(self) -> dict[str, Any]:
        keys = ("sim_time_s", "fz_n", "max_fz_n", "in_contact", "lag_ms", "max_lag_ms", "abort_latency_ms",
                "abort_sim_delay_ms")  # fmt: skip
        return {k: _rounded(getattr(self, k)) for k in keys}


def _rounded(value: Any) -> Any:
    return round(value, 4) if isinstance(value, float) and math.isfinite(value) else value


class ScanManager:
    """See the module docstring. ``policy_factory(spec)`` makes a policy (the registry's).

    The robot's latch and the running scan's abort live in memory first and in the database
    second, so a stop or an abort reaches the loop even while the database is down.
    """

    def __init__(self, db: Database, recordings: Path, pacer: Pacer | None = None, queue_size: int = 4,
                 policy_factory: Callable[[str], Policy] = make_policy, fault_injection: bool = False,
                 telemetry: Telemetry | None = None):  # fmt: skip
        self.db = db
        self.telemetry = telemetry or Telemetry()
        self.view = None  # a server.view.LiveView, set by the app when the 3D view runs
        self.recordings = recordings
        self.pacer = pacer or WallClockPacer()
        self.policy_factory = policy_factory
        self.fault_injection = fault_injection
        self.queue_size = queue_size
        self._pending: deque[ScanJob] = deque()
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._stopped: dict[str, Any] = {"stopped": False}  # the robot's latch (persisted as setting "robot")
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
                log.warning("scan %s was %s when the server stopped: now interrupted", row.id, row.state)
                row.state, row.end_reason, row.ended_at = "interrupted", row.end_reason or "crash", utcnow()
        self._stopped = self.db.get_setting("robot") or {"stopped": False}
        self.recordings.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._loop, name="scan-loop", daemon=True)
        self._thread.start()

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Retract and end the running scan with ``shutdown``, cancel the queue, stop the loop."""
        with self._lock:
            self._closing.set()
            if self._live is not None:
                self._abort = self._abort or self._request("shutdown")
            self._wake.notify_all()
        self._cancel_queue("shutdown")
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------------- requests
    def policy(self, spec: str) -> Policy:
        """The policy of ``spec``, made once and kept (``KeyError``/``ValueError`` name the fault).
        It is made outside the lock: loading a checkpoint must not delay an abort."""
        with self._lock:
            policy = self._policies.get(spec)
        if policy is None:
            policy = self.policy_factory(spec)
            with self._lock:
                if spec not in self._policies and len(self._policies) >= 8:
                    self._policies.pop(next(iter(self._policies)))
                policy = self._policies.setdefault(spec, policy)
        return policy

    def robot(self) -> dict[str, Any]:
        latch, live = self._stopped, self._live
        return {"stopped": bool(latch.get("stopped")), "stopped_at": latch.get("at"), "stopped_by": latch.get("by"),
                "current_scan": live.id if live else None, "queued": len(self._pending),
                "loop_alive": self.alive, "lag_ms": round(live.lag_ms, 3) if live else 0.0,
                "max_lag_ms": round(live.max_lag_ms, 3) if live else 0.0}  # fmt: skip

    def submit(self, subject: Subject, policy_spec: str, options: ScanOptions, caller: str,
               idempotency_key: str | None = None, audit: AuditRow | None = None) -> ScanRow:  # fmt: skip
        """Queue a scan (state ``queued``); in the same transaction its row, the caller's claimed
        ``idempotency_key`` and the ``audit`` entry are written. :class:`Conflict` if the robot
        is stopped or the queue full, :class:`Unavailable` if the scan loop is not running."""
        if options.faults is not None and not self.fault_injection:
            raise FaultInjectionDisabled()
        policy = self.policy(policy_spec)
        with self._lock:
            if not self.alive:
                raise Unavailable("the scan loop is not running; see the server log")
            if self._stopped.get("stopped"):
                raise Conflict("the robot is stopped; POST /api/v1/robot/reset before starting a scan", "robot")
            if self._closing.is_set():
                raise Conflict("the server is shutting down", "robot")
            if len(self._pending) >= self.queue_size:
                raise Conflict(f"the scan queue is full ({self.queue_size} waiting)", "queue")
            scan_id = str(uuid.uuid4())
            row = ScanRow(id=scan_id, state="queued", subject_id=subject.id, subject=subject.model_dump(mode="json"),
                          policy=policy_spec, options=options.model_dump(mode="json"), created_by=caller,
                          software_version=__version__, checkpoint_hash=getattr(policy, "checkpoint_hash", None),
                          recording=str(self.recordings / f"{scan_id}.zarr"), progress=0.0, metrics={},
                          safety_events=[])  # fmt: skip
            with self.db.session() as s:
                s.add(row)
                if idempotency_key is not None:
                    key = s.get(IdempotencyRow, (caller, idempotency_key))
                    key.in_flight, key.scan_id = False, scan_id
                if audit is not None:
                    audit.target = scan_id
                    s.add(audit)
            self._pending.append(ScanJob(scan_id, subject, policy_spec, options, caller, Path(row.recording)))
            self._wake.notify_all()
        self.telemetry.publish_event("state", scan_id, state="queued", end_reason=None)
        return row

    def abort(self, scan_id: str, reason: str = "abort_request") -> str:
        """Abort a queued (→ aborted), running or retracting scan; returns its state after the call."""
        with self._lock:
            live = self._live
            if live is not None and live.id == scan_id:  # from memory: no database in the way
                self._abort = self._abort or self._request(reason)
                return live.state
            row = self.scan_row(scan_id)
            if row.state in TERMINAL:
                raise Conflict(f"scan {scan_id} is already {row.state}", "scan_id")
            self._end(scan_id, "aborted", reason)  # the database first: a failed write changes nothing
            self._pending = deque(job for job in self._pending if job.id != scan_id)
            return "aborted"

    def stop_robot(self, caller: str) -> dict[str, Any]:
        """Latch the robot stopped: retract the running scan (``robot_stop``), cancel the queue.
        The latch and the retract take effect in memory before anything is written."""
        with self._lock:
            if self._live is not None:
                self._abort = self._abort or self._request("robot_stop")
            self._stopped = {"stopped": True, "at": utcnow().isoformat(), "by": caller}
        self.db.put_setting("robot", self._stopped)
        self._cancel_queue("robot_stop")
        return self.robot()

    def reset_robot(self) -> dict[str, Any]:
        """Release the latch once nothing moves; :class:`Conflict` while a scan still retracts."""
        with self._lock:
            if self._live is not None:
                raise Conflict(f"scan {self._live.id} is still {self._live.state}; reset after it ends", "robot")
            self.db.put_setting("robot", {"stopped": False})
            self._stopped = {"stopped": False}
        return self.robot()

    def _request(self, reason: str) -> tuple[str, float, float]:
        env = self._env
        return reason, time.perf_counter(), env.time if env is not None else 0.0

    def heartbeat(self, scan_id: str) -> None:
        with self._lock:
            live = self._live
            if live is None or live.id != scan_id:
                self.scan_row(scan_id)  # 404 for an unknown scan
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
                job = self._next()
                if job is not None:
                    self._run_job(job)
            except Exception:  # never let the loop die (a database outage): log, pause, go on
                log.exception("scan loop error")
                time.sleep(1.0)

    def _next(self) -> ScanJob | None:
        """The next job, now ``running`` and live; None if there is none (or it may not run)."""
        with self._wake:
            if not self._pending:
                self._wake.wait(0.2)
                return None
            job = self._pending.popleft()
            try:
                if self._closing.is_set() or self._stopped.get("stopped"):
                    self._end(job.id, "aborted", "shutdown" if self._closing.is_set() else "robot_stop")
                    return None
                with self.db.session() as s:
                    row = s.scalars(select(ScanRow).where(ScanRow.id == job.id)).one()
                    if row.state != "queued":
                        return None
                    row.state, row.started_at = "running", utcnow()
            except Exception:
                self._pending.appendleft(job)  # the database is down: the job waits for it
                raise
            self._live, self._abort = LiveScan(job.id), None
        self.telemetry.publish_event("state", job.id, state="running", end_reason=None)
        return job

    def _run_job(self, job: ScanJob) -> None:
        summary, end_reason = None, "crash"
        try:
            summary = self._run(job)
            end_reason = summary["end_reason"]
        except Exception as error:  # the scan ends as a crash, its recording kept; the loop goes on
            log.error("scan %s crashed: %s\n%s", job.id, error, traceback.format_exc())
        finally:
            self._finish(job.id, end_reason, summary)
            with self._lock:
                self._live, self._env, self._abort = None, None, None

    def _run(self, job: ScanJob) -> dict[str, Any]:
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
            if self.view is not None:
                self.view.show_subject(job.id, env.scene.neck.world_from_subject, *env.scene.neck.mesh())
            self.pacer.start()

        def before_tick(t: float) -> None:
            self.pacer.wait_until(t)
            env = env_ref[0]
            if faults and t >= faults.at_s:
                self._inject(env, faults)
            if (options.heartbeat_timeout_s and self._abort is None
                    and time.perf_counter() - self._heartbeat > options.heartbeat_timeout_s):  # fmt: skip
                with self._lock:  # a user's abort that just arrived wins
                    self._abort = self._abort or ("safety:heartbeat", time.perf_counter(), t)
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
            live.max_lag_ms = max(live.max_lag_ms, live.lag_ms)
            for event in env.events[len(live.events) :]:
                self.telemetry.publish_event("safety", job.id, event=jsonable(event.as_dict()))
            live.events = [e.as_dict() for e in env.events]
            state = "retracting" if env.state >= EnvState.RETRACTING else "running"
            changed = state != live.state
            live.state = state
            if changed:
                self.telemetry.publish_event("state", job.id, state=state, end_reason=None)
            stream, view = self.telemetry.frame_due(), self.view is not None and self.view.due()
            rgb = rgb_uint8(obs.rgbd) if stream or view else None  # once, for whoever watches
            if stream:
                frame = _frame(job.id, live, obs, env, rgb)
                self.telemetry.publish_frame({**frame, "artery_column": artery_column(policy)})
            if view:
                self.view.update(env.scene.joint_state().q, obs.pose, obs.us, rgb, obs.t, float(obs.wrench[2]),
                                 float(env.reference.force_n), state, live.progress, live.events,
                                 artery_column(policy))  # fmt: skip
            now = time.perf_counter()
            if changed or now - last_write[0] >= 0.5:
                last_write[0] = now
                self._publish(live)

        return run_scan(job.subject, policy, config, options.seed, job.recording,
                        ScanHooks(on_start, before_tick, on_observation))  # fmt: skip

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
    def scan_row(self, scan_id: str) -> ScanRow:
        """The scan's database row; :class:`NotFound` naming ``scan_id``."""
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).first()
        if row is None:
            raise NotFound(f"no scan {scan_id!r}", "scan_id")
        return row

    def _publish(self, live: LiveScan) -> None:
        """Write the live state; best effort (the scan goes on through a database outage)."""
        try:
            with self.db.session() as s:
                row = s.scalars(select(ScanRow).where(ScanRow.id == live.id)).one()
                row.state, row.progress = live.state, live.progress
                row.metrics, row.safety_events = jsonable(live.metrics()), jsonable(live.events)
        except Exception as error:
            log.warning("scan %s: live state not written (%s)", live.id, error)

    def _finish(self, scan_id: str, end_reason: str, summary: dict | None) -> None:
        """Write the terminal state; retried while the database is down (up to a minute)."""
        log.info("scan %s ended: %s (%s)", scan_id, terminal_state(end_reason), end_reason)
        self.telemetry.publish_event("state", scan_id, state=terminal_state(end_reason), end_reason=end_reason)
        live = self._live
        for attempt in range(60):
            try:
                with self.db.session() as s:
                    row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).one()
                    row.state, row.end_reason, row.ended_at = terminal_state(end_reason), end_reason, utcnow()
                    if live is not None:
                        row.progress, row.metrics = live.progress, jsonable(live.metrics())
                        row.safety_events = jsonable(live.events)
                    if summary is not None:
                        row.summary = jsonable(summary)
                        row.safety_events = jsonable(summary["safety_events"])
                return
            except Exception as error:
                log.warning("scan %s: terminal state not written, attempt %d (%s)", scan_id, attempt + 1, error)
                time.sleep(1.0)

    def _end(self, scan_id: str, state: str, end_reason: str) -> None:
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).one()
            row.state, row.end_reason, row.ended_at = state, end_reason, utcnow()
        self.telemetry.publish_event("state", scan_id, state=state, end_reason=end_reason)

    def _cancel_queue(self, reason: str) -> None:
        """End every queued scan ``aborted`` with ``reason``; a job leaves the queue once its row says so."""
        with self._lock:
            jobs = list(self._pending)
        for job in jobs:
            self._end(job.id, "aborted", reason)
            with self._lock:
                self._pending = deque(j for j in self._pending if j.id != job.id)


def artery_column(policy: Policy) -> float | None:
    """The image column where the policy's landmark network last found the artery (learned
    policies report it in ``last_diagnostics``); None without a detection or a detector."""
    column = (getattr(policy, "last_diagnostics", None) or {}).get("landmark_column")
    return float(column) if column is not None and math.isfinite(column) else None


def _frame(scan_id: str, live: LiveScan, obs: Observation, env: ScanEnv, rgb: np.ndarray) -> dict[str, Any]:
    """One telemetry frame: the images as JPEG, the force and torque now, the live metrics."""
    return {"scan_id": scan_id, "t": obs.t, "state": live.state, "progress": round(live.progress, 4),
            "ultrasound_jpeg": jpeg_base64(obs.us), "camera_jpeg": jpeg_base64(rgb),
            "fz_n": jsonable(float(obs.wrench[2])), "fz_desired_n": jsonable(float(env.reference.force_n)),
            "torque_nm": jsonable([float(v) for v in obs.wrench[3:]]), "metrics": jsonable(live.metrics())}  # fmt: skip


class Unavailable(Exception):
    """A dependency of the request is down (503 with Retry-After)."""


class FaultInjectionDisabled(Exception):
    """``options.faults`` on a server that was not started with fault injection."""
