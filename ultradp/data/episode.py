"""The episode: one schema for the scan recorder, the training dataset and the console's replays.

An episode is a zarr (v3) group, written incrementally while the scan runs:

    attrs     schema, software version, subject snapshot, seed, placement, policy, checkpoint,
              configuration, times (UTC, RFC 3339), status, end reason, summary, safety
              events, and ``committed``: how many rows of each stream are complete
    obs/      t (s), us (uint8), rgb (uint8), depth (uint16, 0.1 mm; 0 = masked), pose (9),
              wrench (6): one row per observation, Δt = 0.1 s apart
    gt/       the frame's ground truth (``ultradp.sim.truth``): cca_in_image, cca_column,
              cca_lateral_m, cca_depth_m, plane_s_m, bifurcation_offset_m,
              bifurcation_in_view, contact_fraction — for judges, never for policies
    action/   executed (15): the action the loop executed in the interval after each
              observation (NaN while holding or retracting)
    chunks/   t, obs_index, accepted, actions (H × 15): every chunk the policy returned
    trace/    the controller at 100 Hz: t, pose_desired, pose_measured, force_desired_n,
              wrench_measured, true_fz_n, mode, state, tau, q (measured joint angles, rad)
    scene/    <name>/vertices (N × 3, m, world), <name>/faces: the subject's torso, neck and
              head and the table as simulated (``Scene.body_meshes``), written once at the start

Rows are buffered and flushed at least once per second of simulated time and once per
second of wall time; every file write is atomic (zarr's local store writes a temporary file
and renames it) and ``committed`` is updated after the data, so an episode whose writer was
killed still opens, with every row up to its last flush. The files are written in the
background: by a thread per flush, or, for a loop paced to the wall clock, by a
:class:`WriterProcess` (zarr's writes are Python, and in the loop's process they take its
interpreter lock from the 1 kHz steps; decision 51).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue
import shutil
import signal
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import zarr

import ultradp
from ultradp.processes import die_with_parent, name_process, portable_error

SCHEMA = "ultradp.episode/1"
DEPTH_SCALE_M = 1e-4  # depth is stored in units of 0.1 mm


def utc_now() -> str:
    """The current time, UTC, RFC 3339."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def rgb_uint8(rgbd: np.ndarray) -> np.ndarray:
    """The RGB of a wrist RGB-D frame (float, [0, 1]) as 8-bit, as recorded and streamed."""
    return np.clip(np.rint(rgbd[..., :3] * 255.0), 0, 255).astype(np.uint8)


def _streams(us_shape: tuple[int, int], camera_shape: tuple[int, int], horizon: int) -> dict[str, tuple]:
    """name → (row shape, dtype, rows per chunk)."""
    obs, trace = 10, 100  # one second of each
    h, w = camera_shape
    return {
        "obs/t": ((), "f8", obs),
        "obs/us": (us_shape, "u1", obs),
        "obs/rgb": ((h, w, 3), "u1", obs),
        "obs/depth": ((h, w), "u2", obs),
        "obs/pose": ((9,), "f8", obs),
        "obs/wrench": ((6,), "f8", obs),
        "action/executed": ((15,), "f8", obs),
        "gt/cca_in_image": ((), "bool", obs),
        "gt/cca_column": ((), "f8", obs),
        "gt/cca_lateral_m": ((), "f8", obs),
        "gt/cca_depth_m": ((), "f8", obs),
        "gt/plane_s_m": ((), "f8", obs),
        "gt/bifurcation_offset_m": ((), "f8", obs),
        "gt/bifurcation_in_view": ((), "bool", obs),
        "gt/contact_fraction": ((), "f8", obs),
        "chunks/t": ((), "f8", 4),
        "chunks/obs_index": ((), "i4", 4),
        "chunks/accepted": ((), "bool", 4),
        "chunks/actions": ((horizon, 15), "f8", 4),
        "trace/t": ((), "f8", trace),
        "trace/pose_desired": ((9,), "f8", trace),
        "trace/pose_measured": ((9,), "f8", trace),
        "trace/force_desired_n": ((), "f8", trace),
        "trace/wrench_measured": ((6,), "f8", trace),
        "trace/true_fz_n": ((), "f8", trace),
        "trace/mode": ((), "i1", trace),
        "trace/state": ((), "i1", trace),
        "trace/tau": ((7,), "f8", trace),
        "trace/q": ((7,), "f8", trace),
    }


class EpisodeWriter:
    """Writes one episode. ``metadata`` goes into the group's attributes at once. ``process``:
    the flushes are written by that :class:`WriterProcess` rather than by a thread of this one."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, Any],
        us_shape: tuple[int, int],
        camera_shape: tuple[int, int],
        horizon: int,
        process: WriterProcess | None = None,
    ):
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"episode {self.path} already exists")
        self._spec = _streams(us_shape, camera_shape, horizon)
        self._committed = dict.fromkeys(self._spec, 0)
        self._events: list[dict] = []
        self._attrs = {
            "schema": SCHEMA,
            "software_version": ultradp.__version__,
            "created_at": utc_now(),
            "status": "recording",
            **jsonable(metadata),
        }
        # The empty episode is built beside its path and renamed into place (atomic), so a writer
        # killed at any moment leaves either no episode or one that opens.
        creating = self.path.with_name(f".{self.path.name}.creating-{os.getpid()}")
        shutil.rmtree(creating, ignore_errors=True)
        self.group = zarr.open_group(str(creating), mode="w-")
        for name, (shape, dtype, rows) in self._spec.items():
            self.group.create_array(name, shape=(0, *shape), chunks=(rows, *shape), dtype=dtype)
        self.group.attrs.put({**self._attrs, "committed": dict(self._committed), "events": []})
        os.rename(creating, self.path)
        self.group = zarr.open_group(str(self.path), mode="r+")
        self._arrays = {name: self.group[name] for name in self._spec}
        self._buffers: dict[str, list] = {name: [] for name in self._spec}
        self._last_flush = (0.0, time.monotonic())
        self._process = process
        self._writing: threading.Thread | None = None
        self._write_error: BaseException | None = None

    def add_observation(self, obs, executed_action: np.ndarray, truth) -> None:
        """One observation (:class:`ultradp.sim.env.Observation`), the action executed after it
        and the frame's ground truth (:class:`ultradp.sim.truth.FrameTruth`)."""
        rgbd = obs.rgbd
        self._push("obs/t", obs.t)
        self._push("obs/us", obs.us)
        self._push("obs/rgb", rgb_uint8(rgbd))
        self._push("obs/depth", np.clip(np.rint(rgbd[..., 3] / DEPTH_SCALE_M), 0, 65535).astype(np.uint16))
        self._push("obs/pose", obs.pose)
        self._push("obs/wrench", obs.wrench)
        self._push("action/executed", executed_action)
        for name, value in truth.as_dict().items():
            self._push(f"gt/{name}", value)
        self._maybe_flush(obs.t)

    def add_chunk(self, t: float, obs_index: int, actions: Any, accepted: bool) -> None:
        """A chunk the policy returned (any shape it had is kept if it is H × 15, else NaN)."""
        horizon = self._spec["chunks/actions"][0][0]
        stored = np.full((horizon, 15), np.nan)
        if isinstance(actions, np.ndarray) and actions.ndim == 2 and actions.shape[1] == 15:
            rows = min(len(actions), horizon)
            stored[:rows] = actions[:rows]
        self._push("chunks/t", t)
        self._push("chunks/obs_index", obs_index)
        self._push("chunks/accepted", accepted)
        self._push("chunks/actions", stored)

    def add_meshes(self, meshes: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """The scene's body meshes (name → (vertices N × 3 in world (m), faces M × 3)), once."""
        for name, (vertices, faces) in meshes.items():
            self.group.create_array(f"scene/{name}/vertices", data=np.asarray(vertices, np.float32))
            self.group.create_array(f"scene/{name}/faces", data=np.asarray(faces, np.int32))

    def add_traces(self, traces: dict[str, np.ndarray]) -> None:
        """Controller traces as drained from the environment (blocks of rows)."""
        for name, values in traces.items():
            self._buffers[f"trace/{name}"].append(np.asarray(values))

    def add_events(self, events: list[dict]) -> None:
        """Safety events (dicts) since the last call; written with the next flush."""
        self._events.extend(jsonable(events))

    def _push(self, name: str, value: Any) -> None:
        self._buffers[name].append(value)

    def _maybe_flush(self, sim_t: float) -> None:
        self._collect(None)  # a finished write's failure surfaces at the next observation
        last_sim, last_wall = self._last_flush
        if sim_t - last_sim >= 1.0 - 1e-9 or time.monotonic() - last_wall >= 1.0:
            self.flush(sim_t, wait=False)

    def flush(self, sim_t: float | None = None, wait: bool = True) -> None:
        """Write every buffered row, then the attributes that say they are complete. The files
        are written in the background (a paced loop must not wait ≈0.1 s for them), one flush
        after the other; ``wait`` returns once they are on disk. A failed write raises here, at
        the next flush, or at the next observation once it has been written."""
        batch = {
            name: np.concatenate(rows) if name.startswith("trace/") else np.asarray(rows, self._spec[name][1])
            for name, rows in self._buffers.items()
            if rows
        }
        self._buffers = {name: [] for name in self._spec}
        attrs = {**self._attrs, "events": list(self._events)}
        if self._process is not None:
            self._collect(WriterProcess.MAX_PENDING - 1)
            self._process.submit(self.path, batch, attrs)
        else:
            self.wait()
            self._writing = threading.Thread(target=self._write, args=(batch, attrs), name="episode-writer")
            self._writing.start()
        self._last_flush = (sim_t if sim_t is not None else self._last_flush[0], time.monotonic())
        if wait:
            self.wait()

    def wait(self) -> None:
        """Return once every flush so far is on disk (raises if one failed)."""
        self._collect(0)

    def _collect(self, leave: int | None) -> None:
        """Raise the failure of a flush written by now; with ``leave``, once at most that many
        flushes are still being written (0: every one; a thread writes one at a time)."""
        if self._process is not None:
            self._write_error = self._process.collect(leave) or self._write_error
        elif self._writing is not None and (leave == 0 or not self._writing.is_alive()):
            self._writing.join()
            self._writing = None
        if self._write_error is not None:
            error, self._write_error = self._write_error, None
            raise OSError(f"episode {self.path}: a write failed") from error

    def _write(self, batch: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        try:
            write_flush(self.group, self._arrays, self._committed, batch, attrs)
        except BaseException as error:  # handed to the loop's thread at the next flush
            self._write_error = error

    def set_metadata(self, **values: Any) -> None:
        """Add attributes (written with the next flush)."""
        self._attrs.update(jsonable(values))

    def close(self, end_reason: str, summary: dict[str, Any]) -> None:
        """Flush everything and mark the episode complete."""
        self._attrs.update(status="complete", end_reason=end_reason, ended_at=utc_now(), summary=jsonable(summary))
        self.flush()


def write_flush(
    group: zarr.Group,
    arrays: dict[str, zarr.Array],
    committed: dict[str, int],
    batch: dict[str, np.ndarray],
    attrs: dict[str, Any],
) -> None:
    """Append ``batch``'s rows to ``arrays`` after their ``committed`` rows (updated), then the
    group's attributes ``attrs`` with the new counts."""
    for name, rows in batch.items():
        array, start = arrays[name], committed[name]
        data = np.asarray(rows, dtype=array.dtype)
        array.resize((start + len(data), *array.shape[1:]))
        array[start:] = data
        committed[name] = start + len(data)
    group.attrs.put({**attrs, "committed": dict(committed)})


class WriterProcess:
    """Writes the flushes of successive episodes in a process of its own, for a loop paced to
    the wall clock: a second of recording is ≈0.1–0.2 s of zarr's Python on two cores, which in
    the loop's process took the interpreter lock from the 1 kHz steps at every flush (decision 51).
    The loop's thread only queues each flush (the queue's thread pickles it); the process
    answers each one, in order, with its failure or None. It runs at the priority the server
    has (nice 0), below the loop's, and dies with the process that started it."""

    NAME, NICE = "ultradp-writer", 0  # its process name (``/proc/<pid>/comm``) and priority
    MAX_PENDING = 5  # flushes (seconds of recording) queued at most; the loop waits beyond

    def __init__(self) -> None:
        context = mp.get_context("spawn")
        self._flushes, self._answers = context.Queue(), context.Queue()
        self._process = context.Process(
            target=_write_flushes, args=(self._flushes, self._answers, os.getpid()), name="episode-writer", daemon=True
        )
        self._process.start()
        self._pending = 0  # flushes queued and not answered yet

    @property
    def pid(self) -> int:
        return self._process.pid

    def submit(self, path: Path, batch: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        """Queue one flush of the episode at ``path`` (its writer made the group)."""
        self._flushes.put((str(path), batch, attrs))
        self._pending += 1

    def collect(self, leave: int | None = None) -> BaseException | None:
        """The first failure among the flushes answered by now; with ``leave``, once at most
        that many are unanswered (0: every one). A process that died is a failure."""
        failure = None
        while self._pending:
            must = leave is not None and self._pending > leave
            try:
                answer = self._answers.get(timeout=1.0) if must else self._answers.get_nowait()
            except queue.Empty:
                if not self._process.is_alive():
                    self._pending = 0
                    return failure or OSError(f"the episode writer's process exited ({self._process.exitcode})")
                if not must:
                    break
                continue
            self._pending -= 1
            failure = failure or answer
        return failure

    def close(self) -> None:
        if self._process.is_alive():
            self._flushes.put(None)
            self._process.join(10)
        if self._process.is_alive():
            self._process.kill()


def _write_flushes(flushes: Any, answers: Any, parent_pid: int) -> None:
    """The writer process: write each queued flush into its episode (the latest one held open)."""
    die_with_parent(parent_pid)
    name_process(WriterProcess.NAME)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its caller ends it
    try:
        os.setpriority(os.PRIO_PROCESS, 0, WriterProcess.NICE)  # from the loop's priority down to the server's
    except OSError:
        pass
    current: tuple[str, zarr.Group, dict, dict] | None = None
    while (flush := flushes.get()) is not None:
        path, batch, attrs = flush
        try:
            if current is None or current[0] != path:
                group = zarr.open_group(path, mode="r+")
                committed = dict(group.attrs["committed"])
                current = (path, group, {name: group[name] for name in committed}, committed)
            write_flush(current[1], current[2], current[3], batch, attrs)
            answers.put(None)
        except BaseException as error:
            current = None  # opened afresh by a next flush
            answers.put(portable_error(error))


class Episode:
    """A recorded episode, read-only. Streams are trimmed to their committed rows."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.group = zarr.open_group(str(self.path), mode="r")
        self.attrs = dict(self.group.attrs)
        if self.attrs.get("schema") != SCHEMA:
            raise ValueError(f"{self.path} is not an UltraDP episode (schema {self.attrs.get('schema')!r})")
        self.committed: dict[str, int] = self.attrs["committed"]

    def __getitem__(self, name: str) -> np.ndarray:
        """One stream, e.g. ``episode["obs/pose"]`` or ``episode["trace/true_fz_n"]``."""
        return self.group[name][: self.committed[name]]

    def __len__(self) -> int:
        return self.committed["obs/t"]

    @property
    def rgbd(self) -> np.ndarray:
        """The wrist camera as the policy saw it: N × H × W × 4 float32 (RGB [0, 1], depth m)."""
        rgb = self["obs/rgb"].astype(np.float32) / 255.0
        depth = self["obs/depth"].astype(np.float32) * DEPTH_SCALE_M
        return np.concatenate([rgb, depth[..., None]], axis=-1)

    @property
    def meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The body meshes written at the start (``scene/``); empty for an episode without."""
        if "scene" not in self.group:
            return {}
        scene = self.group["scene"]
        return {name: (scene[name]["vertices"][:], scene[name]["faces"][:]) for name, _ in scene.groups()}

    @property
    def events(self) -> list[dict]:
        return self.attrs.get("events", [])

    @property
    def complete(self) -> bool:
        return self.attrs.get("status") == "complete"

    def arrays(self) -> dict[str, np.ndarray]:
        """Every stream, trimmed (for comparisons and exports)."""
        return {name: self[name] for name in self.committed}


def jsonable(value: Any) -> Any:
    """Plain, strict JSON types: numpy values become numbers and lists, NaN and ±∞ null."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
