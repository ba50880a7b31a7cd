"""The live 3D view behind the console's proxy: refused without credentials or from a foreign
Origin, Viser bound to loopback only, and its websocket forwarded from the console's own origin."""

from __future__ import annotations

import time

import httpx
import msgspec
import numpy as np
import pytest
import viser
from live_server import module_server, wait_terminal
from viser._messages import ViewerCameraMessage
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from reliability.security import listening_addresses
from server.auth import COOKIE
from server.robot import artery_column
from server.view import MESH_MAX_FACES, VIEW_SECRET_HEADER, ClientScene, LiveView, ViewFrame, mark_column
from ultradp.policies.visual_servo import VisualServoPolicy

server = module_server("--unpaced")


def test_viser_listens_on_loopback_only(server):
    sockets = listening_addresses(server.process.pid)
    assert len(sockets) >= 2, sockets  # the API and Viser
    assert {address for address, _ in sockets} == {"0100007F"}, sockets  # 127.0.0.1, nothing else


def test_a_local_client_without_the_consoles_secret_cannot_open_visers_transport(server):
    """Issue 29, item 4: another process on the machine that finds Viser's port gets neither its
    page nor its websocket (403); only the console's authenticated proxy reaches it."""
    ports = [port for _, port in listening_addresses(server.process.pid) if port != server.port]
    assert len(ports) == 1, ports
    page = httpx.get(f"http://127.0.0.1:{ports[0]}/", timeout=10)
    assert page.status_code == 403 and "Viser" not in page.text
    with pytest.raises(InvalidStatus) as refused:
        connect(f"ws://127.0.0.1:{ports[0]}", subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10)
    assert refused.value.response.status_code == 403
    with server.client("clinician") as client:  # the proxy still opens it, under a policy of its own
        proxied = client.get("/view/")
    assert proxied.status_code == 200 and "Viser" in proxied.text
    policy = proxied.headers["content-security-policy"]
    assert "connect-src 'self'" in policy and "frame-ancestors 'self'" in policy and "object-src 'none'" in policy
    assert str(ports[0]) not in server.log.read_text()  # nor is the port in the log


def test_the_view_is_refused_without_credentials_or_from_a_foreign_origin(server):
    assert httpx.get(f"{server.url}/api/v1/view/").status_code == 401
    foreign = httpx.get(
        f"{server.url}/api/v1/view/",
        headers={"Origin": "https://evil.example", "Authorization": f"Bearer {server.tokens['clinician']}"},
    )
    assert foreign.status_code == 403
    with server.client("rater") as rater:  # raters see only blinded replays
        assert rater.get("/view/").status_code == 403
    url = f"{server.url.replace('http', 'ws')}/api/v1/view"
    for headers in (
        {},
        {"Cookie": f"{COOKIE}=forged", "Origin": server.url},
        {"Authorization": f"Bearer {server.tokens['clinician']}", "Origin": "https://evil.example"},
    ):
        with pytest.raises(InvalidStatus) as refused:
            connect(url, additional_headers=headers, open_timeout=10)
        assert refused.value.response.status_code == 403


def test_the_proxy_forwards_only_names_of_visers_files_and_answers_problems(server):
    # A NUL or a 5000-character name failed with 500, and Viser's own 404 came back as an empty octet stream.
    with server.client("clinician") as client:
        for path in ("..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd", "index.html%00", "x" * 5000, "no-such-file.js"):
            response = client.get(f"/view/{path}")
            assert response.status_code == 404, (path[:40], response.status_code, response.text[:200])
            assert response.headers["content-type"] == "application/problem+json"
            assert response.json()["errors"][0]["field"] == "path"
        assert client.get("/view/index.html").status_code == 200


def test_the_page_and_its_websocket_come_from_the_consoles_own_origin(server):
    with httpx.Client(base_url=server.url) as browser:
        browser.post("/api/v1/session", json={"token": server.tokens["operator"]}, headers={"Origin": server.url})
        page = browser.get("/api/v1/view/")
        assert page.status_code == 200 and "Viser" in page.text and page.headers["content-type"].startswith("text/html")
        cookie = browser.cookies[COOKIE]
    # The client derives its websocket from the page's URL (same origin, the path without the slash).
    with server.client("clinician") as client:
        scan = client.post(
            "/scans", json={"subject": "default", "policy": "scripted", "options": {"max_duration_s": 8.0}}
        ).json()
        with connect(
            f"{server.url.replace('http', 'ws')}/api/v1/view",
            open_timeout=10,
            additional_headers={"Cookie": f"{COOKIE}={cookie}", "Origin": server.url},
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        ) as ws:
            assert ws.subprotocol == f"viser-v{viser.__version__}"
            ws.send(CAMERA)  # through the proxy to Viser: this client now has its own scene
            received = [ws.recv(timeout=20) for _ in range(3)]  # the scene, the panels, updates of the scan
        wait_terminal(client, scan["id"])
    assert all(isinstance(m, bytes) and m for m in received)  # Viser's msgpack scene messages


def test_the_detected_artery_column_is_marked_in_red():
    us = np.full((128, 128), 90, np.uint8)
    marked = mark_column(us, 40.4)
    assert marked.shape == (128, 128, 3)
    assert np.all(marked[:, 40] == (220, 30, 30)) and np.all(marked[:, 45] == 90)
    assert np.array_equal(mark_column(us, None), np.repeat(us[..., None], 3, axis=2))  # nothing detected
    policy = VisualServoPolicy.from_file()
    policy.reset(0)
    assert artery_column(policy) is None
    policy.last_diagnostics = {"landmark_found": True, "landmark_column": 63.5}
    assert artery_column(policy) == 63.5


def test_the_views_robot_is_decimated_keeping_its_shape_and_materials():
    """The Panda's visual meshes as the view loads them: none over the face budget, each big one
    still covering its original's extent (within 1 cm) and area (within 5 %) and keeping its material;
    small ones as they were."""
    full, light = LiveView._load_urdf(light=False).scene, LiveView._load_urdf().scene
    assert sum(len(m.faces) for m in full.geometry.values()) > 100_000
    assert max(len(m.faces) for m in light.geometry.values()) <= MESH_MAX_FACES
    assert sum(len(m.faces) for m in light.geometry.values()) < 40_000
    for name, mesh in full.geometry.items():
        decimated = light.geometry[name]
        if len(mesh.faces) > MESH_MAX_FACES:
            assert np.allclose(decimated.bounds, mesh.bounds, atol=1e-2), name  # 6 mm at most (link 5)
            assert decimated.area == pytest.approx(mesh.area, rel=0.05), name  # a surface, not scattered triangles
            assert decimated.visual.material.baseColorFactor.tolist() == mesh.visual.material.baseColorFactor.tolist()
        else:
            assert np.array_equal(decimated.faces, mesh.faces), name


def _frame(k: int, predicted=(0.01, -0.02, 0.0)) -> ViewFrame:
    return ViewFrame(
        t=0.1 * k,
        q=np.zeros(9),
        probe_pose9=np.r_[0.6, 0.1, 0.5, 1, 0, 0, 0, 1, 0],
        us=np.zeros((128, 128), np.uint8),
        rgb=np.zeros((64, 64, 3), np.uint8),
        wrench=np.array([0.1, 0.2, 2.0 + k, 0.03, -0.04, 0.0]),
        fz_desired_n=2.5,
        torque_predicted_nm=np.array(predicted, dtype=float),
        state="running",
        progress=0.1,
        events=[],
    )


def test_the_charts_trace_force_and_torque_measured_against_desired_and_predicted():
    view = LiveView()
    try:
        scene = ClientScene(view.server, view._urdf)
        scene.update(_frame(0))
        scene.update(_frame(1, predicted=[np.nan] * 3))  # holding: no chunk runs
        t, fz, fz_desired = scene.force_chart.data
        assert np.allclose(t, [0.0, 0.1]) and np.allclose(fz, [2.0, 3.0]) and np.allclose(fz_desired, 2.5)
        _, tau_x, tau_x_predicted, tau_y, tau_y_predicted = scene.torque_chart.data
        assert np.allclose(tau_x, 0.03) and np.allclose(tau_y, -0.04)
        assert tau_x_predicted[0] == 0.01 and tau_y_predicted[0] == -0.02 and np.isnan(tau_x_predicted[1])
    finally:
        view.close()


CAMERA = msgspec.msgpack.encode(  # what a browser's Viser client reports first (then it counts as connected)
    ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(1.0, 1.0, 1.0),
        fov=1.0,
        near=0.01,
        far=100.0,
        image_height=480,
        image_width=640,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    ).as_serializable_dict()
)


def _viser_client(view: LiveView):
    """A protocol-level Viser client, connected directly, with the secret (as the console's proxy does)."""
    ws = connect(
        f"ws://127.0.0.1:{view.port}",
        subprotocols=[f"viser-v{viser.__version__}"],
        max_size=None,
        open_timeout=10,
        additional_headers={VIEW_SECRET_HEADER: view.secret},
    )
    ws.send(CAMERA)
    return ws


def _until(predicate, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_each_client_has_its_own_scene_and_a_frozen_one_stops_following():
    view = LiveView()
    try:
        with _viser_client(view), _viser_client(view):
            _until(lambda: len(view.scenes) == 2)
            first, second = view.scenes.values()
            assert first.target is not second.target  # one scene and panel set per client
            view.update(_frame(0))
            first.frozen.value = True  # as the client's own checkbox does
            view.update(_frame(1))
            assert np.allclose(first.force_chart.data[1], [2.0]) and np.allclose(second.force_chart.data[1], [2.0, 3.0])
        _until(lambda: not view.watched)  # the scenes go with their clients
    finally:
        view.close()


def test_a_viewer_that_connects_late_sees_the_scan_as_it_is_and_how_it_ended():
    """Issue 29, item 10: a new viewer saw a running scan as "starting" until the next frame, and
    an aborted one as "retracting" for good (frames stop at the retract)."""
    view = LiveView()
    try:
        meshes = {"table": (np.zeros((3, 3)), np.array([[0, 1, 2]]))}
        view.show_subject("scan-1", meshes)
        view.update(_frame(3))
        with _viser_client(view):
            _until(lambda: len(view.scenes) == 1)
            (late,) = view.scenes.values()
            assert "starting" not in late.status.content and "t = " in late.status.content, late.status.content
            view.end("another-scan", "aborted", "abort_request")  # a cancelled queued scan: not the one on view
            assert "aborted" not in late.status.content
            view.end("scan-1", "aborted", "abort_request")
            assert late.status.content.endswith("aborted (abort_request)")
        with _viser_client(view):  # a viewer that comes after the end sees the end
            _until(lambda: len(view.scenes) == 1)
            (after,) = view.scenes.values()
            assert after.status.content.endswith("aborted (abort_request)"), after.status.content
    finally:
        view.close()


def test_a_client_gets_a_scene_cheap_to_draw_in_software():
    """Decision 49: no shadows, no environment map (its prefiltering held a software-WebGL page
    for seconds), and the image plane one node whose image is replaced, not a node per frame."""
    view = LiveView()
    try:
        messages: list[dict] = []
        with _viser_client(view) as ws:
            _until(lambda: len(view.scenes) == 1)
            for k in range(1, 4):  # one frame at a time: Viser coalesces updates of a node not yet sent
                frame = _frame(k)
                frame.us = np.full((128, 128), 40 * k, np.uint8)
                view.update(frame)
                deadline = time.monotonic() + 20
                while (
                    sum(m.get("name") == "/probe/image" and m["type"] == "SceneNodeUpdateMessage" for m in messages) < k
                ):
                    assert time.monotonic() < deadline, f"frame {k} did not update the image plane"
                    messages += _viser_messages(ws.recv(timeout=20))
        kinds = {m["type"]: m for m in messages}
        assert kinds["EnableLightsMessage"]["cast_shadow"] is False
        assert kinds["EnvironmentMapMessage"]["hdri_data"] is None  # sent, so the client's default map is off
        assert sum(m["type"] == "ImageMessage" and m["name"] == "/probe/image" for m in messages) == 1
    finally:
        view.close()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short recorded scan (scripted policy) and its episode."""
    from ultradp.data.episode import Episode
    from ultradp.policies.registry import make_policy
    from ultradp.scan import run_scan
    from ultradp.sim.env import EnvConfig
    from ultradp.sim.subject import load_subject

    path = tmp_path_factory.mktemp("replay") / "scan.zarr"
    run_scan(load_subject("default"), make_policy("scripted"), EnvConfig(max_duration_s=3.0), 4, path)
    return Episode(path)


def test_a_replay_scene_scrubs_robot_probe_images_and_charts_together(recorded):
    from server.view import ReplayTrack

    track = ReplayTrack.from_episode("scan-1", recorded)
    t, wrench, pose = recorded["obs/t"], recorded["obs/wrench"], recorded["obs/pose"]
    assert len(track.frames) == len(t) and set(track.meshes) == {"neck", "torso", "head", "table"}
    view = LiveView()
    try:
        scene = ClientScene(view.server, view._urdf)
        scene.replay("r1", track)
        for k in (len(t) - 1, 5, 17):  # forwards and backwards
            scene.timeline.value = float(t[k])  # as the slider (or PUT …/time) does
            chart_t, fz, _ = scene.force_chart.data
            assert chart_t[-1] == pytest.approx(t[k]) and fz[-1] == pytest.approx(wrench[k, 2])
            assert len(chart_t) == min(k + 1, 100)  # the charts' 10 s window ends at the replayed time
            assert np.allclose(scene.probe.position, pose[k, :3])
            assert np.array_equal(scene.camera_image.image, recorded["obs/rgb"][k])
            us = np.repeat(recorded["obs/us"][k][..., None], 3, axis=2)  # no detection recorded: unmarked
            assert np.array_equal(scene.image_plane.image, us) and np.array_equal(scene.us_image.image, us)
            traced = min(int(np.searchsorted(recorded["trace/t"], t[k])), len(recorded["trace/t"]) - 1)
            traced_q = recorded["trace/q"][traced]
            assert np.allclose(scene.robot._urdf.cfg[:7], traced_q)
        assert "Replay" in scene.status.content
        view.update(_frame(0))  # a scene in replay mode does not follow the live scan
        assert scene.force_chart.data[0][-1] == pytest.approx(t[17])
    finally:
        view.close()


def test_a_replay_page_gets_its_own_scene_and_follows_the_rest_timeline(server):
    with server.client("clinician") as client:
        scan = client.post(
            "/scans", json={"subject": "default", "policy": "scripted", "options": {"max_duration_s": 3.0, "seed": 9}}
        ).json()
        wait_terminal(client, scan["id"])
        opened = client.post("/view/replays", json={"scan_id": scan["id"]}).raise_for_status().json()
        assert opened["frames"] >= 30 and opened["page"] == f"/api/v1/view/replay/{opened['id']}/"
        page = client.get(opened["page"].removeprefix("/api/v1"))
        assert page.status_code == 200 and "Viser" in page.text
        with connect(
            f"{server.url.replace('http', 'ws')}{opened['page'].rstrip('/')}",
            open_timeout=10,
            additional_headers={"Authorization": f"Bearer {server.tokens['clinician']}"},
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        ) as ws:
            ws.send(CAMERA)
            messages = _viser_messages(ws.recv(timeout=20))
            seek = client.put(f"/view/replays/{opened['id']}/time", json={"t": 1.5})
            assert seek.status_code == 200 and seek.json() == {"t": 1.5}
            deadline = time.monotonic() + 20
            while not any(_slider_value(m) == 1.5 for m in messages):
                assert time.monotonic() < deadline, "the slider never moved"
                messages += _viser_messages(ws.recv(timeout=20))
        assert client.put(f"/view/replays/{opened['id']}/time", json={"t": -1}).status_code == 422
        assert client.post("/view/replays", json={"scan_id": "no-such-scan"}).status_code == 404
    with server.client("operator") as other:  # a replay belongs to whoever opened it
        assert other.put(f"/view/replays/{opened['id']}/time", json={"t": 1.0}).status_code == 404
        assert other.get(opened["page"].removeprefix("/api/v1")).status_code == 404


def _viser_messages(data: bytes) -> list[dict]:
    """The messages of one Viser websocket window: [decompressed size, compressed size (both
    8-byte little-endian)], zstd-compressed msgpack ``{"messages": […]}``, then raw buffers."""
    import zstandard

    compressed = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        data[16 : 16 + compressed], max_output_size=int.from_bytes(data[:8], "little")
    )
    return list(msgspec.msgpack.decode(inner)["messages"])


def _slider_value(message: dict) -> float | None:
    """The value a Viser GUI update message sets (None for any other message)."""
    if message.get("type") == "GuiUpdateMessage" and "value" in message.get("updates", {}):
        return message["updates"]["value"]
    return None
