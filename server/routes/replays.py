"""Replays of recorded scans: the document, frames, DICOM and MP4."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import FileResponse, JSONResponse

from server import dicom, replays
from server.db import ScanRow
from server.dependencies import PREFIX, WATCHERS, LookedUpId, access, caller_of
from server.manager import NotFound

router = APIRouter()


def recorded(request: Request, scan_id: str) -> tuple[ScanRow, Any]:
    if len(scan_id) > 64:
        raise NotFound(f"no scan {scan_id[:64]!r}…", "scan_id")
    row = request.app.state.manager.scan_row(scan_id)
    return row, replays.recording(row, request.app.state.settings.recordings_dir)


missing = {404: {"description": "no such scan, or no recording"}, 409: {"description": "the scan still runs"}}


@router.get(PREFIX + "/scans/{scan_id}/replay", tags=["replays"], **access(*WATCHERS), responses=missing)
def replay(request: Request, scan_id: LookedUpId) -> JSONResponse:
    """The recorded scan: per observation (10 Hz) time, probe pose, wrench and executed action;
    the controller traces (100 Hz); safety events, metrics, summary and the judge's verdict.
    Images: ``/replay/frames/{index}``; the ultrasound cine: ``/video``."""
    row, episode = recorded(request, scan_id)
    return JSONResponse(replays.replay_document(row, episode))


@router.get(
    PREFIX + "/scans/{scan_id}/replay/frames/{index}",
    tags=["replays"],
    **access(*WATCHERS),
    response_class=Response,
    responses={**missing, 200: {"content": {"image/jpeg": {}}}},
)
def replay_frame(
    request: Request,
    scan_id: LookedUpId,
    index: int,
    image: Annotated[Literal["ultrasound", "camera"], Query()] = "ultrasound",
) -> Response:
    """Observation ``index``'s ultrasound (or ``image=camera``: wrist camera) image as JPEG."""
    _, episode = recorded(request, scan_id)
    return Response(replays.frame_jpeg(episode, index, image), media_type="image/jpeg")


@router.get(
    PREFIX + "/scans/{scan_id}/dicom",
    tags=["replays"],
    **access(*WATCHERS),
    response_class=Response,
    responses={**missing, 200: {"content": {"application/dicom": {}}}},
)
def dicom_export(request: Request, scan_id: LookedUpId) -> Response:
    """The ultrasound cine as a DICOM Ultrasound Multi-frame Image (Part 10 file): frame time,
    the probe's physical spacing (US Region Calibration), identifiers from the subject, UIDs
    stable across re-export."""
    row, episode = recorded(request, scan_id)
    caller = caller_of(request)
    request.app.state.db.audit("scan_export", caller.token_id, caller.role, row.id, format="dicom")
    return Response(
        dicom.export(row, episode),
        media_type="application/dicom",
        headers={"Content-Disposition": f'attachment; filename="{row.id}.dcm"'},
    )


@router.get(
    PREFIX + "/scans/{scan_id}/video",
    tags=["replays"],
    **access(*WATCHERS),
    response_class=FileResponse,
    responses={**missing, 200: {"content": {"video/mp4": {}}}},
)
def video(request: Request, scan_id: LookedUpId) -> FileResponse:
    """The ultrasound cine as H.264 MP4 (yuv420p) at 10 frames/s, one frame per observation."""
    row, episode = recorded(request, scan_id)
    return FileResponse(replays.cine_mp4(episode), media_type="video/mp4", filename=f"{row.id}.mp4")
