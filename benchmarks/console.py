"""The console under load: is a live scan still real time while people watch and poll?

A real console (``ultradp serve``, paced to the wall clock, SQLite) runs scans with the default
policy while a separate process of protocol-level clients loads it: ``--viewers`` telemetry
streams that decode every frame's two JPEGs, and ``--pollers`` clients that poll
``GET /api/v1/robot`` as fast as they are answered. Three phases, the load on throughout:

1. **real time**: one scan to its end; its per-step lag behind the wall clock (p50/p99/max,
   from the scan's own pacer), skipped steps, safety events, each viewer's decoded frames/s
   and the status requests answered per second;
2. **aborts**: ``--aborts`` scans, each aborted at a random moment 0.3–2.5 s into its motion;
   latency from the client's send (Unix time, this process) to the start of the 1 kHz step
   that commanded the retract (Unix time, recorded by the loop in ``metrics.abort_step_unix_s``);
3. **headroom**: the first phase's scan again on a console started ``--unpaced`` (lockstep,
   as fast as the machine allows) under the same load: sim time / the loop's wall time
   (``unpaced_headroom``); beside it, the paced loop's own wall time / busy time
   (``paced_headroom``: how much faster than real time it could have run, its policy apart).

    python benchmarks/console.py [--viewers 10] [--pollers 2] [--aborts 100] [--policy ultradp]

Writes ``benchmarks/results/console.json``. Targets (issue 9, at 10 viewers): lag p99 ≤ 50 ms,
0 skipped steps, headroom ≥ 2, abort p95 ≤ 50 ms and p99 ≤ 100 ms, every viewer ≥ 8 frames/s.
"""

from __future__ import annotations

import argparse
import base64
import json
import multiprocessing as mp
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
from results_file import report

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from reliability.live import LiveServer  # noqa: E402  (``ultradp serve`` on a free port)

RESULTS = Path(__file__).parent / "results" / "console.json"
TERMINAL = ("succeeded", "aborted", "failed", "interrupted")


# ----------------------------------------------------------------------------- the load process
def _viewer(url: str, token: str, index: int, frames, stop) -> None:
    from websockets.sync.client import connect

    while not stop.is_set():
        try:
            with connect(
                f"{url.replace('http', 'ws')}/api/v1/telemetry",
                open_timeout=10,
                max_size=2**22,
                additional_headers={"Authorization": f"Bearer {token}"},
            ) as ws:
                while not stop.is_set():
                    try:
                        message = json.loads(ws.recv(timeout=0.5))
                    except TimeoutError:
                        continue
                    if message["type"] != "frame":
                        continue
                    for key in ("ultrasound_jpeg", "camera_jpeg"):
                        image = cv2.imdecode(np.frombuffer(base64.b64decode(message[key]), np.uint8), cv2.IMREAD_COLOR)
                        if image is None or image.size == 0:
                            raise ValueError(f"viewer {index}: a frame's {key} did not decode")
                    frames[index] += 1
        except (OSError, ValueError) as error:  # reconnect (e.g. closed 1013 after an overflow)
            print(f"viewer {index}: {error}; reconnecting", file=sys.stderr)
            time.sleep(0.2)


def _poller(url: str, token: str, answered, stop) -> None:
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=10) as client:
        while not stop.is_set():
            if client.get("/api/v1/robot").status_code == 200:
                with answered.get_lock():
                    answered.value += 1


def load_process(url: str, token: str, viewers: int, pollers: int, frames, answered, stop) -> None:
    """The clients: ``viewers`` telemetry streams and ``pollers`` status pollers, in threads."""
    threads = [threading.Thread(target=_viewer, args=(url, token, i, frames, stop)) for i in range(viewers)]
    threads += [threading.Thread(target=_poller, args=(url, token, answered, stop)) for _ in range(pollers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()


class Load:
    """The load process and its counters (shared memory)."""

    def __init__(self, url: str, token: str, viewers: int, pollers: int):
        context = mp.get_context("spawn")
        self.frames = context.Array("l", viewers)
        self.answered = context.Value("l", 0)
        self.stop = context.Event()
        args = (url, token, viewers, pollers, self.frames, self.answered, self.stop)
        self.process = context.Process(target=load_process, args=args, daemon=True)
        self.process.start()

    def counters(self) -> tuple[float, np.ndarray, int]:
        return time.monotonic(), np.array(self.frames[:]), self.answered.value

    def close(self) -> None:
        self.stop.set()
        self.process.join(15)
        if self.process.is_alive():
            self.process.kill()


def rates(before: tuple, after: tuple) -> tuple[np.ndarray, float]:
    """Each viewer's frames/s and the status requests answered per second between two counters."""
    seconds = after[0] - before[0]
    return (after[1] - before[1]) / seconds, (after[2] - before[2]) / seconds


# ----------------------------------------------------------------------------------- the phases
def start_scan(client: httpx.Client, body: dict) -> str:
    response = client.post("/scans", json=body)
    if response.status_code != 202:
        raise RuntimeError(f"POST /scans answered {response.status_code}: {response.text}")
    return response.json()["id"]


def wait(client: httpx.Client, scan_id: str, predicate, timeout_s: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        scan = client.get(f"/scans/{scan_id}").json()
        if predicate(scan):
            return scan
        time.sleep(0.02)
    raise TimeoutError(f"scan {scan_id}: still {scan['state']} after {timeout_s} s")


def run_to_end(server: LiveServer, load: Load, body: dict) -> tuple[dict, np.ndarray, float]:
    """One scan to its end under load; the scan, each viewer's frames/s and the status rps while it ran."""
    with server.client("clinician") as client:
        scan_id = start_scan(client, body)
        wait(client, scan_id, lambda s: s["metrics"].get("sim_time_s", 0) > 0)
        before = load.counters()
        wait(client, scan_id, lambda s: s["state"] in ("retracting", *TERMINAL))
        fps, rps = rates(before, load.counters())
        return wait(client, scan_id, lambda s: s["state"] in TERMINAL), fps, rps


def aborts(server: LiveServer, body: dict, count: int, seed: int) -> list[float]:
    """``count`` scans aborted at random moments; each one's client-send → retract-step latency (ms)."""
    rng, latencies = random.Random(seed), []
    with server.client("clinician") as client:
        for k in range(count):
            scan_id = start_scan(client, {**body, "options": {**body["options"], "seed": k}})
            wait(client, scan_id, lambda s: s["metrics"].get("sim_time_s", 0) > 0)
            time.sleep(rng.uniform(0.3, 2.5))
            sent = time.time()
            response = client.post(f"/scans/{scan_id}/abort")
            if response.status_code != 202:  # the scan ended by itself first: not an abort sample
                continue
            scan = wait(client, scan_id, lambda s: s["state"] in TERMINAL)
            step = scan["metrics"].get("abort_step_unix_s")
            if scan["end_reason"] == "abort_request" and step is not None:
                latencies.append((step - sent) * 1e3)
    return latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--viewers", type=int, default=10)
    parser.add_argument("--pollers", type=int, default=2)
    parser.add_argument("--aborts", type=int, default=100)
    parser.add_argument("--policy", default=None, help="a policy spec (default: the console's default policy)")
    parser.add_argument("--subject", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--data", type=Path, default=None, help="keep the consoles' data (logs, recordings) here")
    args = parser.parse_args()
    body = {"subject": args.subject, "options": {"seed": args.seed}}
    if args.policy:
        body["policy"] = args.policy

    with tempfile.TemporaryDirectory(prefix="console-bench-") as temporary:
        folder = args.data or temporary
        server = LiveServer(Path(folder) / "paced").start()
        load = Load(server.url, server.tokens["operator"], args.viewers, args.pollers)
        try:
            time.sleep(2.0)  # the viewers connect
            scan, fps, rps = run_to_end(server, load, body)
            latencies = aborts(server, body, args.aborts, args.seed)
        finally:
            load.close()
            server.stop()
        unpaced = LiveServer(Path(folder) / "unpaced", "--unpaced").start()
        load = Load(unpaced.url, unpaced.tokens["operator"], args.viewers, args.pollers)
        try:
            time.sleep(2.0)
            fast, _, _ = run_to_end(unpaced, load, body)
        finally:
            load.close()
            unpaced.stop()

    metrics, lat = scan["metrics"], np.array(latencies)
    results = {
        "policy": scan["policy"],
        "checkpoint_hash": scan["checkpoint_hash"],
        "subject": args.subject,
        "viewers": args.viewers,
        "viewers_at_8fps": int((fps >= 8.0).sum()),
        "viewer_fps_min": round(float(fps.min()), 2),
        "viewer_fps_mean": round(float(fps.mean()), 2),
        "pollers": args.pollers,
        "status_rps": round(rps, 1),
        "scan_end_reason": scan["end_reason"],
        "scan_sim_s": metrics["sim_time_s"],
        "lag_p99_ms": metrics["lag_p99_ms"],
        "lag_max_ms": metrics["max_lag_ms"],
        "skipped_steps": metrics["skipped_steps"],
        "lag_holds": sum(e["kind"] == "lag" for e in scan["safety_events"]),
        "watchdog_holds": sum(e["kind"] == "watchdog" for e in scan["safety_events"]),
        "unpaced_headroom": round(fast["metrics"]["sim_time_s"] / fast["metrics"]["wall_time_s"], 2),
        "paced_headroom": metrics["paced_headroom"],
        "aborts": len(lat),
        **{f"abort_latency_p{q}_ms": round(float(np.percentile(lat, q)), 2) for q in (50, 95, 99)},
        "abort_latency_max_ms": round(float(lat.max()), 2),
        "cpu_cores": mp.cpu_count(),
    }
    report(args.out, results)


if __name__ == "__main__":
    main()
