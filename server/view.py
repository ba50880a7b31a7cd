"""The live 3D view: a Viser scene of the scan, reached only through the console's proxy.

Viser binds 127.0.0.1 on an ephemeral port; ``server.app`` serves its page and forwards its
websocket at ``/api/v1/view/`` behind the console's authentication and Origin rule. The scene:
the Panda (the project's one URDF, through yourdfpy and ViserUrdf) posed from the measured joint
angles, the subject's neck surface, the probe's frame with the B-mode image drawn in its image
plane; panels with the ultrasound and wrist-camera images, a rolling F_z chart (measured and
desired) and the scan's state and safety events. The view only shows: nothing in it reaches the
scan manager. Updates come from the scan thread at most every 0.1 s, and only while someone
watches.
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from ultradp.geometry import transform_from_pose9
from ultradp.robot_description import TOOL, scanning_robot_urdf

CHART_SECONDS = 10.0
UPDATE_INTERVAL_S = 0.1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    return viser.transforms.SO3.from_matrix(rotation).wxyz


class LiveView:
    """See the module docstring; ``port`` is Viser's (loopback only)."""

    def __init__(self):
        self.port = _free_port()
        self.server = viser.ViserServer(host="127.0.0.1", port=self.port, label="UltraDP scan", verbose=False)
        self._lock = threading.Lock()
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "robot.urdf"
            path.write_text(scanning_robot_urdf(TOOL))
            urdf = yourdfpy.URDF.load(str(path), load_meshes=True, build_scene_graph=True)
        self.robot = ViserUrdf(self.server, urdf, root_node_name="/robot")
        self.probe = self.server.scene.add_frame("/probe", axes_length=0.03, axes_radius=0.001)
        self.plane = None
        self.neck = None
        gui = self.server.gui
        self.status = gui.add_markdown("**No scan running**")
        self.us_image = gui.add_image(np.zeros((128, 128, 3), np.uint8), label="Ultrasound")
        self.camera_image = gui.add_image(np.zeros((64, 64, 3), np.uint8), label="Wrist camera")
        self._trace: deque[tuple[float, float, float]] = deque(maxlen=int(CHART_SECONDS / UPDATE_INTERVAL_S))
        self.chart = gui.add_uplot(
            data=(np.zeros(1), np.zeros(1), np.zeros(1)),
            series=(
                {"label": "t (s)"},
                {"label": "F_z measured (N)", "stroke": "#d62728"},
                {"label": "F_z desired (N)", "stroke": "#1f77b4"},
            ),  # fmt: skip
            title="Contact force",
            aspect=2.0,
        )
        self.events = gui.add_markdown("")
        self._last = 0.0

    @property
    def watched(self) -> bool:
        return bool(self.server.get_clients())

    def show_subject(self, scan_id: str, neck_world_from_subject: np.ndarray, vertices: np.ndarray,
                     faces: np.ndarray) -> None:  # fmt: skip
        """A new scan: the subject's neck surface (subject frame → world) and a clean chart."""
        with self._lock:
            world = (neck_world_from_subject[:3, :3] @ vertices.T).T + neck_world_from_subject[:3, 3]
            self.neck = self.server.scene.add_mesh_simple("/subject/neck", world.astype(np.float32),
                                                          faces.astype(np.uint32), color=(230, 190, 170),
                                                          opacity=0.85)  # fmt: skip
            self._trace.clear()
            self.status.content = f"**Scan** `{scan_id}` — starting"
            self.events.content = ""

    def due(self) -> bool:
        return self.watched and time.monotonic() - self._last >= UPDATE_INTERVAL_S - 1e-3

    def update(self, q: np.ndarray, probe_pose9: np.ndarray, us: np.ndarray, rgb: np.ndarray, t: float,
               fz: float, fz_desired: float, state: str, progress: float, events: list[dict],
               artery_column: float | None = None) -> None:  # fmt: skip
        """The robot, the probe and its image plane, the panels; called from the scan thread.
        ``artery_column``: the policy's landmark detection (image column), marked in red."""
        us = mark_column(us, artery_column)
        with self._lock:
            self._last = time.monotonic()
            self.robot.update_cfg(np.asarray(q[:7], dtype=float))
            pose = transform_from_pose9(probe_pose9)
            self.probe.position, self.probe.wxyz = pose[:3, 3], _wxyz(pose[:3, :3])
            depth = TOOL.face_length_m  # the image plane hangs below the face, as wide as the array
            self.plane = self.server.scene.add_image("/probe/image", us, render_width=TOOL.face_length_m,
                                                     render_height=depth, position=(0.0, 0.0, depth / 2),
                                                     wxyz=_wxyz(_plane_rotation()))  # fmt: skip
            self.us_image.image = us
            self.camera_image.image = rgb
            self._trace.append((t, fz if np.isfinite(fz) else np.nan, fz_desired))
            columns = np.asarray(self._trace).T
            self.chart.data = tuple(columns)
            self.status.content = f"**{state}** — t = {t:.1f} s, progress {progress * 100:.0f} %, F_z {fz:.2f} N"
            if events:
                lines = [f"- {e['t']:.2f} s `{e['kind']}` → {e['response']}" for e in events[-5:]]
                self.events.content = "**Safety events**\n" + "\n".join(lines)

    def close(self) -> None:
        self.server.stop()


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
