"""Webhooks for hospital systems: ``scan.completed`` is POSTed when a scan ends.

The event (JSON) carries the scan's id, state, end reason, subject, policy, verdict, end time
and the links to its results (detail, replay, cine, DICOM). Sending never holds up the scan
manager: events queue for a thread of their own, which tries each one three times (after 0, 1
and 4 s) and logs what it could not deliver. The same moment also reaches the telemetry stream
as the scan's terminal ``state`` event.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

import httpx

from server.db import ScanRow, utc_text

log = logging.getLogger("ultradp.server.webhooks")
PREFIX = "/api/v1"
BACKOFF_S = (0.0, 1.0, 4.0)


def completed_event(row: ScanRow) -> dict[str, Any]:
    """The ``scan.completed`` event of a scan that has ended."""
    base = f"{PREFIX}/scans/{row.id}"
    summary = row.summary or {}
    return {
        "event": "scan.completed",
        "scan_id": row.id,
        "state": row.state,
        "end_reason": row.end_reason,
        "subject_id": row.subject_id,
        "policy": row.policy,
        "verdict": summary.get("verdict"),
        "ended_at": utc_text(row.ended_at),
        "links": {"scan": base, **{name: f"{base}/{name}" for name in ("replay", "video", "dicom")}},
    }


class Webhook:
    """POSTs events to ``url`` from a thread of its own (see the module docstring)."""

    def __init__(self, url: str, timeout_s: float = 5.0):
        self.url, self.timeout_s = url, timeout_s
        self._events: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=1000)
        threading.Thread(target=self._send_all, name="webhook", daemon=True).start()

    def send(self, event: dict[str, Any]) -> None:
        try:
            self._events.put_nowait(event)
        except queue.Full:
            log.error("webhook %s: 1000 events undelivered; %s dropped", self.url, event.get("event"))

    def _send_all(self) -> None:
        with httpx.Client(timeout=self.timeout_s) as client:
            while True:
                event = self._events.get()
                for attempt, wait_s in enumerate(BACKOFF_S, 1):
                    time.sleep(wait_s)
                    try:
                        client.post(self.url, json=event).raise_for_status()
                        break
                    except httpx.HTTPError as error:
                        log.warning(
                            "webhook %s: %s for scan %s, attempt %d: %s",
                            self.url,
                            event["event"],
                            event.get("scan_id"),
                            attempt,
                            error,
                        )
