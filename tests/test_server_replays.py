"""Replays (issue 10): the recorded scan equals what the telemetry showed live, its cine is H.264
at the scan's frame count and rate, frames come as JPEG, the DICOM export reads back and passes
dicom3tools' dciodvfy, no id reaches a file, and a finished scan is announced to the webhook."""

from __future__ import annotations

import base64
import http.server
import io
import json
import subprocess
import threading
import time

import av
import cv2
import httpx
import numpy as np
import pydicom
import pytest
from live_server import LiveServer, module_server, wait_terminal
from websockets.sync.client import connect

from ultradp.sim.env import EnvConfig

server = module_server("--unpaced")


@pytest.fixture(scope="module")
def watched(server):
    """A scan watched live from start to end: its id and every telemetry frame received."""
    headers = {"Authorization": f"Bearer {server.tokens['operator']}"}
    with (
        connect(
            f"{server.url.replace('http', 'ws')}/api/v1/telemetry",
            additional_headers=headers,
            open_timeout=10,
            max_size=2**22,
        ) as ws,
        server.client("clinician") as client,
    ):
        body = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 6.0, "seed": 2}}
        scan_id = client.post("/scans", json=body).json()["id"]
        frames = []
        while True:
            message = json.loads(ws.recv(timeout=120))
            if message["type"] == "frame" and message["scan_id"] == scan_id:
                frames.append(message)
            if message["type"] == "event" and message["scan_id"] == scan_id and message.get("end_reason"):
                break
        wait_terminal(client, scan_id)
    return scan_id, frames


def test_the_replay_equals_what_the_telemetry_showed_live(server, watched):
    scan_id, frames = watched
    with server.client("operator") as client:
        replay = client.get(f"/scans/{scan_id}/replay").raise_for_status().json()
        scan = client.get(f"/scans/{scan_id}").json()
    obs = replay["observations"]
    t = np.asarray(obs["t"])
    assert replay["frames"] == len(t) >= 60 and len(frames) >= 5
    for frame in frames:
        (index,) = np.flatnonzero(np.isclose(t, frame["t"]))
        assert obs["wrench"][index][2] == pytest.approx(frame["fz_n"], abs=1e-9)
        assert obs["wrench"][index][3:] == pytest.approx(frame["torque_nm"], abs=1e-9)
    traces = replay["traces"]
    assert len(traces["t"]) == pytest.approx(10 * len(t), abs=20)  # 100 Hz beside 10 Hz
    assert (replay["state"], replay["end_reason"]) == (scan["state"], scan["end_reason"])
    for key in ("success", "failure"):
        assert replay["verdict"][key] == scan["verdict"][key]
    assert [e["kind"] for e in replay["safety_events"]] == [e["kind"] for e in scan["safety_events"]]
    assert replay["summary"]["duration_s"] > 0 and str(server.data) not in json.dumps(replay)  # no server path


def test_the_cine_is_h264_at_the_scans_frame_count_and_rate(server, watched):
    scan_id, _ = watched
    with server.client("clinician") as client:
        replay = client.get(f"/scans/{scan_id}/replay").json()
        response = client.get(f"/scans/{scan_id}/video")
    assert response.status_code == 200 and response.headers["content-type"] == "video/mp4"
    with av.open(io.BytesIO(response.content)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.average_rate == 10
        decoded = [f.to_ndarray(format="gray") for f in container.decode(stream)]
    assert len(decoded) == replay["frames"]


def _decoded(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED).astype(float)


def _same_picture(a: np.ndarray, b: np.ndarray) -> bool:
    """Two JPEG encodings of one image: the same picture, not the same pixels (speckle)."""
    if a.shape != b.shape:
        return False
    if a.std() < 1.0 or b.std() < 1.0:  # a blank frame (no contact, a black camera)
        return abs(a.mean() - b.mean()) < 2.0
    return np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9


def test_frames_come_as_jpeg_and_match_the_live_ones(server, watched):
    scan_id, frames = watched
    with server.client("operator") as client:
        t = np.asarray(client.get(f"/scans/{scan_id}/replay").json()["observations"]["t"])
        for live in (
            frames[len(frames) // 2],
            max(frames, key=lambda f: _decoded(base64.b64decode(f["ultrasound_jpeg"])).std()),
        ):
            (index,) = np.flatnonzero(np.isclose(t, live["t"]))
            for image, key in (("ultrasound", "ultrasound_jpeg"), ("camera", "camera_jpeg")):
                response = client.get(f"/scans/{scan_id}/replay/frames/{index}", params={"image": image})
                assert response.headers["content-type"] == "image/jpeg"
                assert _same_picture(_decoded(response.content), _decoded(base64.b64decode(live[key]))), (image, index)


def test_no_id_reaches_a_file_and_raters_see_no_open_replay(server, watched):
    scan_id, _ = watched
    with server.client("operator") as client:
        for path in (
            "/scans/no-such-scan/replay",
            "/scans/..%2F..%2F..%2Fetc%2Fpasswd/replay",
            "/scans/%2E%2E/video",
            f"/scans/{'x' * 5000}/replay",
            "/scans/tokens.txt/video",
            f"/scans/{scan_id}/replay/frames/99999",
            f"/scans/{scan_id}/replay/frames/-1",
        ):
            response = client.get(path)
            assert response.status_code == 404, (path, response.status_code, response.text[:200])
            assert response.headers["content-type"] == "application/problem+json"
    with server.client("rater") as rater:
        assert rater.get(f"/scans/{scan_id}/replay").status_code == 403


def test_the_dicom_export_reads_back_and_passes_dciodvfy(server, watched, tmp_path):
    scan_id, _ = watched
    with server.client("operator") as client:
        replay = client.get(f"/scans/{scan_id}/replay").json()
        scan = client.get(f"/scans/{scan_id}").json()
        first, again = (client.get(f"/scans/{scan_id}/dicom") for _ in range(2))
    assert first.status_code == 200 and first.headers["content-type"] == "application/dicom"
    ds = pydicom.dcmread(io.BytesIO(first.content))
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.3.1" and ds.Modality == "US"
    assert int(ds.NumberOfFrames) == replay["frames"] and ds.pixel_array.shape == (replay["frames"], 128, 128)
    assert float(ds.FrameTime) == 100.0 and ds.TimezoneOffsetFromUTC == "+0000"
    region = ds.SequenceOfUltrasoundRegions[0]
    us = EnvConfig().scene.ultrasound
    assert region.PhysicalUnitsXDirection == 3 and region.PhysicalDeltaX == pytest.approx(us.lateral_spacing_m * 100)
    assert region.PhysicalDeltaY == pytest.approx(us.depth_m / us.height_px * 100)
    assert ds.PatientID == scan["subject"]["id"] and ds.PatientSex == "F"
    reread = pydicom.dcmread(io.BytesIO(again.content))  # a re-export: the same study, series and instance
    for key in ("StudyInstanceUID", "SeriesInstanceUID", "SOPInstanceUID"):
        assert reread[key].value == ds[key].value
    assert np.array_equal(reread.pixel_array, ds.pixel_array)
    path = tmp_path / "scan.dcm"
    path.write_bytes(first.content)
    checked = subprocess.run(["dciodvfy", str(path)], capture_output=True, text=True, timeout=60)
    errors = [line for line in (checked.stdout + checked.stderr).splitlines() if line.startswith("Error")]
    assert not errors, "\n".join(errors)


def test_an_oversized_body_is_refused_before_the_route_runs(server):
    with server.client("clinician") as client:
        before = client.get("/subjects").json()
        huge = {"id": "huge", "notes": "x" * (2 << 20)}
        declared = client.post("/subjects", json=huge)  # with its Content-Length
        streamed = client.post(
            "/subjects",
            content=(b"x" * 65536 for _ in range(40)),  # chunked, no length
            headers={"Content-Type": "application/json"},
        )
        for response in (declared, streamed):
            assert response.status_code == 413, response.text[:200]
            assert response.json()["errors"][0]["field"] == "body"
        assert client.get("/subjects").json() == before  # nothing changed
        # A route that never reads its body acted on a chunked one before its 413 was sent (the robot latched).
        stop = client.post("/robot/stop", content=(b"x" * 65536 for _ in range(17)))
        assert stop.status_code == 413 and stop.json()["errors"][0]["field"] == "body"
        assert client.get("/robot").json()["stopped"] is False


def test_no_console_path_reaches_a_file_or_fails(server):
    for path in ("..%2Fserver%2Fapp.py", "%2Fetc%2Fpasswd", "index.html%00", "index.html%00.js", "x" * 5000):
        response = httpx.get(f"{server.url}/console/{path}")  # a NUL or a too long name failed with 500
        assert response.status_code == 404, (path[:40], response.status_code, response.text[:200])
        assert response.headers["content-type"] == "application/problem+json"
        assert response.json()["errors"][0]["field"] == "path"


def test_a_finished_scan_is_announced_to_the_webhook(tmp_path):
    received: list[dict] = []

    class Receiver(http.server.BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 (http.server's name)
            received.append(json.loads(self.rfile.read(int(self.headers["Content-Length"]))))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args):
            pass

    receiver = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Receiver)
    threading.Thread(target=receiver.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{receiver.server_address[1]}/hooks/ultradp"
    server = LiveServer(tmp_path / "console", "--unpaced", env={"ULTRADP_WEBHOOK_URL": url}).start()
    try:
        with server.client("integration") as client:
            body = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 2.0}}
            scan = wait_terminal(client, client.post("/scans", json=body).json()["id"])
            deadline = time.monotonic() + 20
            while not received and time.monotonic() < deadline:
                time.sleep(0.05)
            (event,) = received
            assert event["event"] == "scan.completed" and event["scan_id"] == scan["id"]
            assert (event["state"], event["end_reason"]) == (scan["state"], scan["end_reason"])
            assert event["verdict"]["success"] == scan["verdict"]["success"]
            assert client.get(event["links"]["replay"].removeprefix("/api/v1")).status_code == 200
    finally:
        server.kill()
        receiver.shutdown()
