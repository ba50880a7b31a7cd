"""The 3D view's proxy: Viser's page and websocket behind the console's authentication, and replays in it."""

from __future__ import annotations

import asyncio
import contextlib
import re
from typing import Any

import httpx
import websockets.asyncio.client
from fastapi import APIRouter, Request, Response, WebSocket, WebSocketDisconnect
from starlette.exceptions import HTTPException as StarletteHTTPException

from server import problems, replays
from server.dependencies import PREFIX, WATCHERS, access, authorise_websocket, caller_of, links
from server.manager import NotFound
from server.problems import Problem
from server.schemas import ViewReplayCreate, ViewReplayTime

VIEW_FILE = re.compile(r"(?:[A-Za-z0-9_.-]+/)*[A-Za-z0-9_.-]*")  # a Viser client file (or its folder's index)

VIEW_FILE_MAX = 200  # characters

VIEW_POLICY = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob:; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
    "worker-src 'self' blob:; connect-src 'self' blob: data:; object-src 'none'; base-uri 'none'; "
    "form-action 'none'; frame-ancestors 'self'"
)

router = APIRouter()


def running_view(state: Any, field: str):
    if state.view is None:
        raise Problem(404, "the 3D view is not running on this server", field)
    return state.view


def owned_replay(request: Request, replay_id: str):
    view = running_view(request.app.state, "replay_id")
    if view.replay(replay_id[:64], caller_of(request).token_id) is None:
        raise NotFound(f"no replay {replay_id[:64]!r} of yours in the 3D view", "replay_id")
    return view


async def viser_page(view: Any, path: str) -> Response:
    """Viser's file at ``path``; a path that could name no file of Viser's (a ``..``, a NUL, an
    absurd length), and any error Viser answers, is a problem document."""
    if len(path) > VIEW_FILE_MAX or not VIEW_FILE.fullmatch(path) or ".." in path.split("/"):
        raise Problem(404, f"no 3D-view file {path[:64]!r}", "path")
    from server.view import VIEW_SECRET_HEADER  # with Viser, loaded only where the view runs

    try:
        async with httpx.AsyncClient(timeout=10) as client:
            upstream = await client.get(
                f"http://127.0.0.1:{view.port}/{path}", headers={VIEW_SECRET_HEADER: view.secret}
            )
    except httpx.HTTPError:
        raise Problem(502, "the 3D view did not answer", "path") from None
    if upstream.status_code >= 500:
        raise Problem(502, f"the 3D view failed ({upstream.status_code})", "path")
    if upstream.status_code >= 400:
        raise Problem(404, f"no 3D-view file {path[:64]!r}", "path")
    media = upstream.headers.get("content-type", "application/octet-stream")
    return Response(
        upstream.content,
        status_code=upstream.status_code,
        media_type=media,
        headers={"Cache-Control": "no-store", "Content-Security-Policy": VIEW_POLICY},
    )


@router.post(
    PREFIX + "/view/replays",
    tags=["view"],
    status_code=201,
    **access(*WATCHERS),
    responses={
        201: links(SeekReplay=("put", "/view/replays/{replay_id}/time", "replay_id")),
        404: {"description": "no such scan, or no recording"},
        409: {"description": "the scan still runs"},
    },
)
def open_view_replay(request: Request, body: ViewReplayCreate) -> dict[str, Any]:
    """Replay a recorded scan in a 3D-view scene of its own: the page to open (``page``) has
    a timeline slider; ``PUT …/time`` moves it too, so a web page's timeline drives it."""
    from server.view import ReplayTrack  # with Viser, loaded only where the view runs

    view = running_view(request.app.state, "body.scan_id")
    row = request.app.state.manager.scan_row(body.scan_id)
    episode = replays.recording(row, request.app.state.settings.recordings_dir)
    track = ReplayTrack.from_episode(row.id, episode)
    replay_id = view.open_replay(caller_of(request).token_id, track)
    return {
        "id": replay_id,
        "scan_id": row.id,
        "page": f"{PREFIX}/view/replay/{replay_id}/",
        "frames": len(track.frames),
        "duration_s": track.duration_s,
    }


@router.put(PREFIX + "/view/replays/{replay_id}/time", tags=["view"], **access(*WATCHERS))
def seek_view_replay(request: Request, replay_id: str, body: ViewReplayTime) -> dict[str, float]:
    """Show the replay at ``t`` (s from the scan's start, clipped to the recording) in every
    scene of it; returns the time shown."""
    return {"t": owned_replay(request, replay_id).seek(replay_id, body.t)}


@router.get(
    PREFIX + "/view/replay/{replay_id}/{path:path}", tags=["view"], include_in_schema=False, **access(*WATCHERS)
)
async def view_replay_page(request: Request, replay_id: str, path: str) -> Response:
    """The Viser client for one replay (its websocket, below, tells the view which replay)."""
    return await viser_page(owned_replay(request, replay_id), path)


@router.get(PREFIX + "/view/{path:path}", tags=["view"], include_in_schema=False, **access(*WATCHERS))
async def view_page(request: Request, path: str) -> Response:
    """The Viser client (one self-contained page), fetched from Viser on 127.0.0.1; a path that
    is one of the API's own resources (``replays``) answers 405 with its methods."""
    if problems.documented_methods(request):
        raise StarletteHTTPException(405)
    return await viser_page(running_view(request.app.state, "path"), path)


@router.websocket(PREFIX + "/view")
async def view_socket(websocket: WebSocket) -> None:
    """The live page's websocket, forwarded both ways to Viser's (same origin as the page)."""
    await forward_view(websocket, None)


@router.websocket(PREFIX + "/view/replay/{replay_id}")
async def view_replay_socket(websocket: WebSocket, replay_id: str) -> None:
    """A replay page's websocket: its client gets a scene that replays ``replay_id``."""
    await forward_view(websocket, replay_id)


connecting = asyncio.Lock()  # one Viser client connects at a time, so each gets its own scene


async def forward_view(websocket: WebSocket, replay_id: str | None) -> None:
    caller = await authorise_websocket(
        websocket, PREFIX + ("/view" if replay_id is None else "/view/replay/{replay_id}")
    )
    if caller is None:
        return
    view = websocket.app.state.view
    if view is None or (replay_id is not None and view.replay(replay_id[:64], caller.token_id) is None):
        detail = "the 3D view is not running" if view is None else f"no replay {replay_id[:64]!r} of yours"
        await websocket.send_denial_response(
            problems.problem_response(
                404, detail, [{"field": "path" if view is None else "replay_id", "message": detail}]
            )
        )
        return
    offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    # The page's socket opens at once (with Viser's protocol, the one it offers), so what the page
    # sends first, its camera, waits here rather than being dropped by a page that is not yet
    # connected. Viser counts a client as connected at that first camera message; the next client
    # waits until then (at most 15 s), so each scene goes to the page it was meant for.
    from server.view import VIEW_SECRET_HEADER

    await websocket.accept(subprotocol=offered[0] if offered else None)
    await connecting.acquire()
    try:
        view.expect(replay_id)
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{view.port}",
            max_size=None,
            subprotocols=offered or None,
            open_timeout=10,
            additional_headers={VIEW_SECRET_HEADER: view.secret},
        )
    except BaseException:
        connecting.release()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close(code=1011, reason="the 3D view did not answer")
        raise

    async def release_when_connected() -> None:  # or when this client goes first
        try:
            await asyncio.to_thread(view.wait_connected, 15.0)
        finally:
            connecting.release()

    async def downstream() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)

    async def upstream_pump() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            await upstream.send(message["bytes"] if message.get("bytes") is not None else message["text"])

    releasing = asyncio.create_task(release_when_connected())
    tasks = [asyncio.create_task(downstream()), asyncio.create_task(upstream_pump())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (*tasks, releasing):
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)  # a side that closed first is no error
        await upstream.close()
    with contextlib.suppress(RuntimeError, WebSocketDisconnect):
        await websocket.close()
