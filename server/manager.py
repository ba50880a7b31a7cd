"""The scan manager: one robot, one scan at a time (docs/api.md).

A thread of the server takes scans from a bounded queue and hands each to the robot process
(:mod:`server.robot`), which runs it through the library's one scan path,
:func:`ultradp.scan.run_scan`, paced to the wall clock with the policy thinking while the robot
moves (a server started ``--unpaced``, the tests', runs in lockstep instead: the same episode as
``ultradp scan``'s for the same seed). The thread

- writes an abort, a robot stop or a shutdown into the memory the loop reads at the start of
  every 1 kHz step, where :meth:`ScanEnv.request_abort` turns it into a retract; the loop
  measures the wall-clock latency from the request's arrival to that step;
- follows the loop's messages: the live state (state, progress, force, lag and its p99,
  skipped steps), written to the database at most twice a second and at once on a state
  change; state changes and safety events, published as numbered telemetry events; frames
  for the telemetry stream and updates of the 3D view, which the loop sends only while
  someone watches.

States: ``queued → running → retracting → succeeded | aborted | failed``; ``queued → aborted``
cancels without motion; scans found non-terminal at start become ``interrupted``. Fault
injection (:class:`~server.robot.FaultPlan`) reaches the sensor, the policy, the client's
heartbeat and the process itself, for the tests and the reliability campaign; a server accepts
it only when started with fault injection enabled. A robot process that dies ends its scan
``failed``/``crash`` and is started again.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select

from server.db import AuditRow, Database, IdempotencyRow, ScanRow, utcnow
from server.robot import LiveScan, RobotProcess
from server.schemas import ScanOptions
from server.telemetry import Telemetry
from server.view import ViewFrame
from ultradp import __version__
from ultradp.control.safety import SafetyLimits
from ultradp.data.episode import jsonable
from ultradp.documents import DocumentError
from ultradp.policies.registry import PolicyDescription
from ultradp.sim.subject import Subject
from ultradp.task import OPERATOR_ENDS

log = logging.getLogger("ultradp.server.manager")

TERMINAL = ("succeeded", "aborted", "failed", "interrupted")
ACTIVE = ("queued", "running", "retracting")
READY_TIMEOUT_S = 120.0  # the robot process loads torch, the policies' code and the compiled numerics


def terminal_state(end_reason: str) -> str:
    """The terminal state of a scan that ended with ``end_reason``: ``succeeded`` when the run
    ended normally (the policy stopped), ``aborted`` when someone or something stopped it,
    ``failed`` otherwise (a safety response, the time limit, a crash)."""
    if end_reason in ("completed", "policy_stop"):
        return "succeeded"
    if end_reason in OPERATOR_ENDS:
        return "aborted"
    return "failed"


def current_limits(db: Database) -> SafetyLimits:
    """The safety limits in force: docs/control.md's defaults, tightened by ``PUT /safety``.
    Stored limits that no longer validate (set before a bound rose) are a :class:`Conflict`: no
    scan runs on them until an administrator restores the defaults (``POST /safety/defaults``)."""
    try:
        return SafetyLimits.from_json(json.dumps(db.get_setting("safety") or {}), source="safety settings")
    except DocumentError as error:
        raise Conflict(
            f"the stored safety limits are no longer valid ({'; '.join(m for _, m in error.problems)}); "
            "POST /api/v1/safety/defaults restores the defaults",
            "safety",
        ) from None


class Conflict(Exception):
    """The request is valid but the robot's or the scan's state refuses it (409)."""

    def __init__(self, detail: str, field: str):
        super().__init__(detail)
        self.detail, self.field = detail, field


class NotFound(Exception):
    def __init__(self, detail: str, field: str):
        super().__init__(detail)
        self.detail, self.field = detail, field


# ---------------------------------------------------------------------------------------- scans
@dataclass
class ScanJob:
    id: str
    subject: Subject
    policy: str
    options: ScanOptions
    caller: str
    recording: Path


class ScanManager:
    """See the module docstring.

    The robot's latch and the running scan's abort live in memory first and in the database
    second, so a stop or an abort reaches the loop even while the database is down.
    """

    def __init__(
        self,
        db: Database,
        recordings: Path,
        paced: bool = True,
        queue_size: int = 4,
        fault_injection: bool = False,
        telemetry: Telemetry | None = None,
        default_policy: str | None = None,
    ):
        self.db = db
        self.telemetry = telemetry or Telemetry()
        self.view = None  # a server.view.LiveView, set by the app when the 3D view runs
        self.on_ended: Callable[[ScanRow], None] | None = None  # told of every scan that ends (webhooks)
        self.recordings = recordings
        self.robot_process = RobotProcess(paced, default_policy)  # it loads and warms the default policy
        self.fault_injection = fault_injection
        self.queue_size = queue_size
        self._pending: deque[ScanJob] = deque()
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._stopped: dict[str, Any] = {"stopped": False}  # the robot's latch (persisted as setting "robot")
        self._live: LiveScan | None = None
        self._abort: str | None = None  # the end reason of the abort requested for the running scan
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    # -------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Mark every scan left non-terminal by a previous process ``interrupted``; start the loop."""
        with self.db.session() as s:
            for row in s.scalars(select(ScanRow).where(ScanRow.state.in_(ACTIVE))):
                log.warning("scan %s was %s when the server stopped: now interrupted", row.id, row.state)
                row.state, row.ended_at = "interrupted", utcnow()  # how it ended is not known: no end reason
        self._stopped = self.db.get_setting("robot") or {"stopped": False}
        self.recordings.mkdir(parents=True, exist_ok=True)
        self.robot_process.start()
        self._thread = threading.Thread(target=self._loop, name="scan-loop", daemon=True)
        self._thread.start()

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Retract and end the running scan with ``shutdown``, cancel the queue, stop the loop."""
        with self._lock:
            self._closing.set()
            if self._live is not None:
                self._request_abort("shutdown")
            self._wake.notify_all()
        self._cancel_queue("shutdown")
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.robot_process.stop()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------------- requests
    def robot(self) -> dict[str, Any]:
        latch, live = self._stopped, self._live
        return {
            "stopped": bool(latch.get("stopped")),
            "stopped_at": latch.get("at"),
            "stopped_by": latch.get("by"),
            "current_scan": live.id if live else None,
            "queued": len(self._pending),
            "loop_alive": self.alive,
            "paced": self.robot_process.paced,
            **{k: round(getattr(live, k), 3) if live else 0.0 for k in ("lag_ms", "max_lag_ms", "lag_p99_ms")},
            "skipped_steps": live.skipped_steps if live else 0,
        }

    def submit(
        self,
        subject: Subject,
        policy: PolicyDescription,
        options: ScanOptions,
        caller: str,
        idempotency_key: str | None = None,
        audit: AuditRow | None = None,
    ) -> ScanRow:
        """Queue a scan of ``policy`` (a spec validated by :func:`~ultradp.policies.registry.describe`;
        state ``queued``); in the same transaction its row, the caller's claimed
        ``idempotency_key`` and the ``audit`` entry are written. :class:`Conflict` if the robot
        is stopped or the queue full, :class:`Unavailable` if the scan loop is not running."""
        if options.faults is not None and not self.fault_injection:
            raise FaultInjectionDisabled()
        with self._lock:
            if not self.alive:
                raise Unavailable("the scan loop is not running; see the server log")
            if self._stopped.get("stopped"):
                raise Conflict("the robot is stopped; POST /api/v1/robot/reset before starting a scan", "robot")
            if self._closing.is_set():
                raise Conflict("the server is shutting down", "robot")
            if len(self._pending) >= self.queue_size:
                raise Conflict(f"the scan queue is full ({self.queue_size} waiting)", "queue")
            current_limits(self.db)  # a scan never queues on limits it could not run with
            scan_id = str(uuid.uuid4())
            row = ScanRow(
                id=scan_id,
                state="queued",
                subject_id=subject.id,
                subject=subject.model_dump(mode="json"),
                policy=policy.spec,
                options=options.model_dump(mode="json"),
                created_by=caller,
                software_version=__version__,
                checkpoint_hash=policy.checkpoint_hash,
                recording=str(self.recordings / f"{scan_id}.zarr"),
                progress=0.0,
                metrics={},
                safety_events=[],
            )
            with self.db.session() as s:
                s.add(row)
                if idempotency_key is not None:
                    key = s.get(IdempotencyRow, (caller, idempotency_key))
                    key.in_flight, key.scan_id = False, scan_id
                if audit is not None:
                    audit.target = scan_id
                    s.add(audit)
            self._pending.append(ScanJob(scan_id, subject, policy.spec, options, caller, Path(row.recording)))
            self._wake.notify_all()
        self.telemetry.publish_event("state", scan_id, state="queued", end_reason=None)
        return row

    def abort(self, scan_id: str, reason: str = "abort_request") -> str:
        """Abort a queued (→ aborted), running or retracting scan; returns the state it is in
        now: ``aborted`` (a queued one), ``retracting`` (a live one: its loop retracts at its next
        1 ms step, before anyone could read another state)."""
        with self._lock:
            live = self._live
            if live is not None and live.id == scan_id:  # from memory: no database in the way
                self._request_abort(reason)
                return "retracting"
            row = self.scan_row(scan_id)
            if row.state in TERMINAL:
                raise Conflict(f"scan {scan_id} is already {row.state}", "scan_id")
            self._end(scan_id, "aborted", reason)  # the database first: a failed write changes nothing
            self._pending = deque(job for job in self._pending if job.id != scan_id)
            return "aborted"

    def abort_all(self, reason: str = "abort_request") -> dict[str, Any]:
        """Abort whatever the robot does, whatever a client believes it does: the running scan
        retracts, every queued scan ends ``aborted``; no latch, so the next scan may be started at
        once. All under the lock, so the loop cannot start a queued scan in between. The robot's
        status, with ``aborted`` (the running scan's id or None) and ``cancelled`` (queued ids)."""
        with self._lock:
            live = self._live
            if live is not None:
                self._request_abort(reason)
            cancelled = []
            for job in list(self._pending):
                self._end(job.id, "aborted", reason)  # the database first, as in abort()
                self._pending = deque(j for j in self._pending if j.id != job.id)
                cancelled.append(job.id)
            return {**self.robot(), "aborted": live.id if live else None, "cancelled": cancelled}

    @contextlib.contextmanager
    def between_scans(self) -> Iterator[None]:
        """Hold the robot idle for a settings change: :class:`Conflict` if a scan runs or waits;
        none can be queued or started until the block ends."""
        with self._lock:
            if self._live is not None or self._pending:
                raise Conflict("safety settings change only between scans", "robot")
            yield

    def stop_robot(self, caller: str) -> dict[str, Any]:
        """Latch the robot stopped: retract the running scan (``robot_stop``), cancel the queue.
        The latch and the retract take effect in memory before anything is written."""
        with self._lock:
            if self._live is not None:
                self._request_abort("robot_stop")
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

    def _request_abort(self, reason: str) -> None:
        """The running scan's abort, in the memory its loop reads every step (the first reason wins)."""
        self._abort = self._abort or reason
        self.robot_process.shared.request_abort(reason)

    def heartbeat(self, scan_id: str) -> None:
        with self._lock:
            live = self._live
            if live is None or live.id != scan_id:
                self.scan_row(scan_id)  # 404 for an unknown scan
                raise Conflict(f"scan {scan_id} is not running", "scan_id")
            self.robot_process.shared.heartbeat.value = time.perf_counter()

    def live(self, scan_id: str) -> LiveScan | None:
        live = self._live
        return live if live is not None and live.id == scan_id else None

    # -------------------------------------------------------------------- the loop
    def _loop(self) -> None:
        while not self._closing.is_set():
            try:
                if not self.robot_process.wait_ready(READY_TIMEOUT_S):
                    log.error("the robot process did not start; starting it again")
                    self.robot_process.stop()
                    self.robot_process.start()
                    continue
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
            self.robot_process.prepare()  # from here an abort reaches the loop
        self.telemetry.publish_event("state", job.id, state="running", end_reason=None)
        return job

    def _run_job(self, job: ScanJob) -> None:
        summary, end_reason = None, "crash"
        try:
            summary = self._run(job)
            end_reason = summary["end_reason"]
        except Exception as error:  # the scan ends as a crash, its recording kept; the loop goes on
            log.error("scan %s crashed: %s", job.id, error)
        finally:
            self._finish(job.id, end_reason, summary)
            with self._lock:
                self._live, self._abort = None, None

    def _run(self, job: ScanJob) -> dict[str, Any]:
        """Hand the job to the robot process and follow its messages until the scan ends."""
        live, robot = self._live, self.robot_process
        robot.run(
            {
                "id": job.id,
                "subject": job.subject,
                "policy": job.policy,
                "options": job.options,
                "recording": str(job.recording),
                "limits": current_limits(self.db),
            }
        )
        last_write = 0.0
        while True:
            robot.shared.watched[0] = self.telemetry.watching
            robot.shared.watched[1] = self.view is not None and self.view.watched
            message = robot.receive(0.5)
            if message is None:
                if not robot.alive:
                    robot.start()  # for the next scan
                    raise RuntimeError("the robot process died")
                continue
            kind, payload = message
            if kind == "done":
                if "error" in payload:
                    raise RuntimeError(payload["error"])
                return payload["summary"]
            if kind == "live":
                for event in payload["events"][len(live.events) :]:
                    self.telemetry.publish_event("safety", job.id, event=jsonable(event))
                changed = payload["state"] != live.state
                for name, value in payload.items():
                    if name != "id":
                        setattr(live, name, value)
                if changed:
                    self.telemetry.publish_event("state", job.id, state=live.state, end_reason=None)
                now = time.perf_counter()
                if changed or now - last_write >= 0.5:
                    last_write = now
                    self._publish(live)
            elif kind == "frame":
                self.telemetry.publish_frame(payload)
            elif kind == "view" and self.view is not None:
                self.view.update(ViewFrame(**payload))
            elif kind == "subject" and self.view is not None:
                self.view.show_subject(job.id, payload)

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
        self._announce_end(scan_id, terminal_state(end_reason), end_reason)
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
                self._ended(scan_id)
                return
            except Exception as error:
                log.warning("scan %s: terminal state not written, attempt %d (%s)", scan_id, attempt + 1, error)
                time.sleep(1.0)

    def _end(self, scan_id: str, state: str, end_reason: str) -> None:
        with self.db.session() as s:
            row = s.scalars(select(ScanRow).where(ScanRow.id == scan_id)).one()
            row.state, row.end_reason, row.ended_at = state, end_reason, utcnow()
        self._announce_end(scan_id, state, end_reason)
        self._ended(scan_id)

    def _announce_end(self, scan_id: str, state: str, end_reason: str) -> None:
        """A scan's terminal state, to the telemetry stream and the 3D view."""
        self.telemetry.publish_event("state", scan_id, state=state, end_reason=end_reason)
        if self.view is not None:
            self.view.end(scan_id, state, end_reason)

    def _ended(self, scan_id: str) -> None:
        if self.on_ended is not None:
            try:
                self.on_ended(self.scan_row(scan_id))
            except Exception:  # a listener's fault never reaches the scan loop
                log.exception("scan %s: the end listener failed", scan_id)

    def _cancel_queue(self, reason: str) -> None:
        """End every queued scan ``aborted`` with ``reason``; a job leaves the queue once its row says so."""
        with self._lock:
            jobs = list(self._pending)
        for job in jobs:
            self._end(job.id, "aborted", reason)
            with self._lock:
                self._pending = deque(j for j in self._pending if j.id != job.id)


class Unavailable(Exception):
    """A dependency of the request is down (503 with Retry-After)."""


class FaultInjectionDisabled(Exception):
    """``options.faults`` on a server that was not started with fault injection."""
