"""The live 3D view: a Viser scene of the scan, reached only through the console's proxy.

Viser binds 127.0.0.1 on an ephemeral port; ``server.app`` serves its page and forwards its
websocket at ``/api/v1/view/`` behind the console's authentication and Origin rule. Viser itself
answers nobody else: its server refuses (403) every request and WebSocket upgrade without the
per-start secret the proxy adds (:func:`_guarded_viser`), so another process on the machine that
finds the port sees nothing. The scene:
the Panda (the project's one URDF, through yourdfpy and ViserUrdf) posed from the measured joint
angles, the subject's body (torso, neck surface, head) on its table, the probe's frame with the
B-mode image drawn in its image plane; panels with the ultrasound and wrist-camera images,
rolling charts of F_z (measured and desired) and of the contact torques τ_x, τ_y (measured, and
the policy's prediction, which is reported, never commanded), and the scan's state and safety
events. Each client has a scene of its own (:class:`ClientScene`), which it may freeze while the
others follow the scan, or which replays a recorded scan (:class:`ReplayTrack`) with a timeline
slider that scrubs the robot, the image plane, the images and the charts together; the replay's
page is the same Viser page, at ``/api/v1/view/replay/<id>/``, and its time can also be set over
REST, so a web page's own timeline drives it. The view only shows: nothing in it reaches the
scan manager. Updates
come from the scan manager's thread at most every 0.1 s, and only while someone watches.
"""

from __future__ import annotations

import contextlib
import hmac
import inspect
import io
import secrets
import socket
import tempfile
import threading
import uuid
from collections import OrderedDict, deque
from collections.abc import Iterator
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import viser
import websockets.asyncio.server
import yourdfpy
from viser.extras import ViserUrdf

from ultradp.geometry import transform_from_pose9
from ultradp.robot_description import TOOL, scanning_robot_urdf
from ultradp.sim.env import EnvState

CHART_SECONDS = 10.0
MESH_MAX_FACES = 1500  # the Panda's visual meshes (127 k faces in all) are decimated to at most this many each
UPDATE_INTERVAL_S = 0.1  # the robot process sends an update at most this often


@dataclass
class ViewFrame:
    """What the view shows of one observation (world frame; wrench in the probe frame)."""

    t: float  # sim time (s)
    q: np.ndarray  # joint angles (rad)
    probe_pose9: np.ndarray
    us: np.ndarray  # B-mode, uint8
    rgb: np.ndarray  # wrist camera, uint8
    wrench: np.ndarray  # measured contact wrench (N, N·m)
    fz_desired_n: float
    torque_predicted_nm: np.ndarray  # the executed action's predicted τ (NaN while not running a chunk)
    state: str
    progress: float
    events: list[dict]
    artery_column: float | None = None  # the policy's landmark detection (image column)


VIEW_SECRET_HEADER = "X-UltraDP-View-Secret"  # what the console's proxy adds to reach Viser


@contextlib.contextmanager
def _guarded_viser(secret: str) -> Iterator[None]:
    """While a ViserServer starts: the ``websockets`` server it opens refuses (403) every HTTP
    request and WebSocket upgrade whose :data:`VIEW_SECRET_HEADER` is not ``secret``, before
    Viser's own request handler (its file server) sees it. Viser (pinned 1.1.1) opens its server
    with ``websockets.asyncio.server.serve`` from its start-up thread before its constructor
    returns; ``tests/test_server_view.py`` checks that a client without the secret is refused."""
    module = websockets.asyncio.server
    original = module.serve

    def serve(handler: Any, *args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        async def guard(connection: Any, request: Any) -> Any:
            if not hmac.compare_digest(request.headers.get(VIEW_SECRET_HEADER, ""), secret):
                return connection.respond(HTTPStatus.FORBIDDEN, "the 3D view opens through the console only\n")
            answer = process_request(connection, request) if process_request is not None else None
            return await answer if inspect.isawaitable(answer) else answer

        return original(handler, *args, process_request=guard, **kwargs)

    module.serve = serve
    try:
        yield
    finally:
        module.serve = original


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    return viser.transforms.SO3.from_matrix(rotation).wxyz


class ClientScene:
    """One client's scene and panels (``target``: a Viser client, or the server for all): the
    robot, the neck, the probe and its image plane, the images, the charts, the state and the
    safety events. Each client has its own, so that one can be frozen (or replay a recorded
    scan) while the others follow the live scan."""

    def __init__(self, target: viser.ViserServer | viser.ClientHandle, urdf: yourdfpy.URDF):
        self.target = target
        self.robot = ViserUrdf(target, urdf, root_node_name="/robot")
        self.probe = target.scene.add_frame("/probe", axes_length=0.03, axes_radius=0.001)
        depth = TOOL.face_length_m  # the image plane hangs below the face, as wide as the array
        self.image_plane = target.scene.add_image(
            "/probe/image",
            np.zeros((128, 128, 3), np.uint8),
            render_width=TOOL.face_length_m,
            render_height=depth,
            position=(0.0, 0.0, depth / 2),
            wxyz=_wxyz(_plane_rotation()),
        )
        gui = target.gui
        self.frozen = gui.add_checkbox(
            "Freeze this view", initial_value=False, hint="stop following the scan here; other viewers go on"
        )
        self.status = gui.add_markdown("**No scan running**")
        self.us_image = gui.add_image(np.zeros((128, 128, 3), np.uint8), label="Ultrasound")
        self.camera_image = gui.add_image(np.zeros((64, 64, 3), np.uint8), label="Wrist camera")
        self._trace: deque[tuple[float, ...]] = deque(maxlen=int(CHART_SECONDS / UPDATE_INTERVAL_S))
        self.force_chart = gui.add_uplot(
            data=(np.zeros(1),) * 3,
            series=(
                {"label": "t (s)"},
                {"label": "F_z measured (N)", "stroke": "#d62728"},
                {"label": "F_z desired (N)", "stroke": "#1f77b4"},
            ),
            title="Contact force",
            aspect=2.0,
        )
        self.torque_chart = gui.add_uplot(
            data=(np.zeros(1),) * 5,
            series=(
                {"label": "t (s)"},
                {"label": "τ_x measured (N·m)", "stroke": "#d62728"},
                {"label": "τ_x predicted (N·m)", "stroke": "#ff9896", "dash": [4, 4]},
                {"label": "τ_y measured (N·m)", "stroke": "#1f77b4"},
                {"label": "τ_y predicted (N·m)", "stroke": "#aec7e8", "dash": [4, 4]},
            ),  # fmt: skip
            title="Contact torque (probe frame)",
            aspect=2.0,
        )
        self.events = gui.add_markdown("")
        self.track: ReplayTrack | None = None
        self.replay_id: str | None = None

    def show_subject(self, scan_id: str, meshes: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """A new scan: the subject's body (torso, neck, head) and the table (world) and clean charts."""
        for name, (vertices, faces) in meshes.items():
            color, opacity = ((90, 115, 150), 1.0) if name == "table" else ((230, 190, 170), 0.85)
            self.target.scene.add_mesh_simple(
                f"/subject/{name}", vertices.astype(np.float32), faces.astype(np.uint32), color=color, opacity=opacity
            )
        self._trace.clear()
        self.status.content = f"**Scan** `{scan_id}` — starting"
        self.events.content = ""

    def update(self, frame: ViewFrame) -> None:
        """The next live frame: appended to the charts, then drawn."""
        self._trace.append(_chart_row(frame))
        self._draw(frame)

    def replay(self, replay_id: str, track: ReplayTrack) -> None:
        """Replay mode: this client's scene shows ``track`` (and no longer follows the live
        scan), with a timeline slider that scrubs the robot, the image plane, the images and the
        charts together."""
        self.track, self.replay_id = track, replay_id
        self.show_subject(track.scan_id, track.meshes)
        self.frozen.visible = False
        self.timeline = self.target.gui.add_slider(
            "Timeline (s)", min=0.0, max=max(track.duration_s, 0.1), step=0.1, initial_value=0.0, order=-1.0
        )
        self.timeline.on_update(lambda _: self.seek(self.timeline.value))
        self.seek(0.0)

    def seek(self, t: float) -> None:
        """Show the replayed scan at time ``t`` (s, clipped to the recording): the last
        observation at or before it, and the charts' window ending there."""
        frames = self.track.frames
        index = max(int(np.searchsorted(self.track.t, t + 1e-9, side="right")) - 1, 0)
        self._trace.clear()
        self._trace.extend(_chart_row(f) for f in frames[max(index + 1 - self._trace.maxlen, 0) : index + 1])
        self._draw(frames[index], replaying=True)

    def _draw(self, frame: ViewFrame, replaying: bool = False) -> None:
        """The robot, the probe and its image plane, the panels, the charts from ``_trace``. The
        artery column the policy detected is marked in red."""
        us = mark_column(frame.us, frame.artery_column)
        fz = float(frame.wrench[2])
        if np.all(np.isfinite(frame.q[:7])):  # recordings made before joint angles were traced have none
            self.robot.update_cfg(np.asarray(frame.q[:7], dtype=float))
        pose = transform_from_pose9(frame.probe_pose9)
        self.probe.position, self.probe.wxyz = pose[:3, 3], _wxyz(pose[:3, :3])
        self.image_plane.image = us  # the same node: the browser swaps its texture
        self.us_image.image = us
        self.camera_image.image = frame.rgb
        columns = np.asarray(self._trace, dtype=float).T  # NaN leaves a gap in a chart
        self.force_chart.data = tuple(columns[:3])
        self.torque_chart.data = (columns[0], *columns[3:])
        what = "Replay" if replaying else frame.state
        self.status.content = (
            f"**{what}** — {frame.state}, t = {frame.t:.1f} s, progress {frame.progress * 100:.0f} %, F_z {fz:.2f} N"
        )
        if frame.events or replaying:
            lines = [f"- {e['t']:.2f} s `{e['kind']}` → {e['response']}" for e in frame.events[-5:]]
            self.events.content = "**Safety events**\n" + "\n".join(lines) if lines else ""

    def show_end(self, scan_id: str, state: str, end_reason: str | None) -> None:
        """The scan is over: its final state, which no frame carries (frames stop at the retract)."""
        self.status.content = f"**Scan** `{scan_id}` — {state}" + (f" ({end_reason})" if end_reason else "")


def _chart_row(frame: ViewFrame) -> tuple[float, ...]:
    """t, F_z measured and desired, τ_x measured and predicted, τ_y measured and predicted."""
    tau, predicted = frame.wrench[3:5], frame.torque_predicted_nm[:2]
    return (frame.t, float(frame.wrench[2]), frame.fz_desired_n, tau[0], predicted[0], tau[1], predicted[1])


@dataclass
class ReplayTrack:
    """A recorded scan as the view replays it: one :class:`ViewFrame` per observation."""

    scan_id: str
    t: np.ndarray  # observation times (s)
    frames: list[ViewFrame]
    meshes: dict[str, tuple[np.ndarray, np.ndarray]]

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    @classmethod
    def from_episode(cls, scan_id: str, episode) -> ReplayTrack:
        """From a recorded :class:`ultradp.data.episode.Episode`: joint angles, desired force and
        controller state taken from the 100 Hz traces at each observation's time."""
        t = episode["obs/t"]
        trace_t = episode["trace/t"]
        at = np.clip(np.searchsorted(trace_t, t), 0, max(len(trace_t) - 1, 0))

        def traced(name: str, shape: tuple[int, ...]) -> np.ndarray:
            if episode.committed.get(name, 0) == 0 or len(trace_t) == 0:
                return np.full((len(t), *shape), np.nan)
            return episode[name][at]

        q, fz_desired, states = traced("trace/q", (7,)), traced("trace/force_desired_n", ()), traced("trace/state", ())
        us, rgb, pose, wrench = episode["obs/us"], episode["obs/rgb"], episode["obs/pose"], episode["obs/wrench"]
        executed, events = episode["action/executed"], episode.events
        duration = max(float(t[-1]), 1e-9) if len(t) else 1.0
        frames = [
            ViewFrame(
                t=float(t[i]),
                q=q[i],
                probe_pose9=pose[i],
                us=us[i],
                rgb=rgb[i],
                wrench=wrench[i],
                fz_desired_n=float(fz_desired[i]),
                torque_predicted_nm=executed[i, 12:15] if i < len(executed) else np.full(3, np.nan),
                state=_state_name(states[i]),
                progress=float(t[i]) / duration,
                events=[e for e in events if e["t"] <= t[i]],
            )
            for i in range(len(t))
        ]
        return cls(scan_id, t, frames, episode.meshes)


def _state_name(code: float) -> str:
    return EnvState(int(code)).name.lower() if np.isfinite(code) else "recorded"


MAX_REPLAYS = 8  # replays kept open (each holds its recording's images); the oldest goes first


@dataclass
class Replay:
    """A replay opened by ``owner`` (a token id): its track and the time its scenes show."""

    owner: str
    track: ReplayTrack
    t: float = 0.0


class LiveView:
    """See the module docstring; ``port`` is Viser's (loopback only). Every client that
    connects gets its own :class:`ClientScene` (``scenes``, by client id), which follows the
    live scan unless frozen, or replays a recorded scan when it connected through a replay's
    page (:meth:`open_replay`, :meth:`expect`)."""

    def __init__(self):
        self.port, self.secret = _free_port(), secrets.token_urlsafe(32)
        # Viser prints its address whatever ``verbose`` says; the port stays out of the log.
        with _guarded_viser(self.secret), contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host="127.0.0.1", port=self.port, label="UltraDP scan", verbose=False)
        # Lit without shadows and without an environment map (its prefiltering, in software
        # WebGL, held the page for seconds): the default lights and a sky/ground fill. Decision 49.
        self.server.scene.configure_default_lights(cast_shadow=False)
        self.server.scene.configure_environment_map(hdri=None)
        self.server.scene.add_light_hemisphere(
            "/fill", sky_color=(255, 255, 255), ground_color=(120, 110, 100), intensity=1.5
        )
        # Framed on the robot and the neck (world, m; the table top at z = 0.30), from above the head end.
        self.server.initial_camera.look_at = (0.5, 0.0, 0.4)
        self.server.initial_camera.position = (1.1, 0.9, 1.2)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self._lock = threading.Lock()
        self._urdf = self._load_urdf()
        self.scenes: dict[int, ClientScene] = {}
        self.replays: OrderedDict[str, Replay] = OrderedDict()
        self._subject: tuple[str, dict] | None = None  # the latest scan's id and body meshes (world)
        self._latest: ViewFrame | None = None  # its latest frame, for a client that connects later
        self._ended: tuple[str, str, str | None] | None = None  # its id, final state and end reason, once over
        self._expected: str | None = None  # the replay the next client to connect shows (None: live)
        self._connected = threading.Event()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @staticmethod
    def _load_urdf(light: bool = True) -> yourdfpy.URDF:
        """The scanning robot with its visual meshes, decimated by :func:`light_meshes` (``light``)."""
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "robot.urdf"
            path.write_text(scanning_robot_urdf(TOOL))
            urdf = yourdfpy.URDF.load(str(path), load_meshes=True, build_scene_graph=True)
        if light:
            light_meshes(urdf.scene)
        return urdf

    def _connect(self, client: viser.ClientHandle) -> None:
        scene = ClientScene(client, self._urdf)
        with self._lock:
            replay_id, self._expected = self._expected, None
            replay = self.replays.get(replay_id) if replay_id else None
            if replay is not None:
                scene.replay(replay_id, replay.track)
                scene.timeline.value = replay.t
            elif self._subject is not None:  # what the others see: the latest frame, or how the scan ended
                scene.show_subject(*self._subject)
                if self._latest is not None:
                    scene.update(self._latest)
                if self._ended is not None:
                    scene.show_end(*self._ended)
            self.scenes[client.client_id] = scene
        self._connected.set()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self.scenes.pop(client.client_id, None)

    def expect(self, replay_id: str | None) -> None:
        """The next client to connect is the live view (None) or replay ``replay_id``. The proxy
        connects one client at a time: ``expect``, connect, :meth:`wait_connected`."""
        self._connected.clear()
        self._expected = replay_id

    def wait_connected(self, timeout_s: float = 10.0) -> bool:
        return self._connected.wait(timeout_s)

    def open_replay(self, owner: str, track: ReplayTrack) -> str:
        """Keep ``track`` for ``owner`` under a new random id; its page is ``/view/replay/<id>/``."""
        replay_id = uuid.uuid4().hex
        with self._lock:
            self.replays[replay_id] = Replay(owner, track)
            while len(self.replays) > MAX_REPLAYS:
                self.replays.popitem(last=False)
        return replay_id

    def replay(self, replay_id: str, owner: str) -> Replay | None:
        """The replay if it exists and ``owner`` opened it."""
        with self._lock:
            replay = self.replays.get(replay_id)
        return replay if replay is not None and replay.owner == owner else None

    def seek(self, replay_id: str, t: float) -> float:
        """Every scene of the replay shows time ``t`` (clipped to the recording); returns it."""
        with self._lock:
            replay = self.replays[replay_id]
            replay.t = float(np.clip(t, 0.0, replay.track.duration_s))
            for scene in self.scenes.values():
                if scene.replay_id == replay_id:
                    scene.timeline.value = replay.t
        return replay.t

    @property
    def watched(self) -> bool:
        """Whether anyone follows the live scan."""
        return any(scene.track is None for scene in list(self.scenes.values()))

    def show_subject(self, scan_id: str, meshes: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """A new scan: the subject's body and the table (``Scene.body_meshes``), for every client
        that follows the live scan."""
        with self._lock:
            self._subject, self._latest, self._ended = (scan_id, meshes), None, None
            for scene in self.scenes.values():
                if scene.track is None:
                    scene.show_subject(*self._subject)

    def update(self, frame: ViewFrame) -> None:
        """Every client's scene that follows the live scan; called from the scan manager's thread."""
        with self._lock:
            self._latest = frame
            for scene in self.scenes.values():
                if scene.track is None and not scene.frozen.value:
                    scene.update(frame)

    def end(self, scan_id: str, state: str, end_reason: str | None) -> None:
        """Scan ``scan_id`` ended (or was cancelled; shown only if it is the scan on view)."""
        with self._lock:
            if self._subject is None or self._subject[0] != scan_id:
                return
            self._ended = (scan_id, state, end_reason)
            for scene in self.scenes.values():
                if scene.track is None:
                    scene.show_end(*self._ended)

    def close(self) -> None:
        self.server.stop()


def light_meshes(scene: trimesh.Scene, max_faces: int = MESH_MAX_FACES) -> None:
    """Decimate (quadric error, in place) each mesh of ``scene`` that has more than ``max_faces``
    faces, keeping its surface and its material. A browser without a GPU draws WebGL in software
    on the console page's own thread, which waits meanwhile: the full Panda (127 k faces) held it
    long enough, under load, to miss the heartbeat (decision 49; benchmarks/console_view.py)."""
    for name, mesh in list(scene.geometry.items()):
        if len(mesh.faces) > max_faces:
            welded = mesh.copy()  # the COLLADA meshes come as loose triangles: decimated so, they fall apart
            welded.merge_vertices(merge_tex=True, merge_norm=True)
            light = welded.simplify_quadric_decimation(face_count=max_faces)
            if isinstance(mesh.visual, trimesh.visual.TextureVisuals):
                light.visual = trimesh.visual.TextureVisuals(material=mesh.visual.material)
            scene.geometry[name] = light


def mark_column(us: np.ndarray, column: float | None) -> np.ndarray:
    """The grey B-mode image as RGB with the detected artery column drawn in red (as the paper's
    figure marks it); unmarked when the policy detected nothing or has no detector."""
    rgb = np.repeat(us[..., None], 3, axis=2) if us.ndim == 2 else us.copy()
    if column is not None and np.isfinite(column):
        c = int(round(float(np.clip(column, 0, rgb.shape[1] - 1))))
        rgb[:, max(c - 1, 0) : c + 1] = (220, 30, 30)
    return rgb


def _plane_rotation() -> np.ndarray:
    """The image's own frame in the probe frame: image x along the array (probe +y), image y
    down the beam (probe +z)."""
    return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
