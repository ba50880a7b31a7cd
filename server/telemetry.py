"""The console's telemetry: what a watcher of a scan receives (docs/api.md).

Two kinds of message reach a subscriber:

- **events** — state changes and safety events, each with a sequence number (``seq``, from 1,
  in order, per server process). They are never dropped: the hub keeps the last
  ``log_size`` of them, a subscriber that (re)connects with ``since=N`` first receives every
  event after ``N`` still in the log, and one too slow to take its events is disconnected
  (to reconnect with ``since``) rather than skipped;
- **frames** — at most 10 Hz, sent by the robot process while someone subscribes: the
  ultrasound image and the wrist camera's RGB as JPEG (base64), the latest force and torque
  samples, the scan's live metrics. Each subscriber has a slot for one frame; a newer frame
  replaces an unsent one (newest wins), so a slow viewer sees fewer frames and never slows the
  scan loop, which only ever writes into slots.

Publishing is thread-safe (the scan manager's thread and request threads publish); subscribers are
consumed from the server's asyncio loop.
"""

from __future__ import annotations

import asyncio
import base64
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

MAX_QUEUED_EVENTS = 1000  # per subscriber: beyond this it is disconnected, to replay with since=


@dataclass
class Subscriber:
    loop: asyncio.AbstractEventLoop
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    events: deque = field(default_factory=deque)
    frame: dict | None = None
    overflowed: bool = False
    frames_sent: int = 0
    frames_replaced: int = 0

    def _notify(self) -> None:
        self.loop.call_soon_threadsafe(self.wake.set)

    async def next(self) -> dict | None:
        """The next message (events first), or None once the subscriber overflowed."""
        while True:
            if self.overflowed:
                return None
            if self.events:
                return self.events.popleft()
            if self.frame is not None:
                frame, self.frame = self.frame, None
                self.frames_sent += 1
                return frame
            self.wake.clear()
            if self.events or self.frame is not None or self.overflowed:
                continue
            await self.wake.wait()


class Telemetry:
    """The hub: see the module docstring."""

    def __init__(self, log_size: int = 10000):
        self._lock = threading.Lock()
        self._log: deque[dict] = deque(maxlen=log_size)
        self._seq = 0
        self._subscribers: list[Subscriber] = []

    @property
    def seq(self) -> int:
        return self._seq

    @property
    def watching(self) -> bool:
        return bool(self._subscribers)

    def publish_event(self, kind: str, scan_id: str | None, **data: Any) -> int:
        """A state change (``kind="state"``) or a safety event (``kind="safety"``); returns its seq."""
        with self._lock:
            self._seq += 1
            event = {"type": "event", "seq": self._seq, "kind": kind, "scan_id": scan_id, "t_wall": time.time(), **data}
            self._log.append(event)
            for sub in self._subscribers:
                if len(sub.events) >= MAX_QUEUED_EVENTS:
                    sub.overflowed = True
                else:
                    sub.events.append(event)
                sub._notify()
            return self._seq

    def publish_frame(self, frame: dict) -> None:
        with self._lock:
            message = {"type": "frame", **frame}
            for sub in self._subscribers:
                if sub.frame is not None:
                    sub.frames_replaced += 1
                sub.frame = message
                sub._notify()

    def subscribe(self, since: int | None) -> Subscriber:
        """A new subscriber, first given every logged event after ``since`` (none if None)."""
        sub = Subscriber(asyncio.get_running_loop())
        with self._lock:
            if since is not None:
                sub.events.extend(e for e in self._log if e["seq"] > since)
            self._subscribers.append(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        with self._lock:
            if sub in self._subscribers:
                self._subscribers.remove(sub)

    def oldest_seq(self) -> int:
        with self._lock:
            return self._log[0]["seq"] if self._log else self._seq + 1


def jpeg_base64(image: np.ndarray, quality: int = 80) -> str:
    """An 8-bit grey or RGB image as base64 JPEG."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return base64.b64encode(data.tobytes()).decode()
