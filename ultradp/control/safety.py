"""The safety envelope of docs/control.md, checked inside the 1 kHz loop.

The monitor sees only what the robot sees: the F/T reading, the joint state, the probe pose
and velocity from the robot's kinematics, the robot–subject contact detector, and the
policy's outputs. Every trip becomes a :class:`SafetyEvent` (time, kind, values, response)
and one of three responses: ``clamp`` (the command is limited and carries on), ``hold``
(keep the current pose; force control only if the wrench is valid) or ``retract`` (move
along −z until ≥ 20 mm clear of the skin, then hold at rest; the scan ends). Refused
commands (a chunk with NaN or a target outside the workspace) are ``refuse`` events and the
loop holds. A fault never becomes a command.

Limits are configuration (:class:`SafetyLimits`) and may only be tightened at run time
(:meth:`SafetyLimits.tightened`), down to a bound below which no scan could run (docs/control.md,
"How far a limit may tighten").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

import numba
import numpy as np
from pydantic import Field, WithJsonSchema, model_validator

from ultradp.documents import DocumentError, StrictModel, bounded


def ceiling(lo: float, hi: float, unit: str, description: str) -> Any:
    """A limit that tightens downwards (a maximum force, speed or delay)."""
    return bounded(lo, hi, unit, description, safer="lower")


def floor(lo: float, hi: float, unit: str, description: str) -> Any:
    """A limit that tightens upwards (a minimum clearance or retract speed)."""
    return bounded(lo, hi, unit, description, safer="higher")


# A world-frame point (x, y, z; m). Its schema is a 3-number array rather than pydantic's
# prefixItems, which some OpenAPI tools cannot read (docs/api.md).
WorldPoint = Annotated[
    tuple[float, float, float],
    WithJsonSchema({"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}),
]
INWARDS_FROM_BELOW = Field(json_schema_extra={"safer": "higher"})  # the workspace box's corners: it only shrinks
INWARDS_FROM_ABOVE = Field(json_schema_extra={"safer": "lower"})


# The probe's scan region (world frame, m): where the demonstrations' probe poses lie (x 0.553-0.646,
# y -0.010-0.113, z 0.398-0.483), widened by how much farther the table lets a neck lie than their
# placements did (x ±0.04, y ±0.07) and by the thickest neck's higher skin (z +0.016), rounded out.
# A workspace box must hold it, or no scan could run.
SCAN_REGION_MIN_M = (0.50, -0.08, 0.37)
SCAN_REGION_MAX_M = (0.70, 0.20, 0.55)
ABORT_MARGIN_N = 2.0  # the abort force above the highest force a scan may request: breathing's swing


class SafetyLimits(StrictModel):
    """The envelope (defaults from docs/control.md). Every field declares which way is safer
    (``safer`` in its schema: :func:`ceiling`, :func:`floor`, the workspace box inwards), the
    only way :meth:`tightened` lets it move."""

    # Each range's low end is the tightest a limit may go and still scan (docs/control.md).
    max_desired_force_n: Annotated[float, ceiling(2.5, 8.0, "N", "F_d clamp")] = 8.0
    abort_force_n: Annotated[float, ceiling(8.0, 15.0, "N", "measured F_z that aborts and retracts")] = 15.0
    approach_speed_m_s: Annotated[float, ceiling(0.002, 0.010, "m/s", "descent speed until contact")] = 0.010
    max_speed_m_s: Annotated[float, ceiling(0.02, 0.05, "m/s", "probe speed")] = 0.05
    max_angular_speed_rad_s: Annotated[float, ceiling(0.1, 0.5, "rad/s", "probe angular speed")] = 0.5
    speed_tolerance: Annotated[float, ceiling(1.0, 3.0, "", "measured speed over limit × this holds")] = 1.5
    workspace_min_m: Annotated[WorldPoint, INWARDS_FROM_BELOW] = (0.45, -0.15, 0.33)
    workspace_max_m: Annotated[WorldPoint, INWARDS_FROM_ABOVE] = (0.85, 0.35, 0.70)
    watchdog_retract_s: Annotated[float, ceiling(0.1, 1.0, "s", "hold this long on a dry stream, then retract")] = 1.0
    fault_retract_s: Annotated[float, ceiling(0.1, 1.0, "s", "hold this long on a faulty sensor, then retract")] = 1.0
    max_lag_s: Annotated[float, ceiling(0.01, 0.1, "s", "a paced scan this far behind the wall clock holds")] = 0.1
    max_image_age_s: Annotated[float, ceiling(0.2, 1.0, "s", "an image frame older than this holds")] = 0.3
    retract_clearance_m: Annotated[float, floor(0.02, 0.10, "m", "clearance reached by a retract")] = 0.020
    retract_speed_m_s: Annotated[float, floor(0.005, 0.05, "m/s", "speed of a retract")] = 0.02
    sensor_force_range_n: Annotated[float, ceiling(10, 500, "N", "a reading beyond this is a fault")] = 80.0
    sensor_torque_range_nm: Annotated[float, ceiling(0.5, 20, "N·m", "a reading beyond this is a fault")] = 4.0

    @model_validator(mode="after")
    def _coherent(self) -> SafetyLimits:
        """Limits that would stop every scan together: a box without the scan region, an abort
        force the requested force and breathing reach, a sensor range below the abort force (a
        high force would read as a fault, a hold, not a retract), a retract faster than the
        speed limit (it would hold itself)."""
        for axis in range(3):
            lo, hi = self.workspace_min_m[axis], self.workspace_max_m[axis]
            if lo > SCAN_REGION_MIN_M[axis]:
                raise ValueError(
                    f"workspace_min_m[{axis}] = {lo} cuts into the scan region, which starts at "
                    f"{SCAN_REGION_MIN_M[axis]} m; need ≤ {SCAN_REGION_MIN_M[axis]}"
                )
            if hi < SCAN_REGION_MAX_M[axis]:
                raise ValueError(
                    f"workspace_max_m[{axis}] = {hi} cuts into the scan region, which ends at "
                    f"{SCAN_REGION_MAX_M[axis]} m; need ≥ {SCAN_REGION_MAX_M[axis]}"
                )
        if self.abort_force_n < self.max_desired_force_n + ABORT_MARGIN_N:
            raise ValueError(
                f"abort_force_n = {self.abort_force_n} must be ≥ max_desired_force_n + {ABORT_MARGIN_N} "
                f"= {self.max_desired_force_n + ABORT_MARGIN_N} N, or breathing aborts scans"
            )
        if self.sensor_force_range_n <= self.abort_force_n:
            raise ValueError(
                f"sensor_force_range_n = {self.sensor_force_range_n} must exceed abort_force_n = "
                f"{self.abort_force_n} N, or the abort force reads as a sensor fault"
            )
        if self.retract_speed_m_s > self.max_speed_m_s:
            raise ValueError(
                f"retract_speed_m_s = {self.retract_speed_m_s} must not exceed max_speed_m_s = "
                f"{self.max_speed_m_s}, or a retract trips the speed hold"
            )
        return self

    def tightened(self, changes: dict[str, Any]) -> SafetyLimits:
        """These limits with ``changes`` applied, refused (``DocumentError``) if any loosens."""
        new = type(self).from_dict({**self.model_dump(), **changes}, source="safety limits")
        looser = []
        for name in changes:
            old, value = getattr(self, name), getattr(new, name)
            safer = safer_direction(name)
            pairs = zip(value, old, strict=True) if isinstance(old, tuple) else [(value, old)]
            loosened = any(v > o if safer == "lower" else v < o for v, o in pairs)
            if loosened:
                looser.append((name, f"{name} = {value!r} would loosen the current limit {old!r}; limits only tighten"))
        if looser:
            raise DocumentError("safety limits", looser)
        return new


def safer_direction(name: str) -> str:
    """``"lower"`` or ``"higher"``: which way the safety limit ``name`` tightens."""
    extra = SafetyLimits.model_fields[name].json_schema_extra or {}
    if extra.get("safer") not in ("lower", "higher"):
        raise ValueError(f"safety limit {name!r} does not declare which way is safer")
    return extra["safer"]


# The conditions check_step tracks (SafetyMonitor._active keys), each reported once per onset.
STEP_CONDITIONS = frozenset({"joints", "robot_contact", "workspace", "wrench", "force_limit", "speed"})


@dataclass(frozen=True)
class SafetyEvent:
    """One trip of the envelope."""

    t: float  # simulated time (s)
    kind: str  # force_limit, force_clamp, sensor_fault, robot_contact, speed, workspace, watchdog, policy_output,
    # stale_image, image_fault, recording, lag, abort
    response: str  # clamp, hold, retract, refuse
    values: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": self.kind, "response": self.response, "values": self.values}


class SafetyMonitor:
    """Checks each 1 kHz step and each submitted chunk; collects events."""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self.events: list[SafetyEvent] = []
        self.reading_limits = np.array(  # what _check_readings takes
            [
                limits.sensor_force_range_n,
                limits.sensor_torque_range_nm,
                limits.abort_force_n,
                limits.max_speed_m_s * limits.speed_tolerance,
                limits.max_angular_speed_rad_s * limits.speed_tolerance,
            ]
        )
        self._active: set[str] = set()  # conditions already reported and still present

    def _report(self, t: float, kind: str, response: str, **values: Any) -> SafetyEvent:
        event = SafetyEvent(t, kind, response, {k: _plain(v) for k, v in values.items()})
        self.events.append(event)
        return event

    def _edge(self, t: float, kind: str, present: bool, response: str, key: str | None = None, **values: Any) -> bool:
        """Report ``kind`` once when the condition ``key`` (default: the kind) appears;
        returns whether it is present."""
        key = key or kind
        if present and key not in self._active:
            self._active.add(key)
            self._report(t, kind, response, **values)
        elif not present:
            self._active.discard(key)
        return present

    def check_step(
        self,
        t: float,
        wrench: np.ndarray,
        joints_ok: bool,
        position: np.ndarray,
        velocity: np.ndarray,
        robot_contacts: list,
        wrench_stale: bool = False,
    ) -> str | None:
        """The response this step's readings demand: ``"retract"``, ``"hold"`` or None.

        ``wrench`` is the F/T reading (probe frame), ``joints_ok`` whether the joint state is
        finite, ``position`` and ``velocity`` the probe face's (world, from the kinematics),
        ``robot_contacts`` the links touching the subject, ``wrench_stale`` whether the F/T
        reading has stopped changing (a stuck sensor: a fault like a NaN)."""
        lim = self.limits
        if self._edge(t, "sensor_fault", not joints_ok, "hold", key="joints", sensor="joint_state"):
            return "hold"
        touching = [c for c in robot_contacts if c.touches_subject] if robot_contacts else []
        if self._edge(
            t,
            "robot_contact",
            bool(touching),
            "retract",
            links=sorted({c.link for c in touching}),
            parts=sorted({c.other for c in touching}),
        ):
            return "retract"
        if self._edge(t, "workspace", not self.in_workspace(position), "retract", position_m=position):
            return "retract"
        code = 1 if wrench_stale else _check_readings(wrench, velocity, self.reading_limits)
        if code == 1:
            self._edge(
                t, "sensor_fault", True, "hold", key="wrench", sensor="wrench", wrench=wrench, stale=wrench_stale
            )
            return "hold"
        self._active.discard("wrench")
        if self._edge(t, "force_limit", code == 2, "retract", fz_n=wrench[2], limit_n=lim.abort_force_n):
            return "retract"
        if code == 3:
            self._edge(
                t,
                "speed",
                True,
                "hold",
                speed_m_s=np.linalg.norm(velocity[:3]),
                angular_speed_rad_s=np.linalg.norm(velocity[3:]),
            )
            return "hold"
        self._active.discard("speed")
        return None

    def check_images(self, t: float, ages_s: dict[str, float], refused: list[str]) -> str | None:
        """The hold this observation's images demand, or None: ``image_fault`` if a frame was
        refused (not finite), ``stale_image`` if a source's latest frame (``us``, ``rgbd``) is
        older than ``max_image_age_s``; each reported once per onset."""
        stale = sorted(name for name, age in ages_s.items() if age > self.limits.max_image_age_s + 1e-9)
        ages = {name: round(ages_s[name], 3) for name in stale}
        faulty = self._edge(t, "image_fault", bool(refused), "hold", sources=sorted(refused), reason="not finite")
        old = self._edge(
            t, "stale_image", bool(stale), "hold", sources=stale, age_s=ages, max_age_s=self.limits.max_image_age_s
        )
        return "image_fault" if faulty else "stale_image" if old else None

    def step_conditions_clear(self) -> bool:
        """Whether none of the conditions :meth:`check_step` reports on is present now."""
        return not self._active & STEP_CONDITIONS

    def active_fault(self) -> str | None:
        """The most serious faulty-reading condition present now, each a hold that lasts while it
        does: ``sensor_fault`` (wrench or joints), ``speed``, ``image_fault``, ``stale_image``; None."""
        active = self._active
        if "wrench" in active or "joints" in active:
            return "sensor_fault"
        return next((kind for kind in ("speed", "image_fault", "stale_image") if kind in active), None)

    def in_workspace(self, position: np.ndarray) -> bool:
        lo, hi = self.limits.workspace_min_m, self.limits.workspace_max_m
        x, y, z = float(position[0]), float(position[1]), float(position[2])
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]

    def check_chunk(self, t: float, actions: np.ndarray, targets: list[np.ndarray]) -> bool:
        """Whether a policy's chunk may run: finite, the right shape, targets in the workspace."""
        if not isinstance(actions, np.ndarray) or actions.ndim != 2 or actions.shape[1] != 15 or len(actions) < 1:
            self._report(t, "policy_output", "refuse", reason="shape", shape=getattr(actions, "shape", None))
            return False
        if not np.all(np.isfinite(actions)):
            self._report(t, "policy_output", "refuse", reason="not finite")
            return False
        outside = [k for k, T in enumerate(targets) if not self.in_workspace(T[:3, 3])]
        if outside:
            self._report(t, "workspace", "refuse", action_index=outside[0], target_m=targets[outside[0]][:3, 3])
            return False
        return True

    def clamp_force(self, t: float, force_n: float) -> float:
        """The requested contact force within [0, max_desired_force_n]."""
        clamped = min(max(force_n, 0.0), self.limits.max_desired_force_n)
        self._edge(t, "force_clamp", clamped != force_n, "clamp", requested_n=force_n, clamped_n=clamped)
        return clamped

    def report(self, t: float, kind: str, response: str, **values: Any) -> SafetyEvent:
        """Record an event detected outside the monitor (the watchdog, an abort)."""
        return self._report(t, kind, response, **values)


@numba.njit(cache=True)
def _check_readings(wrench, velocity, limits):  # pragma: no cover - compiled
    """0 if fine; 1 wrench not finite or beyond the sensor's range; 2 F_z at or over the
    abort force; 3 probe faster than allowed. ``limits``: force and torque range, abort force,
    speed and angular speed limits."""
    for i in range(6):
        if not np.isfinite(wrench[i]) or abs(wrench[i]) > (limits[0] if i < 3 else limits[1]):
            return 1
    if wrench[2] >= limits[2]:
        return 2
    speed = np.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
    turn = np.sqrt(velocity[3] ** 2 + velocity[4] ** 2 + velocity[5] ** 2)
    if speed > limits[3] or turn > limits[4]:
        return 3
    return 0


def _plain(value: Any) -> Any:
    """JSON-friendly values for events."""
    if isinstance(value, np.ndarray):
        return [float(v) for v in value]
    if isinstance(value, np.floating | np.integer):
        return value.item()
    return value
