"""The server's settings: flags of ``ultradp serve``, else environment variables, else defaults.

Defaults are the embedded ones: data under ``var/console`` (SQLite database, recordings, the
tokens file), bound to 127.0.0.1:8000, the bundled product policy (``ultradp-wide``), real-time pacing.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel, Field

from ultradp.policies.registry import PRODUCT_POLICY


class ServerSettings(BaseModel):
    data_dir: Path = Field(Path("var/console"), description="database (SQLite default), recordings, tokens file")
    database_url: str = Field("", description="SQLAlchemy URL; empty: SQLite in data_dir (DATABASE_URL)")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    default_policy: str = PRODUCT_POLICY
    queue_size: int = Field(4, ge=1, le=64, description="scans that may wait behind the running one")
    unpaced: bool = Field(False, description="run scans as fast as possible instead of in real time (tests)")
    fault_injection: bool = Field(False, description="accept options.faults (tests, the reliability campaign)")
    view: bool = Field(True, description="run the Viser 3D view (on 127.0.0.1, proxied at /api/v1/view/)")
    webhook_url: str = Field("", description="POSTed a scan.completed event when a scan ends (ULTRADP_WEBHOOK_URL)")
    session_idle_minutes: float = Field(
        15.0,
        gt=0,
        le=1440,
        description="a browser session ends on the server "
        "after this long without a request (ULTRADP_SESSION_IDLE_MINUTES)",
    )
    session_hours: float = Field(
        12.0,
        gt=0,
        le=720,
        description="a browser session ends this long after sign-in at the latest (ULTRADP_SESSION_HOURS)",
    )
    trusted_proxies: list[str] = Field(
        default_factory=list,
        description="reverse proxies (addresses or networks) whose X-Forwarded-For names the caller, for the "
        "sign-in limit; none by default: X-Forwarded-For is ignored (ULTRADP_TRUSTED_PROXIES)",
    )
    allowed_origins: list[str] = Field(
        default_factory=list,
        description="origins besides http(s)://127.0.0.1|localhost:<port> (a reverse proxy's; ULTRADP_ALLOWED_ORIGINS)",
    )

    def model_post_init(self, _context) -> None:
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'console.db').resolve()}"

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "recordings"

    @property
    def tokens_file(self) -> Path:
        return self.data_dir / "tokens.txt"

    @classmethod
    def from_env(cls, **overrides) -> ServerSettings:
        """Settings from ``ULTRADP_DATA``, ``DATABASE_URL``, ``ULTRADP_WEBHOOK_URL``,
        ``ULTRADP_SESSION_IDLE_MINUTES``, ``ULTRADP_SESSION_HOURS``, ``ULTRADP_ALLOWED_ORIGINS`` and
        ``ULTRADP_TRUSTED_PROXIES`` (comma-separated), then ``overrides`` (non-None flags)."""
        values: dict = {}
        if os.environ.get("ULTRADP_DATA"):
            values["data_dir"] = Path(os.environ["ULTRADP_DATA"])
        if os.environ.get("DATABASE_URL"):
            values["database_url"] = os.environ["DATABASE_URL"]
        if os.environ.get("ULTRADP_WEBHOOK_URL"):
            values["webhook_url"] = os.environ["ULTRADP_WEBHOOK_URL"]
        for name in ("session_idle_minutes", "session_hours"):
            if os.environ.get(f"ULTRADP_{name.upper()}"):
                values[name] = float(os.environ[f"ULTRADP_{name.upper()}"])
        for name in ("allowed_origins", "trusted_proxies"):
            if os.environ.get(f"ULTRADP_{name.upper()}"):
                values[name] = [o.strip() for o in os.environ[f"ULTRADP_{name.upper()}"].split(",") if o.strip()]
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)
