"""The robot: its status, abort whatever it does, the latched stop and its reset."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from server.dependencies import ALL, PREFIX, WATCHERS, access, caller_of
from server.schemas import RobotAbort, RobotStatus

router = APIRouter()


@router.get(PREFIX + "/robot", tags=["robot"], response_model=RobotStatus, **access(*WATCHERS, "admin"))
def robot(request: Request) -> RobotStatus:
    """The robot: latched stop, the scan it runs, the queue."""
    return RobotStatus(**request.app.state.manager.robot())


@router.post(PREFIX + "/robot/abort", tags=["robot"], status_code=202, response_model=RobotAbort, **access(*ALL))
def abort_robot(request: Request) -> JSONResponse:
    """Abort whatever the robot does: the running scan retracts (``abort_request``), every queued
    scan is cancelled; no latch. The console's Abort button and Esc call this."""
    caller = caller_of(request)
    status = request.app.state.manager.abort_all()
    request.app.state.db.audit(
        "robot_abort", caller.token_id, caller.role, status["aborted"], cancelled=status["cancelled"]
    )
    return JSONResponse(RobotAbort(**status).model_dump(mode="json"), status_code=202)


@router.post(PREFIX + "/robot/stop", tags=["robot"], status_code=202, response_model=RobotStatus, **access(*ALL))
def stop(request: Request) -> JSONResponse:
    """Latch the robot stopped: the queue is cancelled, a running scan retracts; new scans get 409 until reset."""
    caller = caller_of(request)
    status = request.app.state.manager.stop_robot(caller.token_id)
    request.app.state.db.audit("robot_stop", caller.token_id, caller.role)
    return JSONResponse(RobotStatus(**status).model_dump(mode="json"), status_code=202)


@router.post(
    PREFIX + "/robot/reset",
    tags=["robot"],
    response_model=RobotStatus,
    **access("clinician", "admin"),
    responses={409: {"description": "a scan is still retracting"}},
)
def reset(request: Request) -> RobotStatus:
    """Release a latched stop once nothing moves."""
    caller = caller_of(request)
    status = request.app.state.manager.reset_robot()
    request.app.state.db.audit("robot_reset", caller.token_id, caller.role)
    return RobotStatus(**status)
