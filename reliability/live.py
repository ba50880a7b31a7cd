"""A live console: ``ultradp serve`` in its own process, on a free port, for the tests, the
console benchmark and the reliability campaign's console scenarios.

The process is real (uvicorn, the scan thread, the robot process, SQLite on disk or
PostgreSQL), so its callers can SIGTERM and SIGKILL it and restart it on the same data folder.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
TERMINAL = ("succeeded", "aborted", "failed", "interrupted")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """``start()`` / ``stop()`` / ``kill()``; ``client(role)`` is an httpx client with that role's token."""

    def __init__(self, data: Path, *args: str, env: dict[str, str] | None = None, database_url: str | None = None):
        self.data, self.args, self.env = data, args, env or {}
        self.database_url = database_url or f"sqlite:///{(data / 'console.db').resolve()}"
        self.env["DATABASE_URL"] = self.database_url
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None
        self.log = data / "server.log"

    def start(self, timeout_s: float = 120.0, probe: str = "/readyz") -> LiveServer:
        """Start the server and wait until ``probe`` answers 200 (``/healthz``: the process answers)."""
        self.data.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", **self.env}
        command = [
            sys.executable,
            "-m",
            "ultradp.cli",
            "serve",
            "--data",
            str(self.data),
            "--port",
            str(self.port),
            *self.args,
        ]
        with open(self.log, "a") as log:
            self.process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}{probe}", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready after {timeout_s} s:\n{self.log.read_text()[-3000:]}")

    @property
    def tokens(self) -> dict[str, str]:
        lines = (self.data / "tokens.txt").read_text().splitlines()
        return dict(line.split("=", 1) for line in lines if "=" in line and not line.startswith("#"))

    def client(self, role: str | None = None, **kwargs) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.tokens[role]}"} if role else {}
        return httpx.Client(base_url=f"{self.url}/api/v1", headers=headers, timeout=30, **kwargs)

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM and wait: the running scan retracts and ends ``shutdown``."""
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout_s)

    def kill(self) -> None:
        self.process.kill()
        self.process.wait(10)


def wait_for(client: httpx.Client, scan_id: str, predicate, timeout_s: float = 180.0, what: str = "") -> dict:
    """Poll ``GET /scans/{id}`` until ``predicate(scan)``; returns the scan."""
    deadline = time.monotonic() + timeout_s
    scan = {}
    while time.monotonic() < deadline:
        scan = client.get(f"/scans/{scan_id}").raise_for_status().json()
        if predicate(scan):
            return scan
        time.sleep(0.05)
    raise AssertionError(f"scan {scan_id} never {what or 'matched'}: last {scan.get('state')} {scan.get('metrics')}")


def wait_terminal(client: httpx.Client, scan_id: str, timeout_s: float = 180.0) -> dict:
    return wait_for(client, scan_id, lambda s: s["state"] in TERMINAL, timeout_s, "ended")


def telemetry(url: str, token: str, since: int | None = None):
    """A telemetry stream (``/api/v1/telemetry``) of the console at ``url``, authorised by bearer
    ``token``; ``since``: the events after that sequence number are replayed first."""
    from websockets.sync.client import connect

    query = f"?since={since}" if since is not None else ""
    return connect(
        f"{url.replace('http', 'ws')}/api/v1/telemetry{query}",
        open_timeout=10,
        max_size=2**22,
        additional_headers={"Authorization": f"Bearer {token}"},
    )


def messages(ws, stop: threading.Event) -> Iterator[dict]:
    """A telemetry stream's messages, parsed, until ``stop`` is set."""
    while not stop.is_set():
        try:
            yield json.loads(ws.recv(timeout=0.2))
        except TimeoutError:
            continue
