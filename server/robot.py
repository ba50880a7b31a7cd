"""The robot process: the scan loop, its policy and its recorder, apart from the web server.

The 1 kHz control loop and the policy are Python. In the server's process they would share one
interpreter lock with the request handlers, the telemetry and the database, and a loaded server
makes every control step and every policy query wait for it (measured with 10 viewers and two
status pollers: a 40 ms UltraDP query took 1.2 s and the scan held on a dry stream). So the
scan manager (``server.manager``) starts this process once and drives it:

- jobs go in over a queue (a dict); each runs through the library's one scan path,
  :func:`ultradp.scan.run_scan`, paced to the wall clock with its policy and its recording's
  writes in processes of their own (:class:`~ultradp.policies.remote.RemotePolicy`,
  :class:`~ultradp.data.episode.WriterProcess`), or in lockstep under ``--unpaced``, with the
  fault hooks of :class:`~server.schemas.FaultPlan`;
- what the server needs comes back over a queue: the live state after every observation,
  telemetry frames (JPEG-encoded here) and 3D-view updates while someone watches, the
  subject's surface at the start, the summary (or the crash) at the end;
- an abort, a robot stop or a shutdown is written by the server into shared memory
  (:class:`Shared`) and read by the loop at the start of every step, so it never waits for a
  message, a lock or the server's interpreter; heartbeats arrive the same way.

The process dies with the server (``PR_SET_PDEATHSIG``) and ignores SIGINT/SIGTERM: a shutdown
reaches it as an abort from the server, which retracts the robot first. It asks the kernel for a
higher scheduling priority than the server's (``ROBOT_NICE``; it needs CAP_SYS_NICE, and without
it runs at the server's priority, with a warning), as a real robot's control process would.
A paced scan's policy runs in a process of its own with one torch thread: one core for the
policy, one for the 1 kHz loop.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import math
import multiprocessing as mp
import os
import queue
import signal
import time
import traceback
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from server.schemas import FaultPlan, ScanOptions
from ultradp import faults as sensor_faults
from ultradp.faults import FaultyPolicy
from ultradp.policies.base import Demonstrator, Policy
from ultradp.processes import die_with_parent
from ultradp.sim.env import Observation

ABORT_REASONS = ("", "abort_request", "robot_stop", "shutdown", "safety:heartbeat")
FRAME_INTERVAL_S = 0.1  # telemetry frames and view updates, on average at most this often (wall)
ROBOT_NICE = -10  # the robot process's scheduling priority (the server's is 0)
KEPT_POLICIES = 2  # policies kept loaded (paced, each is a process with its own torch)
MALLOC_ARENAS = 2  # glibc malloc arenas of the robot process (limit_malloc_arenas)
log = logging.getLogger("ultradp.server.robot")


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
    wall_time_s: float = 0.0  # wall clock since the first observation (sim_time_s / this: the speed)
    paced_headroom: float = 0.0  # paced: wall time / the loop's busy time (how much faster it could run)
    lag_ms: float = 0.0
    max_lag_ms: float = 0.0
    lag_p99_ms: float = 0.0
    skipped_steps: int = 0
    abort_latency_ms: float | None = None
    abort_sim_delay_ms: float | None = None
    abort_step_unix_s: float | None = None  # wall clock (Unix time) at the step that commanded the retract
    events: list[dict] = field(default_factory=list)

    def metrics(self) -> dict[str, Any]:
        keys = (
            "sim_time_s",
            "wall_time_s",
            "paced_headroom",
            "fz_n",
            "max_fz_n",
            "in_contact",
            "lag_ms",
            "max_lag_ms",
            "lag_p99_ms",
            "skipped_steps",
            "abort_latency_ms",
            "abort_sim_delay_ms",
            "abort_step_unix_s",
        )
        return {k: _rounded(getattr(self, k)) for k in keys}


def _rounded(value: Any) -> Any:
    return round(value, 4) if isinstance(value, float) and math.isfinite(value) else value


def artery_column(policy: Policy) -> float | None:
    """The image column where the policy's landmark network last found the artery (learned
    policies report it in ``last_diagnostics``); None without a detection or a detector."""
    column = policy.last_diagnostics.get("landmark_column")
    return float(column) if column is not None and math.isfinite(column) else None


# ------------------------------------------------------------------------- shared between processes
class Shared:
    """Memory both processes see, without locks: each field has one writer.

    ``abort``: [reason code (index into ABORT_REASONS; 0: none), perf_counter at the request,
    sim time at the request], written by the server (the code last); ``heartbeat``: perf_counter
    of the client's last heartbeat (server); ``sim_time``: the running scan's sim time (loop);
    ``watched``: [someone streams telemetry, someone watches the 3D view] (server).
    ``time.perf_counter`` is CLOCK_MONOTONIC on Linux, one clock for both processes.
    """

    def __init__(self, context: Any):
        self.abort = context.Array("d", 3, lock=False)
        self.heartbeat = context.Value("d", 0.0, lock=False)
        self.sim_time = context.Value("d", 0.0, lock=False)
        self.watched = context.Array("b", 2, lock=False)

    def request_abort(self, reason: str) -> None:
        """Set the abort slot. The sim time is read after the code is written, so it is never
        earlier than the step in progress when the loop could first see the code (reading it
        first let a step pass in between and measured a 2 ms delay for a 1 ms one)."""
        if self.abort[0] == 0:
            self.abort[1], self.abort[2] = time.perf_counter(), math.nan
            self.abort[0] = ABORT_REASONS.index(reason)
            self.abort[2] = self.sim_time.value

    def pending_abort(self) -> tuple[str, float, float] | None:
        code = int(self.abort[0])
        return (ABORT_REASONS[code], self.abort[1], self.abort[2]) if code else None


class RobotProcess:
    """The server's handle on the robot process."""

    def __init__(self, paced: bool, warm_policy: str | None = None):
        self.paced, self.warm_policy = paced, warm_policy
        self.warm_error: str | None = None  # why ``warm_policy`` did not load, once the process said ready
        self._context = mp.get_context("spawn")  # never fork a threaded server (EGL, torch, uvicorn)
        self.shared = Shared(self._context)
        self._process: Any = None
        self._ready = False

    def start(self) -> None:
        self._jobs, self._messages = self._context.Queue(), self._context.Queue()
        self._ready = False
        # Not a daemon: its policies run in processes of their own. It stops with the manager, or
        # dies with the server's process.
        self._process = self._context.Process(
            target=robot_main,
            name="ultradp-robot",
            daemon=False,
            args=(self._jobs, self._messages, self.shared, self.paced, os.getpid(), self.warm_policy),
        )
        self._process.start()

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    @property
    def ready(self) -> bool:
        """The process has loaded (torch, the compiled numerics, the warm policy) and waits for jobs."""
        return self._ready and self.alive

    def wait_ready(self, timeout_s: float) -> bool:
        """Whether the process has loaded and waits for jobs (see :attr:`ready`), waiting up to ``timeout_s``."""
        while not self._ready:
            message = self.receive(timeout_s)
            if message is None:
                return False
            if message[0] == "ready":
                self._ready, self.warm_error = True, message[1]
        return True

    def prepare(self) -> None:
        """A scan is about to start: no abort pending, the heartbeat fresh, sim time 0."""
        self.shared.abort[0] = 0
        self.shared.heartbeat.value = time.perf_counter()
        self.shared.sim_time.value = 0.0

    def run(self, job: dict[str, Any]) -> None:
        """Start a scan (after :meth:`prepare`); its messages follow through :meth:`receive`."""
        self._jobs.put(job)

    def receive(self, timeout_s: float) -> tuple[str, Any] | None:
        try:
            return self._messages.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._process is None:
            return
        if self._process.is_alive():
            self._jobs.put(None)
            self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(5)


# ------------------------------------------------------------------------------- in the process
def robot_main(
    jobs: Any, messages: Any, shared: Shared, paced: bool, server_pid: int, warm_policy: str | None = None
) -> None:
    """The process: load (and make and warm ``warm_policy``, the server's default, so that its
    first scan starts at once), say ``ready`` (with why the warm policy failed, or None), then run
    each job until ``None`` (or the server is gone)."""
    die_with_parent(server_pid)
    limit_malloc_arenas(MALLOC_ARENAS)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, ROBOT_NICE)
    except OSError as error:
        log.warning("the robot process runs at the server's priority (%s): load on the server can delay it", error)
    # The learned policies' torch and torchvision load before MuJoCo's first EGL render (decision 29).
    import ultradp.policies.learned  # noqa: F401
    from ultradp.data.episode import WriterProcess
    from ultradp.scan import WallClockPacer, warm_up
    from ultradp.sim.subject import load_subject

    pacer = writer = None
    if paced:
        pacer, writer = WallClockPacer(), WriterProcess()
    policies: dict[str, Policy] = {}
    warm_error = None
    try:  # the compiled numerics and the default policy load before the first scan's clock starts
        warm_up(load_subject("default"), _policy(warm_policy, policies, paced) if warm_policy else None)
    except Exception as error:
        warm_error = f"{type(error).__name__}: {error}"
        log.exception("the default policy %s did not load", warm_policy)
    messages.put(("ready", warm_error))
    while (job := _next_job(jobs, server_pid)) is not None:
        try:
            outcome = {"summary": _scan(job, shared, messages, pacer, writer, policies)}
        except Exception as error:  # the scan ends as a crash, its recording kept; the process goes on
            outcome = {"error": f"{type(error).__name__}: {error}\n{traceback.format_exc()}"}
        # A scan's scene, environment and hooks refer to each other: collected now, with the robot at
        # rest and before the scan is reported ended, rather than whenever the allocation counters
        # next trigger a full collection (the soak saw the process grow by ≈ 5 MB a scan; decision 47).
        gc.collect()
        release_free_memory()
        messages.put(("done", outcome))
    for policy in policies.values():
        policy.close()
    if writer is not None:
        writer.close()


def limit_malloc_arenas(count: int) -> None:
    """glibc: at most ``count`` malloc arenas for this process's threads (``M_ARENA_MAX``), before
    any thread starts. The loop, its queue's feeder thread, the recorder's writer threads and the
    policy thread each got an arena of their own, and freed memory stranded in them: with a full
    collection after every scan the process still grew ≈ 3 MB per scan, and with two arenas it
    stays flat (decision 47)."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(-8, count)  # M_ARENA_MAX
    except (OSError, AttributeError):  # not glibc: its allocator's own policy
        pass


def release_free_memory() -> None:
    """glibc: hand the heap's free pages back to the kernel (``malloc_trim(0)``), so that the
    process's RSS between scans is the memory it still uses, not where a scan's freed buffers
    fell in the heap (the soak's robot process: one step of 9.4 MB at scan 19; decision 47)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _next_job(jobs: Any, server_pid: int) -> dict[str, Any] | None:
    """The next job; None when told to stop or when the server's process is gone."""
    while os.getppid() == server_pid:
        try:
            return jobs.get(timeout=1.0)
        except queue.Empty:
            continue
    return None


def _scan(
    job: dict[str, Any], shared: Shared, messages: Any, pacer: Any, writer: Any, policies: dict[str, Policy]
) -> dict:
    """Run one job — ``id``, ``subject`` (Subject), ``policy`` (a spec), ``options`` (ScanOptions),
    ``recording`` (the episode's path), ``limits`` (SafetyLimits) — and return its summary."""
    from server.telemetry import jpeg_base64
    from ultradp.data.episode import jsonable, rgb_uint8
    from ultradp.scan import ScanHooks, run_scan, scan_config
    from ultradp.sim.env import EnvConfig, EnvState, ScanEnv

    options: ScanOptions = job["options"]
    faults = options.faults
    policy = _policy(job["policy"], policies, paced=pacer is not None)
    if faults and faults.policy:
        policy = FaultyPolicy(policy, faults.policy, faults.at_s)
    config = scan_config(policy, EnvConfig(max_duration_s=options.max_duration_s, safety=job["limits"]))
    live = LiveScan(job["id"])
    env_ref: list[ScanEnv] = []
    heartbeats = {"lost": False, "last": shared.heartbeat.value}
    start_offset = [math.nan]
    stream_due, view_due = _Due(FRAME_INTERVAL_S), _Due(FRAME_INTERVAL_S)
    started = [math.nan]
    abort_step = [math.nan]  # the sim time of the step that commanded the retract of an abort

    def on_start(env: ScanEnv) -> None:
        env_ref.append(env)
        messages.put(("subject", env.scene.body_meshes()))

    def before_tick(t: float) -> None:
        shared.sim_time.value = t
        env = env_ref[0]
        if faults and t >= faults.at_s:
            _inject(env, faults, heartbeats)
        if not heartbeats["lost"]:
            heartbeats["last"] = shared.heartbeat.value
        timeout = options.heartbeat_timeout_s
        if timeout and shared.abort[0] == 0 and time.perf_counter() - heartbeats["last"] > timeout:
            shared.request_abort("safety:heartbeat")  # a user's abort that just arrived wins
        abort = shared.pending_abort()
        if abort is not None and live.abort_latency_ms is None and env.state < EnvState.RETRACTING:
            env.request_abort(abort[0])  # this step commands the retract
            live.abort_latency_ms = (time.perf_counter() - abort[1]) * 1e3
            live.abort_step_unix_s = time.time()
            abort_step[0] = t
        if abort is not None and live.abort_sim_delay_ms is None and math.isfinite(abort_step[0] + abort[2]):
            live.abort_sim_delay_ms = (abort_step[0] - abort[2]) * 1e3  # the stamp may land a step later

    def on_observation(env: ScanEnv, obs: Observation) -> None:
        truth = env.truth
        if math.isnan(start_offset[0]):
            start_offset[0] = truth.bifurcation_offset_m
        if start_offset[0] < 0:
            live.progress = float(np.clip(1.0 - truth.bifurcation_offset_m / start_offset[0], 0.0, 1.0))
        if math.isnan(started[0]):
            started[0] = time.perf_counter()
        live.sim_time_s, live.fz_n = obs.t, float(obs.wrench[2])
        live.wall_time_s = time.perf_counter() - started[0]
        live.max_fz_n = max(live.max_fz_n, live.fz_n) if math.isfinite(live.fz_n) else live.max_fz_n
        live.in_contact = truth.contact_fraction > 0
        if pacer is not None:
            live.lag_ms, live.skipped_steps = pacer.lag_s * 1e3, pacer.skipped_steps
            live.paced_headroom = pacer.headroom
            if int(round(obs.t * 10)) % 5 == 0:  # twice a second of the scan
                live.lag_p99_ms, live.max_lag_ms = pacer.lag_percentile_ms(99), pacer.lag_percentile_ms(100)
        live.events = [e.as_dict() for e in env.events]
        live.state = "retracting" if env.state >= EnvState.RETRACTING else "running"
        messages.put(("live", jsonable(asdict(live))))
        stream = shared.watched[0] and stream_due()
        view = shared.watched[1] and view_due()
        if not (stream or view):
            return
        rgb, column = rgb_uint8(obs.rgbd), artery_column(policy)  # once, for whoever watches
        if stream:
            messages.put(
                (
                    "frame",
                    {
                        "scan_id": live.id,
                        "t": obs.t,
                        "state": live.state,
                        "progress": round(live.progress, 4),
                        "ultrasound_jpeg": jpeg_base64(obs.us),
                        "camera_jpeg": jpeg_base64(rgb),
                        "fz_n": jsonable(float(obs.wrench[2])),
                        "fz_desired_n": jsonable(float(env.reference.force_n)),
                        "torque_nm": jsonable([float(v) for v in obs.wrench[3:]]),
                        "torque_predicted_nm": jsonable([float(v) for v in env.executed_action[12:15]]),
                        "metrics": jsonable(live.metrics()),
                        "artery_column": column,
                    },
                )
            )
        if view:
            messages.put(
                (
                    "view",
                    {
                        "t": obs.t,
                        "q": env.scene.joint_state().q.copy(),
                        "probe_pose9": obs.pose,
                        "us": obs.us,
                        "rgb": rgb,
                        "wrench": obs.wrench,
                        "fz_desired_n": float(env.reference.force_n),
                        "torque_predicted_nm": env.executed_action[12:15].copy(),
                        "state": live.state,
                        "progress": live.progress,
                        "events": live.events,
                        "artery_column": column,
                    },
                )
            )

    summary = run_scan(
        job["subject"],
        policy,
        config,
        options.seed,
        job["recording"],
        ScanHooks(on_start, before_tick, on_observation),
        pacer,
        writer,
    )
    if pacer is not None:  # the whole scan's figures
        live.lag_p99_ms, live.max_lag_ms = pacer.lag_percentile_ms(99), pacer.lag_percentile_ms(100)
        live.skipped_steps = pacer.skipped_steps
    messages.put(("live", jsonable(asdict(live))))
    return summary


def _policy(spec: str, policies: dict[str, Policy], paced: bool) -> Policy:
    """The policy of ``spec``, made once and kept (the last ``KEPT_POLICIES``). Paced, it runs in
    a process of its own (``RemotePolicy``: it would fight the 1 kHz loop over the interpreter
    lock); a demonstrator, which needs the trial's ground truth, runs here."""
    from ultradp.policies.registry import SCRIPTED, make_policy, parse_spec
    from ultradp.policies.remote import RemotePolicy

    if spec in policies:
        return policies[spec]
    if len(policies) >= KEPT_POLICIES:
        evicted = policies.pop(next(iter(policies)))
        evicted.close()
    name = parse_spec(spec)[0]
    demonstrator = name in SCRIPTED and issubclass(SCRIPTED[name], Demonstrator)
    policies[spec] = policy = RemotePolicy(spec) if paced and not demonstrator else make_policy(spec)
    return policy


class _Due:
    """A rate limit: true at most once per ``interval_s`` on average (wall), so that observations
    that come every 0.1 s with a little jitter each get through, and faster ones do not."""

    def __init__(self, interval_s: float):
        self.interval_s, self._due = interval_s, -math.inf

    def __call__(self) -> bool:
        now = time.monotonic()
        if now < self._due:
            return False
        self._due = max(self._due, now - self.interval_s) + self.interval_s
        return True


def _inject(env: Any, faults: FaultPlan, heartbeats: dict) -> None:
    if faults.process == "kill":
        os.kill(os.getppid(), signal.SIGKILL)  # the server; this process follows it (PR_SET_PDEATHSIG)
        time.sleep(10)
    if faults.process == "crash":
        raise RuntimeError("injected crash of the scan loop")
    if faults.client == "silent":
        heartbeats["lost"] = True
    if faults.sensor and "wrench" not in env._faults:
        fault = sensor_faults.nan(0.0) if faults.sensor == "wrench_nan" else sensor_faults.freeze(0.0)
        env.inject_sensor_fault("wrench", fault)
