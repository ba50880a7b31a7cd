"""Replays of recorded scans: the episode as JSON, its frames as JPEG, its ultrasound cine as MP4.

A scan's recording is found from its database row, never from the request: an id that names no
scan is a 404, and a recording outside the console's recordings folder is refused (404) too,
whatever the row says. A scan still recording gives 409.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2

from server.db import ScanRow, utc_text
from server.manager import TERMINAL, Conflict, NotFound
from ultradp.data.episode import Episode, jsonable
from ultradp.data.video import write_mp4

OBSERVATION_STREAMS = ("obs/t", "obs/pose", "obs/wrench", "action/executed")
IMAGES = ("ultrasound", "camera")
FRAME_RATE_HZ = 10.0  # observations are Δt = 0.1 s apart (docs/control.md)


def recording(row: ScanRow, recordings: Path) -> Episode:
    """The scan's finished episode; :class:`NotFound` if it has none (or it lies outside
    ``recordings``), :class:`Conflict` while it still records."""
    if row.state not in TERMINAL:
        raise Conflict(f"scan {row.id} is still {row.state}; its replay is ready once it ends", "scan_id")
    path = Path(row.recording or "").resolve()
    if not row.recording or path.parent != recordings.resolve() or not path.is_dir():
        raise NotFound(f"scan {row.id} has no recording", "scan_id")
    return Episode(path)


def replay_document(row: ScanRow, episode: Episode) -> dict[str, Any]:
    """The replay: per observation (10 Hz) time, probe pose, wrench and the executed action;
    the controller traces (100 Hz); safety events, live metrics, summary and the judge's
    verdict. Images are fetched by index (``frames``: how many). Where the server keeps the
    recording stays on the server: the summary goes without its ``episode`` path."""
    attrs = episode.attrs
    summary = {k: v for k, v in (attrs.get("summary") or {}).items() if k != "episode"} or None
    return jsonable(
        {
            "scan_id": row.id,
            "subject_id": row.subject_id,
            "policy": row.policy,
            "state": row.state,
            "started_at": utc_text(row.started_at),
            "end_reason": row.end_reason,
            "frames": len(episode),
            "frame_rate_hz": FRAME_RATE_HZ,
            "observations": {name.split("/")[1]: episode[name] for name in OBSERVATION_STREAMS},
            "traces": {name.split("/")[1]: episode[name] for name in episode.committed if name.startswith("trace/")},
            "safety_events": episode.events,
            "metrics": row.metrics,
            "summary": summary,
            "verdict": attrs.get("verdict"),
            "paced": attrs.get("paced"),
        }
    )


def frame_jpeg(episode: Episode, index: int, image: str) -> bytes:
    """Observation ``index``'s ultrasound or wrist-camera image as JPEG."""
    if not 0 <= index < len(episode):
        raise NotFound(f"frame {index} is outside 0..{len(episode) - 1}", "index")
    if image == "ultrasound":
        pixels = episode.group["obs/us"][index]
    else:
        pixels = cv2.cvtColor(episode.group["obs/rgb"][index], cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return data.tobytes()


def cine_mp4(episode: Episode) -> Path:
    """The ultrasound cine as H.264 MP4 at the scan's 10 frames/s, written once beside the
    episode (atomically) and reused."""
    path = episode.path.with_suffix(".mp4")
    if not path.exists():
        partial = path.with_name(f".{path.name}.{os.getpid()}.partial.mp4")
        write_mp4((frame for frame in episode["obs/us"]), partial, fps=FRAME_RATE_HZ)
        os.replace(partial, path)
    return path
