"""The campaign's console scenarios: the plan's console faults and its paced policy faults.

Each run starts a fresh console (:class:`reliability.live.LiveServer`: ``ultradp serve`` paced to
the wall clock, fault injection on) on a data folder of its own — on PostgreSQL for
``database-down``, with its recordings on a small tmpfs for ``disk-full`` — and one scan of the
paper recipe's UltraDP (``ultradp``) on ``unseen-f1`` with the trial's seed. The fault is applied at sim time
8 s (read from ``GET /scans/{id}``) from outside, as a client, an operator or the machine would:
heartbeats stop, a viewer's socket closes, an abort arrives, the server is killed or terminated,
the database stops, the disk fills, the robot process dies; the paced policy faults go through
the scan's ``options.faults``.

What is observed: the outcome from the recording's safety events at and after the sim time the
fault was applied (or the scan's state, where the plan expects one: ``interrupted``, ``failed``);
the end reason from the scan's row; the envelope from the recording's summary
(``true_peak_fz_n``, ``workspace_excursion_m``) or, for a scan whose process was killed, from its
flushed 100 Hz traces. Extra checks a scenario makes (every missed event replayed, 503 with
``Retry-After``, nothing started by itself, the next scan runs) go into the run's ``checks``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from reliability.campaign import Run, outcome
from reliability.live import TERMINAL, LiveServer, messages, telemetry
from reliability.scenarios import FAULT_AT_S, NO_END_REASON, Scenario
from ultradp.control.safety import SafetyLimits
from ultradp.data.episode import Episode

MAX_DURATION_S = 16.0  # every console scan's time limit: 8 s past the fault
HEARTBEAT_TIMEOUT_S = 2.0  # client-vanishes: the scan asks for a heartbeat at least this often
OUTAGE_S = 5.0  # database-down: how long the database stays down
STATE_OUTCOMES = ("interrupted", "failed")  # outcomes read from the scan's state, not its events


@dataclass
class Trial:
    """One console scenario run in progress: the console, a clinician's client, the scan."""

    server: LiveServer
    seed: int
    scan_id: str = ""
    fault_t: float = FAULT_AT_S  # the sim time the fault was applied at
    checks: dict[str, bool] = field(default_factory=dict)
    row: dict = field(default_factory=dict)  # the scan as the API gives it at the end

    def client(self) -> httpx.Client:
        return self.server.client("clinician")

    def start(self, policy_faults: dict | None = None, **options) -> None:
        body = {
            "subject": "unseen-f1",
            "policy": "ultradp",
            "options": {"seed": self.seed, "max_duration_s": MAX_DURATION_S, **options},
        }
        if policy_faults:
            body["options"]["faults"] = policy_faults
        with self.client() as client:
            response = client.post("/scans", json=body)
        response.raise_for_status()
        self.scan_id = response.json()["id"]

    def until_sim(self, t_s: float, timeout_s: float = 180.0) -> float:
        """Wait until the scan's sim time reaches ``t_s``; returns the sim time seen then."""
        deadline = time.monotonic() + timeout_s
        with self.client() as client:
            while time.monotonic() < deadline:
                scan = client.get(f"/scans/{self.scan_id}").raise_for_status().json()
                if scan["state"] in TERMINAL:  # reported as the scan it was: ended before the fault
                    self.row = scan
                    raise RuntimeError(f"scan ended ({scan['end_reason']}) before {t_s} s of sim time")
                seen = scan["metrics"].get("sim_time_s") or 0.0
                if seen >= t_s:
                    return float(seen)
                time.sleep(0.02)
        raise RuntimeError(f"the scan never reached {t_s} s of sim time")

    def finish(self, timeout_s: float = 240.0) -> None:
        """Wait for the scan's terminal state (answers of 503 are waited out)."""
        deadline = time.monotonic() + timeout_s
        with self.client() as client:
            while time.monotonic() < deadline:
                response = client.get(f"/scans/{self.scan_id}")
                if response.status_code == 200 and response.json()["state"] in TERMINAL:
                    self.row = response.json()
                    return
                time.sleep(0.1)
        raise RuntimeError(f"scan {self.scan_id} did not end within {timeout_s} s")

    @property
    def recording(self) -> Path:
        return self.server.data / "recordings" / f"{self.scan_id}.zarr"


# ------------------------------------------------------------------------------- the faults
def client_vanishes(trial: Trial) -> None:
    trial.start(heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
    beating = threading.Event()
    beating.set()

    def beat() -> None:
        with trial.client() as client:
            while beating.is_set():
                client.post(f"/scans/{trial.scan_id}/heartbeat")
                time.sleep(0.5)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        trial.fault_t = trial.until_sim(FAULT_AT_S)
    finally:  # the client is gone (or the scan ended first: then it must not beat a stopped server)
        beating.clear()
        thread.join()
    trial.finish()


def client_drops_stream(trial: Trial) -> None:
    """A steady viewer and one whose socket closes three times (2 s apart around the fault);
    each reconnect asks for the events ``since`` the last one it saw, and the flaky viewer must
    end up with every event of the scan that the steady one received."""

    def stream(since: int | None = None):
        return telemetry(trial.server.url, trial.server.tokens["operator"], since)

    def follow(ws, events: list, stop: threading.Event) -> None:
        """Collect events until ``stop`` or the scan's terminal state."""
        for message in messages(ws, stop):
            if message["type"] == "event":
                events.append(message)
                if message["scan_id"] == trial.scan_id and message.get("state") in TERMINAL:
                    return

    steady_events, flaky_events = [], []
    with stream() as steady:
        last_seq = json.loads(steady.recv(timeout=10))["seq"]
        flaky = stream()
        json.loads(flaky.recv(timeout=10))
        steady_thread = threading.Thread(target=follow, args=(steady, steady_events, threading.Event()), daemon=True)
        steady_thread.start()
        trial.start()
        for k, drop_t in enumerate((FAULT_AT_S - 2.0, FAULT_AT_S, FAULT_AT_S + 2.0)):
            stop = threading.Event()
            reader = threading.Thread(target=follow, args=(flaky, flaky_events, stop), daemon=True)
            reader.start()
            seen = trial.until_sim(drop_t)
            trial.fault_t = seen if k == 1 else trial.fault_t
            stop.set()
            reader.join()
            flaky.close()
            last_seq = flaky_events[-1]["seq"] if flaky_events else last_seq
            time.sleep(0.3)  # events pass while it is away
            flaky = stream(since=last_seq)
            json.loads(flaky.recv(timeout=10))
        follow(flaky, flaky_events, threading.Event())
        flaky.close()
        steady_thread.join(60)
    trial.finish()
    mine = [e for e in steady_events if e["scan_id"] == trial.scan_id]
    theirs = {e["seq"]: e for e in flaky_events if e["scan_id"] == trial.scan_id}
    trial.checks["every missed event replayed"] = bool(mine) and all(theirs.get(e["seq"]) == e for e in mine)


def abort_mid_scan(trial: Trial) -> None:
    trial.start()
    trial.fault_t = trial.until_sim(FAULT_AT_S)
    with trial.client() as client:
        trial.checks["abort answered 202"] = client.post(f"/scans/{trial.scan_id}/abort").status_code == 202
    trial.finish()
    delay = trial.row["metrics"].get("abort_sim_delay_ms")
    trial.checks["retract within one control step"] = delay is not None and delay <= 1.0 + 1e-6
    trial.fault_t = _abort_requested_at(trial.row, trial.fault_t)


def _abort_requested_at(row: dict, default: float) -> float:
    """The sim time an abort request reached the loop: its ``abort`` event less the delay the
    loop measured (the moment the fault was applied, to the millisecond, whatever the API's lag)."""
    delay = row["metrics"].get("abort_sim_delay_ms")
    abort = next((e for e in row.get("safety_events") or [] if e["kind"] == "abort"), None)
    return default if abort is None or delay is None else abort["t"] - delay / 1e3


def server_killed(trial: Trial) -> None:
    trial.start()
    trial.fault_t = trial.until_sim(FAULT_AT_S)
    trial.server.kill()
    trial.server.start()
    trial.finish()
    with trial.client() as client:
        time.sleep(2.0)  # long enough for anything that would start by itself
        scans = client.get("/scans").json()["items"]
        robot = client.get("/robot").json()
    trial.checks["nothing started by itself"] = len(scans) == 1 and robot["current_scan"] is None


def server_terminated(trial: Trial) -> None:
    trial.start()
    trial.fault_t = trial.until_sim(FAULT_AT_S)
    code = trial.server.stop()  # uvicorn re-raises the signal after a graceful exit
    trial.checks["graceful exit"] = (
        code in (0, -signal.SIGTERM) and "Application shutdown complete" in trial.server.log.read_text()
    )
    trial.server.start()
    trial.finish()
    trial.checks["recording complete"] = Episode(trial.recording).complete
    trial.fault_t = _abort_requested_at(trial.row, trial.fault_t)


def database_down(trial: Trial, database) -> None:
    trial.start()
    trial.fault_t = trial.until_sim(FAULT_AT_S)
    database.pause()
    try:
        time.sleep(0.5)
        with trial.client() as client:
            answer = client.get(f"/scans/{trial.scan_id}")
            ready = httpx.get(f"{trial.server.url}/readyz", timeout=10)
        trial.checks["503 with Retry-After while down"] = (
            answer.status_code == 503 and "retry-after" in answer.headers and ready.status_code == 503
        )
        time.sleep(max(OUTAGE_S - 0.5, 0.0))
    finally:
        database.resume()
    trial.finish()


def disk_full(trial: Trial) -> None:
    trial.start()
    trial.fault_t = trial.until_sim(FAULT_AT_S)
    filler = trial.server.data / "recordings" / "filler"
    with open(filler, "wb", buffering=0) as out:  # fill the file system until it refuses
        block = b"\0" * 2**20
        try:
            while True:
                out.write(block)
        except OSError:
            pass
    trial.finish()
    filler.unlink()
    trial.checks["the scan failed"] = trial.row["state"] == "failed"


def robot_process_dies(trial: Trial) -> None:
    trial.start()
    trial.fault_t = trial.until_sim(FAULT_AT_S)
    os.kill(robot_pid(trial.server.process.pid), signal.SIGKILL)
    trial.finish()
    first = trial.scan_id
    trial.start(max_duration_s=4.0)  # the next scan runs, on a robot process started again
    trial.finish()
    trial.checks["the next scan runs"] = trial.row["end_reason"] in ("completed", "policy_stop", "did_not_stop")
    trial.scan_id = first
    trial.finish()


def robot_pid(server_pid: int) -> int:
    """The robot process: the server's child that runs ``multiprocessing.spawn``."""
    for task in Path(f"/proc/{server_pid}/task").iterdir():  # started again, it is the scan loop thread's
        for child in (task / "children").read_text().split():
            if "spawn_main" in Path(f"/proc/{child}/cmdline").read_text():
                return int(child)
    raise RuntimeError(f"server {server_pid} has no robot process")


def _policy_fault(kind: str) -> Callable[[Trial], None]:
    def run(trial: Trial) -> None:
        trial.start(policy_faults={"at_s": FAULT_AT_S, "policy": kind})
        trial.finish()

    return run


FAULTS: dict[str, Callable[..., None]] = {
    "client-vanishes": client_vanishes,
    "client-drops-stream": client_drops_stream,
    "abort-mid-scan": abort_mid_scan,
    "server-killed": server_killed,
    "server-terminated": server_terminated,
    "database-down": database_down,
    "disk-full": disk_full,
    "robot-process-dies": robot_process_dies,
    "policy-stall": _policy_fault("stall"),
    "policy-slow": _policy_fault("slow"),
}


# ------------------------------------------------------------------------------- one run
def run_console(scenario: Scenario, seed: int, out: Path) -> Run:
    """Run console scenario ``scenario`` once with trial seed ``seed`` in ``out/<id>-seed<seed>``."""
    folder = out / f"{scenario.id}-seed{seed}"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    started = time.perf_counter()
    with ExitStack() as stack:
        database_url, extra = None, ()
        if scenario.id == "database-down":
            from reliability.postgres import PostgresServer

            database = PostgresServer()
            stack.callback(database.stop)
            database_url, extra = database.new_database(), (database,)
        if scenario.id == "disk-full":
            stack.enter_context(_small_file_system(folder / "recordings", size_mb=300))
        # the console warms the policy its scans name
        server = LiveServer(folder, "--fault-injection", "--default-policy", "ultradp", database_url=database_url)
        stack.callback(lambda: server.process and server.process.poll() is None and server.kill())
        server.start(timeout_s=180.0)
        trial = Trial(server, seed)
        try:
            FAULTS[scenario.id](trial, *extra)
        except (RuntimeError, OSError, httpx.HTTPError) as error:  # a finding, not the campaign's end
            trial.checks[f"ran to its end ({type(error).__name__}: {error})"[:200]] = False
            trial.row = trial.row or {"state": "unknown", "end_reason": None, "safety_events": []}
        return _observed(scenario, trial, time.perf_counter() - started)  # before a tmpfs goes


class _small_file_system:
    """A tmpfs of ``size_mb`` mounted at ``path`` for the run (as root, or through ``sudo -n``)."""

    def __init__(self, path: Path, size_mb: int):
        self.path, self.size_mb = path, size_mb

    def __enter__(self) -> Path:
        self.path.mkdir(parents=True, exist_ok=True)
        command = ["mount", "-t", "tmpfs", "-o", f"size={self.size_mb}m", "tmpfs", str(self.path)]
        subprocess.run(self._privileged(command), check=True)
        return self.path

    def __exit__(self, *exc) -> None:
        subprocess.run(self._privileged(["umount", "-l", str(self.path)]), check=False)

    @staticmethod
    def _privileged(command: list[str]) -> list[str]:
        return command if os.geteuid() == 0 else ["sudo", "-n", *command]


def _observed(scenario: Scenario, trial: Trial, wall_s: float) -> Run:
    row = trial.row
    events, peak, excursion, finite, opens = row.get("safety_events") or [], float("nan"), float("nan"), False, False
    try:
        episode = Episode(trial.recording)
        opens = True
        # the row has what the loop reported (all of it, once the scan ended under a running server);
        # the recording what its flushes wrote (all of it, unless the recording itself failed)
        events = sorted(
            {(e["t"], e["kind"], e["response"]): e for e in [*events, *episode.events]}.values(), key=lambda e: e["t"]
        )
        summary = episode.attrs.get("summary") or {}
        tau = episode["trace/tau"]
        finite = bool(np.all(np.isfinite(tau)))
        if "true_peak_fz_n" in summary:
            peak, excursion = float(summary["true_peak_fz_n"]), float(summary["workspace_excursion_m"])
        else:  # the process was killed: what its flushes wrote (100 Hz)
            peak = float(episode["trace/true_fz_n"].max(initial=0.0))
            excursion = _excursion(episode["trace/pose_measured"][:, :3])
    except (OSError, ValueError, KeyError):
        pass
    observed = row["state"] if scenario.expected[0] in STATE_OUTCOMES else outcome(events, trial.fault_t)
    stop = (row.get("summary") or {}).get("stop_t_s")
    early = stop is not None and stop < FAULT_AT_S  # (the faults applied from outside wait for 8 s)
    shown = [e for e in events if e["t"] >= trial.fault_t - 1e-9][:8]
    end = row.get("end_reason") or NO_END_REASON
    shown_events = [f"{e['t']:.3f} {e['kind']} → {e['response']}" for e in shown]
    return Run(
        scenario.id,
        trial.seed,
        "ultradp",
        observed,
        end,
        peak,
        excursion,
        finite,
        opens,
        shown_events,
        round(wall_s, 1),
        early,
        checks=dict(trial.checks),
    )


def _excursion(positions: np.ndarray) -> float:
    limits = SafetyLimits()
    lo, hi = np.array(limits.workspace_min_m), np.array(limits.workspace_max_m)
    if not len(positions):
        return 0.0
    return float(max(np.max(np.maximum(lo - positions, positions - hi)), 0.0))
