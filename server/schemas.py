"""The API's request and response models (pydantic, with examples for the OpenAPI document)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, create_model

from server.db import ScanRow, aware_utc
from ultradp.control.safety import SafetyLimits


class LiveState(Protocol):
    """What the answers read of a running scan's live state (``server.robot.LiveScan``, which
    the robot process fills; it imports the models here, so they do not import it)."""

    state: str
    progress: float
    events: list[dict[str, Any]]

    def metrics(self) -> dict[str, Any]: ...


SUBJECT_ID = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"  # as the subject document's id
POLICY_SPEC = r"^[A-Za-z0-9_.:=,+-]+$"  # name[:key=value,…]


class FaultPlan(BaseModel):
    """Faults to inject into one scan from sim time ``at_s`` (accepted only by a server started
    with fault injection enabled)."""

    model_config = {"extra": "forbid"}
    at_s: float = Field(1.0, ge=0.0, le=300.0, description="sim time when the faults begin (s)")
    sensor: Literal["wrench_nan", "wrench_frozen"] | None = Field(
        None, description="the F/T reading becomes NaN, or freezes at its last value (stale)"
    )
    policy: Literal["raise", "nan", "silent", "stall", "slow"] | None = Field(
        None,
        description="the policy raises, returns NaN actions, returns nothing, stalls once for 3 s, "
        "or answers 0.15 s later every time",
    )
    client: Literal["silent"] | None = Field(None, description="the client's heartbeats stop reaching the loop")
    process: Literal["crash", "kill"] | None = Field(
        None, description="the scan loop raises (a crash), or the server process is SIGKILLed"
    )


class ScanOptions(BaseModel):
    """How a scan runs (the body's ``options``)."""

    model_config = {"extra": "forbid"}
    seed: int = Field(0, ge=0, le=2**31 - 1, description="the trial's seed (placement, breathing, noise)")
    max_duration_s: float = Field(90.0, ge=1.0, le=300.0, description="a scan still running then ends did_not_stop")
    heartbeat_timeout_s: float | None = Field(
        None, gt=0.0, le=60.0, description="require POST /scans/{id}/heartbeat at least this often (wall s)"
    )
    faults: FaultPlan | None = Field(None, description="fault injection (servers started with it enabled only)")


class ScanCreate(BaseModel):
    """``POST /scans``: what to scan, with which policy, how."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"subject": "unseen-f1", "policy": "ultradp", "options": {"seed": 3}}]},
    )
    subject: str = Field(min_length=1, max_length=64, pattern=SUBJECT_ID, description="a subject id (GET /subjects)")
    policy: str | None = Field(
        None,
        min_length=1,
        max_length=200,
        pattern=POLICY_SPEC,
        description="a policy spec (GET /policies); the server's default if absent",
    )
    options: ScanOptions = ScanOptions()


class ScanSummary(BaseModel):
    """A scan in a listing."""

    id: str
    state: str = Field(description="queued, running, retracting, succeeded, aborted, failed or interrupted")
    end_reason: str | None = Field(
        description="completed, policy_stop, did_not_stop, abort_request, robot_stop, "
        "safety:<kind>, shutdown or crash; null until the scan ends, "
        "and for an interrupted scan"
    )
    subject_id: str
    policy: str
    progress: float = Field(description="progress along the CCA to the bifurcation, 0–1 (simulator truth)")
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None


class ScanDetail(ScanSummary):
    """One scan in full."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "0b9f3c7e-2d1a-4f4e-9a51-5a3c2f1d7e10",
                    "state": "running",
                    "end_reason": None,
                    "subject_id": "unseen-f1",
                    "policy": "ultradp",
                    "progress": 0.42,
                    "created_at": "2026-12-15T09:00:00Z",
                    "started_at": "2026-12-15T09:00:01Z",
                    "ended_at": None,
                    "options": {"seed": 3},
                    "metrics": {"sim_time_s": 8.4, "fz_n": 2.1},
                    "safety_events": [],
                    "software_version": "0.1.0",
                    "checkpoint_hash": "sha256:…",
                    "subject": {"id": "unseen-f1"},
                    "verdict": None,
                }
            ]
        }
    )
    options: dict[str, Any]
    metrics: dict[str, Any] = Field(
        description="live: sim time (s), F_z now and max (N), contact, pacing lag now, "
        "max and p99 (ms), skipped steps, abort latency (wall ms), delay (sim "
        "ms), Unix time of the step that commanded the retract"
    )
    safety_events: list[dict[str, Any]]
    software_version: str
    checkpoint_hash: str | None
    subject: dict[str, Any] = Field(description="the snapshot of the subject document scanned")
    verdict: dict[str, Any] | None = Field(description="the judge's verdict once the scan ended (docs/evaluation.md)")


class ScanList(BaseModel):
    items: list[ScanSummary]
    next_cursor: str | None = Field(description="pass as ?cursor= for the next page; null on the last")


class RobotStatus(BaseModel):
    stopped: bool = Field(description="latched by POST /robot/stop until POST /robot/reset")
    stopped_at: str | None
    stopped_by: str | None = Field(description="token id of who stopped it")
    current_scan: str | None
    queued: int
    loop_alive: bool
    lag_ms: float = Field(description="how far the running scan's sim time is behind the wall clock now (ms)")
    max_lag_ms: float = Field(description="the running scan's largest lag so far (ms)")
    lag_p99_ms: float = Field(
        description="the 99th percentile of the running scan's per-step lag (ms), updated twice a second"
    )
    skipped_steps: int = Field(
        description="1 ms control periods the running scan skipped: a lag past the "
        "safety envelope's max_lag_s holds the scan and is skipped, never run late"
    )
    paced: bool = Field(description="scans run paced to the wall clock (false: as fast as possible, in lockstep)")


class RobotAbort(RobotStatus):
    """``POST /robot/abort``: the robot's status after the abort, and what it ended."""

    aborted: str | None = Field(description="the scan that was running and now retracts; null if none ran")
    cancelled: list[str] = Field(description="the queued scans that were cancelled (now aborted)")


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"token": "udp_…"}]})
    token: str = Field(min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$", description="a bearer token")


class SessionInfo(BaseModel):
    role: str
    token_name: str
    expires_at: datetime = Field(description="when the token expires")
    idle_minutes: float = Field(description="a browser session ends on the server after this long without a request")


def _times(row: ScanRow) -> dict[str, Any]:
    return {
        name: aware_utc(getattr(row, name)) if getattr(row, name) else None
        for name in ("created_at", "started_at", "ended_at")
    }


def scan_summary(row: ScanRow, live: LiveState | None) -> ScanSummary:
    """The listing entry; a running scan's live state wins over its last database write."""
    return ScanSummary(
        id=row.id,
        state=live.state if live else row.state,
        end_reason=row.end_reason,
        subject_id=row.subject_id,
        policy=row.policy,
        progress=live.progress if live else row.progress,
        **_times(row),
    )


def scan_detail(row: ScanRow, live: LiveState | None) -> ScanDetail:
    summary = scan_summary(row, live)
    return ScanDetail(
        **summary.model_dump(),
        options=row.options,
        metrics=live.metrics() if live else row.metrics,
        safety_events=live.events if live else row.safety_events,
        software_version=row.software_version,
        checkpoint_hash=row.checkpoint_hash,
        subject=row.subject,
        verdict=(row.summary or {}).get("verdict"),
    )


class RatingSessionCreate(BaseModel):
    """``POST /ratings/sessions``: how many replays to rate."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"size": 10}]})
    size: int = Field(10, ge=1, le=50, description="replays drawn at random, balanced across policies")


class RatingScore(BaseModel):
    """``PUT /ratings/sessions/{id}/items/{item}``: the rater's score of one blinded replay."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"score": 7, "comment": "clear CCA"}]})
    score: int = Field(ge=0, le=10, description="image quality and scan conduct, 0 (worst) … 10 (best)")
    comment: str | None = Field(None, max_length=2000)


class ViewReplayCreate(BaseModel):
    """``POST /view/replays``: the recorded scan to replay in the 3D view."""

    model_config = ConfigDict(extra="forbid")
    scan_id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9-]+$")


class ViewReplayTime(BaseModel):
    """``PUT /view/replays/{id}/time``: the time to show (s from the scan's start)."""

    model_config = ConfigDict(extra="forbid")
    t: float = Field(ge=0.0, le=86400.0, allow_inf_nan=False)


# ``PUT /safety``'s body: any of the safety limits, each typed and described as the limit itself;
# its range and which way it may move are checked by ``SafetyLimits.tightened`` (docs/control.md).
SafetyChanges = create_model(
    "SafetyChanges",
    __config__=ConfigDict(extra="forbid", json_schema_extra={"examples": [{"abort_force_n": 12.0}]}),
    **{
        name: (info.annotation | None, Field(None, description=info.description))
        for name, info in SafetyLimits.model_fields.items()
    },
)
