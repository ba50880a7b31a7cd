"""Logging for the console: one format, and no token in any line.

:class:`RedactTokens` rewrites every record's message: bearer tokens (``udp_…``), session
cookies and ``Authorization`` values become ``[redacted]``; query strings are dropped from the
access log, since a client may put a secret in one even though the server never reads it there.
"""

from __future__ import annotations

import logging
import re

SECRET = re.compile(r"(udp_[A-Za-z0-9_\-]+|(?i:bearer)\s+[A-Za-z0-9._~+/=-]{16,}|ultradp_session=[^;\s]+)")
QUERY = re.compile(r"(\"[A-Z]+ [^\s?\"]+)\?[^\s\"]*")


class RedactTokens(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        clean = SECRET.sub("[redacted]", QUERY.sub(r"\1", message))
        if clean != message:
            record.msg, record.args = clean, ()
        return True


def configure_logging(level: int = logging.INFO) -> None:
    """Root handler on stderr with the redacting filter (uvicorn's loggers propagate to it)."""
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.addFilter(RedactTokens())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True
    logging.getLogger("alembic").setLevel(logging.WARNING)
    # Viser's port stays out of the log: its server's "listening on", the proxy's own requests to it.
    for name in ("websockets.server", "httpx"):
        logging.getLogger(name).setLevel(logging.WARNING)
