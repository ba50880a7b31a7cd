"""Health checks: the process answers (/healthz), and it is ready to scan (/readyz)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

router = APIRouter()


@router.get("/healthz", tags=["health"], openapi_extra={"x-roles": ["public"]})
def healthz() -> dict[str, str]:
    """The process answers."""
    return {"status": "ok"}


@router.get("/readyz", tags=["health"], openapi_extra={"x-roles": ["public"]})
def readyz(request: Request) -> JSONResponse:
    """The database answers, the recordings folder is writable, the scan loop runs and the robot
    process waits for scans with the default policy loaded and warmed (the first scan starts at
    once)."""
    state = request.app.state
    robot = state.manager.robot_process
    checks = {
        "database": True,
        "recordings": True,
        "scan_loop": state.manager.alive,
        "robot": robot.ready,
        "default_policy": robot.ready and robot.warm_error is None,
    }
    try:
        state.db.ping()
    except Exception:
        checks["database"] = False
    probe = state.settings.recordings_dir / ".ready"
    try:
        probe.write_text("ok")
        probe.unlink()
    except OSError:
        checks["recordings"] = False
    ready = all(checks.values())
    body = {"status": "ready" if ready else "unavailable", "checks": checks}
    return JSONResponse(body, status_code=200 if ready else 503, headers=None if ready else {"Retry-After": "5"})
