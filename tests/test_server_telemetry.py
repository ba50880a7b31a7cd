"""The telemetry stream (docs/api.md): authorised like the rest, events never lost and replayed on
reconnect in order, frames that decode (a viewer that stops reading: the paced test in test_server_scans.py)."""

from __future__ import annotations

import base64
import json
import time

import cv2
import httpx
import numpy as np
import pytest
from live_server import LiveServer, module_server, wait_for, wait_terminal
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from server.auth import COOKIE

TERMINAL = ("succeeded", "aborted", "failed")
SHORT = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 3.0}}


server = module_server("--unpaced")


def stream(server: LiveServer, role: str = "clinician", since: int | None = None, **headers):
    query = f"?since={since}" if since is not None else ""
    headers = {"Authorization": f"Bearer {server.tokens[role]}", **headers}
    return connect(
        f"{server.url.replace('http', 'ws')}/api/v1/telemetry{query}",
        additional_headers=headers,
        open_timeout=10,
        max_size=2**22,
    )


def events_until_terminal(ws, scan_id: str, timeout_s: float = 120.0) -> list[dict]:
    events, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        message = json.loads(ws.recv(timeout=timeout_s))
        if message["type"] == "event":
            events.append(message)
            if message["scan_id"] == scan_id and message.get("state") in TERMINAL:
                return events
    raise AssertionError(f"no terminal state for {scan_id}: {events}")


def test_the_stream_refuses_missing_credentials_foreign_origins_and_raters(server):
    url = f"{server.url.replace('http', 'ws')}/api/v1/telemetry"
    for headers in (
        {},
        {"Authorization": f"Bearer {server.tokens['clinician']}", "Origin": "https://evil.example"},
        {"Authorization": f"Bearer {server.tokens['rater']}"},
    ):
        with pytest.raises(InvalidStatus) as refused:
            connect(url, additional_headers=headers, open_timeout=10)
        assert refused.value.response.status_code == 403
    signed_in = httpx.post(f"{server.url}/api/v1/session", json={"token": server.tokens["operator"]})
    cookie = signed_in.cookies[COOKIE]
    with connect(url, additional_headers={"Cookie": f"{COOKIE}={cookie}", "Origin": server.url}, open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["role"] == "operator"


def test_a_reconnecting_client_receives_every_event_it_missed_in_order(server):
    with stream(server) as steady, stream(server) as flaky:
        start_seq = json.loads(steady.recv(timeout=10))["seq"]
        json.loads(flaky.recv(timeout=10))
        with server.client("clinician") as client:
            scan = client.post("/scans", json={**SHORT, "options": {"max_duration_s": 60.0}}).json()
            # The flaky client leaves after the scan's first event and comes back after its end.
            while True:
                first = json.loads(flaky.recv(timeout=60))
                if first["type"] == "event":
                    break
            flaky.close()
            wait_for(client, scan["id"], lambda s: s["metrics"].get("sim_time_s", 0) > 1.0, what="ran 1 s")
            client.post(f"/scans/{scan['id']}/abort")  # a safety event (the abort) in what it misses
            everything = events_until_terminal(steady, scan["id"])
    with stream(server, since=first["seq"]) as back:
        hello = json.loads(back.recv(timeout=10))
        assert hello["oldest_seq"] <= first["seq"] + 1
        missed = events_until_terminal(back, scan["id"])
    seqs = [e["seq"] for e in everything]
    assert seqs == list(range(start_seq + 1, start_seq + 1 + len(seqs))), seqs  # contiguous, in order
    assert [e["seq"] for e in missed] == [s for s in seqs if s > first["seq"]]
    assert missed == [e for e in everything if e["seq"] > first["seq"]]
    states = [e["state"] for e in everything if e["kind"] == "state" and e["scan_id"] == scan["id"]]
    assert states == ["queued", "running", "retracting", "aborted"]
    assert [e["event"]["kind"] for e in missed if e["kind"] == "safety"] == ["abort"]


def test_frames_carry_decodable_images_and_forces(server):
    with stream(server) as ws, server.client("clinician") as client:
        json.loads(ws.recv(timeout=10))
        scan = client.post("/scans", json={**SHORT, "policy": "expert", "options": {"max_duration_s": 6.0}}).json()
        frames = []
        while len(frames) < 5:
            message = json.loads(ws.recv(timeout=60))
            if message["type"] == "frame" and message["scan_id"] == scan["id"]:
                frames.append(message)
        wait_terminal(client, scan["id"])
    for frame in frames:
        us = cv2.imdecode(np.frombuffer(base64.b64decode(frame["ultrasound_jpeg"]), np.uint8), cv2.IMREAD_UNCHANGED)
        rgb = cv2.imdecode(np.frombuffer(base64.b64decode(frame["camera_jpeg"]), np.uint8), cv2.IMREAD_COLOR)
        assert us.ndim == 2 and us.shape[0] >= 64 and rgb.shape[2] == 3
        assert isinstance(frame["fz_n"], float) and len(frame["torque_nm"]) == 3
    times = [f["t"] for f in frames]
    assert times == sorted(times)
