"""The live telemetry WebSocket: state changes, safety events and frames."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from server.dependencies import PREFIX, authorise_websocket, until_disconnect

router = APIRouter()


@router.websocket(PREFIX + "/telemetry")
async def telemetry(websocket: WebSocket, since: Annotated[int | None, Query(ge=0)] = None) -> None:
    """The stream (server.telemetry): a ``hello`` with the current and oldest kept ``seq``, then
    events (every one after ``since``, in order) and frames (newest wins), as JSON messages."""
    caller = await authorise_websocket(websocket, PREFIX + "/telemetry")
    if caller is None:
        return
    hub = websocket.app.state.manager.telemetry
    await websocket.accept()
    subscriber = hub.subscribe(since)
    # A client that leaves is noticed at once, not at the next message (which, between scans,
    # may never come: the handler would outlive its client and hold up the server's shutdown).
    left = asyncio.create_task(until_disconnect(websocket))
    try:
        await websocket.send_json(
            {"type": "hello", "seq": hub.seq, "oldest_seq": hub.oldest_seq(), "role": caller.role}
        )
        while True:
            message = asyncio.create_task(subscriber.next())
            await asyncio.wait((message, left), return_when=asyncio.FIRST_COMPLETED)
            if left.done():
                message.cancel()
                return
            if message.result() is None:
                await websocket.close(code=1013, reason="too slow for the event stream: reconnect with since=")
                return
            await websocket.send_json(message.result())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        left.cancel()
        hub.unsubscribe(subscriber)
