"""The campaign's load and soak rows (docs/reliability-plan.md, ``load-viewers`` and ``soak``).

**Load**: a live console, paced, runs scans of UltraDP (``ultradp``) on ``unseen-f1`` while a
process of its own holds ``viewers`` protocol-level telemetry streams (each reads and parses
every message) and ``pollers`` clients that poll ``GET /scans/{id}`` of the running scan at
5 Hz. Held when the scans' per-step lag behind the wall clock (the loop's own pacer) has p99 ≤
50 ms, no scan held for lag, and every viewer received every event (the telemetry's sequence
numbers, contiguous from each viewer's first to the last scan's end).

**Soak**: ``scans`` consecutive scans on one console; after each, the resident memory (VmRSS)
and the open file descriptors of the server, its robot process, its episode writer and the policy's process, read
from ``/proc``. Held when every process's RSS after the last scan is within 10 MB of its RSS
after scan 5 (the first ones load code and warm caches) and it has as many open files.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from reliability.live import TERMINAL, LiveServer, messages, telemetry

LAG_P99_MS = 50.0
RSS_SLACK_MB = 10.0
SOAK_BASELINE_SCAN = 5
POLL_HZ = 5.0


def _scan_body(seed: int, max_duration_s: float) -> dict:
    return {"subject": "unseen-f1", "policy": "ultradp", "options": {"seed": seed, "max_duration_s": max_duration_s}}


def run_scans(server: LiveServer, count: int, max_duration_s: float, after_each=None) -> list[dict]:
    """``count`` scans one after the other (seeds 0 …); each scan's final row. ``after_each(k)``
    runs once scan ``k`` (1-based) has ended."""
    rows = []
    with server.client("clinician") as client:
        for k in range(count):
            response = client.post("/scans", json=_scan_body(k, max_duration_s))
            response.raise_for_status()
            scan_id = response.json()["id"]
            while (row := client.get(f"/scans/{scan_id}").json())["state"] not in TERMINAL:
                time.sleep(0.2)
            rows.append(row)
            if after_each is not None:
                after_each(k + 1)
    return rows


# ------------------------------------------------------------------------------------- load
def _viewer(url: str, token: str, out: Path, stop) -> None:
    """Read every message until ``stop``; write the events' (seq, scan, kind) to ``out``."""
    events, first_seq, frames = [], None, 0
    with telemetry(url, token) as ws:
        first_seq = json.loads(ws.recv(timeout=10))["seq"]
        for message in messages(ws, stop):
            if message["type"] == "event":
                events.append([message["seq"], message["scan_id"], message["kind"]])
            else:
                frames += 1
    out.write_text(json.dumps({"first_seq": first_seq, "events": events, "frames": frames}))


def _poller(url: str, token: str, out: Path, stop) -> None:
    """Poll the running scan at ``POLL_HZ``; write each answer's latency (s) and status."""
    answers = []
    with httpx.Client(base_url=f"{url}/api/v1", headers={"Authorization": f"Bearer {token}"}, timeout=10) as client:
        while not stop.is_set():
            started = time.perf_counter()
            current = client.get("/robot").json().get("current_scan")
            if current:
                response = client.get(f"/scans/{current}")
                answers.append([time.perf_counter() - started, response.status_code])
            time.sleep(max(1.0 / POLL_HZ - (time.perf_counter() - started), 0.0))
    out.write_text(json.dumps(answers))


def _load_main(url: str, token: str, viewers: int, pollers: int, folder: str, stop) -> None:
    threads = [
        threading.Thread(target=_viewer, args=(url, token, Path(folder) / f"viewer-{i}.json", stop))
        for i in range(viewers)
    ]
    threads += [
        threading.Thread(target=_poller, args=(url, token, Path(folder) / f"poller-{i}.json", stop))
        for i in range(pollers)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()


def load_viewers(out: Path, scans: int = 3, viewers: int = 10, pollers: int = 2, max_duration_s: float = 20.0) -> dict:
    """The ``load-viewers`` row: see the module docstring."""
    folder = out / "load"
    folder.mkdir(parents=True, exist_ok=True)
    # the console warms the policy its scans name
    server = LiveServer(folder / "console", "--default-policy", "ultradp").start(timeout_s=180.0)
    context = mp.get_context("spawn")
    stop = context.Event()
    load = context.Process(
        target=_load_main,
        args=(server.url, server.tokens["operator"], viewers, pollers, str(folder), stop),
        daemon=True,
    )
    try:
        load.start()
        time.sleep(3.0)  # the viewers connect
        started = time.perf_counter()
        rows = run_scans(server, scans, max_duration_s)
        wall = time.perf_counter() - started
        time.sleep(1.0)  # the last events reach the viewers
    finally:
        stop.set()
        load.join(30)
        server.kill()
    streams = [json.loads((folder / f"viewer-{i}.json").read_text()) for i in range(viewers)]
    answers = [a for i in range(pollers) for a in json.loads((folder / f"poller-{i}.json").read_text())]
    ids = {row["id"] for row in rows}
    complete = []
    for stream in streams:
        seqs = [seq for seq, _, _ in stream["events"]]
        scan_events = {(seq, scan) for seq, scan, _ in stream["events"] if scan in ids}
        complete.append(
            seqs == list(range(stream["first_seq"] + 1, stream["first_seq"] + 1 + len(seqs)))
            and any(scan in ids for _, scan in scan_events)
        )
    lag_p99 = max(row["metrics"]["lag_p99_ms"] for row in rows)
    lag_holds = sum(e["kind"] == "lag" for row in rows for e in row["safety_events"])
    latencies = np.array([a[0] for a in answers]) * 1e3
    result = {
        "viewers": viewers,
        "pollers": pollers,
        "scans": scans,
        "lag_p99_ms": round(lag_p99, 2),
        "max_lag_ms": round(max(row["metrics"]["max_lag_ms"] for row in rows), 2),
        "lag_holds": lag_holds,
        "skipped_steps": sum(row["metrics"]["skipped_steps"] for row in rows),
        "end_reasons": [row["end_reason"] for row in rows],
        "viewers_with_every_event": sum(complete),
        "frames_per_viewer_per_s": round(float(np.mean([s["frames"] for s in streams])) / wall, 2),
        "poll_requests_per_s": round(len(answers) / wall, 2),
        "poll_p99_ms": round(float(np.percentile(latencies, 99)), 1) if len(latencies) else None,
        "poll_errors": sum(status != 200 for _, status in answers),
    }
    result["held"] = bool(lag_p99 <= LAG_P99_MS and lag_holds == 0 and all(complete) and result["poll_errors"] == 0)
    return result


# ------------------------------------------------------------------------------------- soak
def process_figures(pid: int) -> dict:
    """VmRSS (MB) and open file descriptors of process ``pid``."""
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    return {"rss_mb": round(rss_kb / 1024, 2), "open_files": len(list(Path(f"/proc/{pid}/fd").iterdir()))}


def console_processes(server_pid: int) -> dict[str, int]:
    """The console's processes: the server, its robot process, the robot's episode writer and
    its policy processes (``policy``, ``policy-1`` …)."""
    from reliability.console import robot_pid
    from ultradp.data.episode import WriterProcess

    robot = robot_pid(server_pid)
    found = {"server": server_pid, "robot": robot}
    policies = 0
    for child in Path(f"/proc/{robot}/task/{robot}/children").read_text().split():
        if Path(f"/proc/{child}/comm").read_text().strip() == WriterProcess.NAME:
            found["writer"] = int(child)
        else:
            found[f"policy-{policies}" if policies else "policy"] = int(child)
            policies += 1
    return found


def soak(out: Path, scans: int = 20, max_duration_s: float = 20.0, baseline: int = SOAK_BASELINE_SCAN) -> dict:
    """The ``soak`` row: see the module docstring."""
    folder = out / "soak"
    folder.mkdir(parents=True, exist_ok=True)
    # the console warms the policy its scans name
    server = LiveServer(folder / "console", "--default-policy", "ultradp").start(timeout_s=180.0)
    samples: list[dict] = []

    def measure(k: int) -> None:
        processes = console_processes(server.process.pid)
        samples.append({"after_scan": k, **{name: process_figures(pid) for name, pid in processes.items()}})

    try:
        rows = run_scans(server, scans, max_duration_s, measure)
    finally:
        server.kill()
    first, last = samples[baseline - 1], samples[-1]
    names = [n for n in first if n != "after_scan"]
    growth = {n: round(last[n]["rss_mb"] - first[n]["rss_mb"], 2) for n in names if n in last}
    files = {n: [first[n]["open_files"], last[n]["open_files"]] for n in names if n in last}
    held = (
        set(names) <= set(last)
        and all(abs(g) <= RSS_SLACK_MB for g in growth.values())
        and all(a == b for a, b in files.values())
    )
    return {
        "scans": scans,
        "baseline_scan": baseline,
        "end_reasons": [r["end_reason"] for r in rows],
        "rss_growth_mb": growth,
        "open_files": files,
        "samples": samples,
        "held": bool(held),
    }
