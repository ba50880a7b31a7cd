"""The scan environment: scene, controller, safety monitor and action execution in one loop.

``ScanEnv(subject, config)``; ``reset(seed)`` builds the trial's scene, puts the probe at its
home pose (``start_gap_m`` above the skin of the start point: on the subject as it lies, with an
operator's bounded positioning error, or blind, on its nominal placement; :class:`StartPlacement`)
and returns the first :class:`Observation`.
``submit(actions)`` hands it a policy's chunk (chained from the pose measured now);
``step()`` runs 100 physics and control steps (Δt = 0.1 s) and returns the next observation.
``finish(reason)`` ends the scan with a retract, and so does every safety trip that demands
one; ``done`` is set once the probe is clear and at rest.

Every millisecond (``_tick``): the reference advances, the safety monitor checks the readings,
the controller computes torques and the scene steps. In the data-collection mode the
controller only regulates F_z and the reference drives a sonographer's hand instead; a
retract then switches to the autonomous gains, because a safety retract is the robot's job.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import Annotated, Any, Literal

import numba
import numpy as np

from ultradp.control.actions import (
    FZ_INDEX,
    OBSERVATION_DT_S,
    REF_FORCE,
    REF_POSE,
    Keyframe,
    ReferenceGenerator,
    chain_targets,
    reference_step,
)
from ultradp.control.controller import (
    CTL_MODE,
    CTL_POSE,
    CTL_SETPOINT,
    CTL_VELOCITY,
    ControllerGains,
    ControlMode,
    HybridForceImpedanceController,
    control_update,
)
from ultradp.control.robot_model import RobotModel
from ultradp.control.safety import SafetyEvent, SafetyLimits, SafetyMonitor, _check_readings
from ultradp.documents import DocumentError, StrictModel, bounded
from ultradp.geometry import pose9_from_transform, rot_z
from ultradp.robot_description import TOOL, scanning_robot_urdf
from ultradp.sim import native
from ultradp.sim.body import NeckSurface
from ultradp.sim.hand import HandConfig, hand_wrench
from ultradp.sim.kinematics import K_OUT as KIN_OUT
from ultradp.sim.kinematics import OUT_BIAS, OUT_JACOBIAN, OUT_POSE, OUT_SIZE, ControllerKinematics, face_kinematics
from ultradp.sim.scene import (
    DOF_ADR,
    Q_ADR,
    S_BUFFER,
    S_FUNCTIONS,
    S_IDS,
    S_QPOS,
    S_QVEL,
    S_RESULTS,
    TAU,
    TIMESTEP_S,
    WRENCH,
    Scene,
    SceneConfig,
    breathe_from_table,
    hand_from_table,
    step_from_table,
    subject_contacts_from_table,
    subject_pose_in_world,
)
from ultradp.sim.subject import Subject

STEPS_PER_OBSERVATION = int(round(OBSERVATION_DT_S / TIMESTEP_S))


class ConfigError(DocumentError):
    """A configuration document failed validation."""


class StartPlacement(StrictModel):
    """Where the probe waits before a scan (docs/control.md, "The start").

    ``placed`` (the default, every policy alike): as an operator places it, above the start
    point of the subject as it lies on the table, off by a positioning error drawn uniformly
    per trial within ± ``along_error_m`` along the neck, ± ``across_error_m`` across it (the
    probe's +y) and ± ``yaw_error_rad`` about the probe axis. ``blind``: above the start point of
    the subject's *nominal* placement, so the trial's placement (±30 mm along the table by
    default) is unknown to the start: the harder protocol."""

    mode: Literal["placed", "blind"] = "placed"
    along_error_m: Annotated[float, bounded(0.0, 0.02, "m", "positioning error along the neck (uniform ±)")] = 0.005
    across_error_m: Annotated[float, bounded(0.0, 0.02, "m", "positioning error across the neck (uniform ±)")] = 0.003
    yaw_error_rad: Annotated[float, bounded(0.0, 0.35, "rad", "positioning error about the probe axis (uniform ±)")] = (
        0.087
    )

    def error(self, seed: int | None) -> tuple[float, float, float]:
        """The trial's positioning error (along m, across m, yaw rad); none for ``seed=None``."""
        if seed is None:
            return 0.0, 0.0, 0.0
        u = np.random.default_rng(np.random.SeedSequence([0x57A7, seed])).uniform(-1.0, 1.0, size=3)
        return float(u[0] * self.along_error_m), float(u[1] * self.across_error_m), float(u[2] * self.yaw_error_rad)


class EnvConfig(StrictModel):
    """Everything about a scan that is not the subject or the policy."""

    document_error = ConfigError
    document_kind = "configuration"

    mode: Literal["autonomous", "data_collection"] = "autonomous"
    scene: SceneConfig = SceneConfig()
    controller: ControllerGains = ControllerGains()
    safety: SafetyLimits = SafetyLimits()
    hand: HandConfig = HandConfig()
    n_exec: Annotated[int, bounded(1, 16, "actions", "actions executed per chunk")] = 4
    horizon: Annotated[int, bounded(1, 64, "actions", "actions per chunk (H)")] = 16
    max_duration_s: Annotated[float, bounded(1.0, 300.0, "s", "a scan still running then ends as did_not_stop")] = 90.0
    start: StartPlacement = StartPlacement()
    # A blind start lies above the nominal clavicle by as much as the placement's default spread
    # along the table (jitter_y_m, uniform ±30 mm): a placement toward the head leaves it close above
    # the chest (13 mm for unseen-f1, seed 2), where the descending probe's housing can touch it.
    start_height_m: Annotated[float, bounded(0.0, 0.06, "m", "start point above the clavicle")] = 0.03
    start_gap_m: Annotated[float, bounded(0.005, 0.08, "m", "home pose above the skin at the start point")] = 0.03
    reference_lowpass_s: Annotated[float, bounded(0.005, 0.5, "s", "time constant of the reference filter")] = 0.05
    trace_decimation: Annotated[int, bounded(1, 100, "steps", "controller trace every N ms")] = 10
    render_camera: bool = True
    render_ultrasound: bool = True  # off only to time the control loop alone (no images, no image truth)
    # Off: every 1 kHz step through ScanEnv.tick, the reference implementation the compiled steps
    # equal bit for bit (docs/control.md, "Compiled steps"); for tests and debugging.
    compiled_steps: bool = True
    controller_probe_mass_scale: Annotated[
        float, bounded(0.5, 1.5, "", "probe mass in the controller's model / true mass (model error)")
    ] = 1.0


@dataclass(frozen=True)
class Observation:
    """What a policy sees at time ``t`` (docs/control.md): nothing else."""

    t: float  # s
    us: np.ndarray  # B-mode image, rows (depth) × columns (array, column 0 at −y), uint8
    rgbd: np.ndarray  # wrist camera, H × W × 4 float32 (RGB in [0, 1], depth m; 0 outside the mask)
    pose: np.ndarray  # 9-D probe pose (world)
    wrench: np.ndarray  # contact wrench, probe frame, at the face (N, N·m)


class Oracle:
    """Ground truth for demonstrators only (the scripted sonographer): the truth of the last
    observation (``ultradp.sim.truth.FrameTruth``) and the probe's clearances then, both taken
    on the loop's thread when it observed. A paced scan asks its policy from a thread of its own
    while the loop steps the physics (``ultradp.scan``): nothing here touches the live MjData.
    Policies that learn never receive one."""

    PARTS = ("torso", "head")  # the body parts whose clearance it reports

    def __init__(self, env: ScanEnv):
        self._env = env

    @property
    def truth(self):
        return self._env.truth

    def clearance_m(self, part: str) -> float:
        """How far (m, at most 0.05) the probe's housing was from the subject's torso or head at
        the last observation: what a sonographer sees of the probe against the chest and the
        jaw (docs/expert.md)."""
        return self._env.clearances[part]


class EnvState(IntEnum):
    RUNNING = 0  # following the policy's chunks
    HOLDING = 1  # a dry action stream or a faulty reading: holding the pose
    RETRACTING = 2
    RESTING = 3  # retracted; the scan is over


# The deepest the probe can press into the skin: the hard force limit on the softest tissue the subject
# document admits (15 N at 500 N/m = 30 mm). A retract is clear of the skin after this plus its clearance.
MAX_INDENTATION_M = 0.03
# A noisy F/T reading (σ = ForceTorqueConfig.force_noise_n per 1 kHz sample) never repeats bit for
# bit; this many identical readings in a row mean the sensor or its driver is stuck.
STALE_WRENCH_READINGS = 10
RESUMABLE_HOLDS = ("watchdog", "policy_output", "lag")  # holds that the next accepted chunk ends
SENSOR_HOLDS = ("sensor_fault", "speed")  # holds that last while the 1 kHz readings are faulty
IMAGE_HOLDS = ("image_fault", "stale_image")  # holds that last until fresh, valid images arrive
# When faults overlap, the hold carries the most serious kind: it decides how the robot holds
# (no force feedback for a sensor fault), what ends the hold and the retract's end reason.
HOLD_PRIORITY = (*SENSOR_HOLDS, *IMAGE_HOLDS)
IMAGE_SOURCES = ("us", "rgbd")
JOINT_SENSORS = ("wrench", "q", "dq")  # the 1 kHz readings a fault can be injected into

# ScanEnv.tick_state: F/T readings repeated in a row, when the last submitted action is due (s),
# the true F_z's peak (N), the workspace excursion (m), the last F/T reading, the workspace box
# (min, max; m), whether the sensor is noisy (1), whether a hand guides the probe (1: the
# data-collection mode), whether an abort was requested (1) — what the compiled steps read and keep.
TK_REPEATS, TK_DUE, TK_PEAK, TK_EXCURSION, TK_LAST_WRENCH, TK_BOX, TK_NOISY, TK_COLLECTING = 0, 1, 2, 3, 4, 10, 16, 17
TK_ABORT, TK_SIZE = 18, 19
# The environment's rows of a compiled run's address table; the controller's kinematics'
# (ultradp.sim.kinematics) and then the scene's follow (Scene.run_arrays).
K_TICK, K_LIMITS, K_REF_STATE, K_REF_KEYS, K_CTL_STATE, K_CTL_PARAMS, K_HAND, K_RUN, K_TRACES, K_LAST_Q = range(10)
K_KINEMATICS = 10
K_SCENE = K_KINEMATICS + KIN_OUT + 1  # after the kinematics' rows, its output the last
NOMINAL, NOMINAL_TOUCHING = 0, 1  # a compiled step's outcomes; any other: left to ScanEnv.tick
# A compiled run's counters: steps taken so far in the scan, trace rows written, whether the
# probe touched the skin after the last step (1), the trace decimation (steps).
RUN_TICKS, RUN_TRACED, RUN_TOUCHING, RUN_DECIMATION, RUN_SIZE = range(5)
# A compiled run's trace row: time (s), the reference pose (4×4) and force (N), the F/T reading,
# the torques, the joint reading, the measured pose (4×4), the controller's mode and F_d, true F_z.
TR_T, TR_TARGET, TR_FORCE, TR_WRENCH, TR_TAU, TR_Q, TR_POSE, TR_MODE, TR_SETPOINT, TR_TRUE_FZ, TR_SIZE = (
    0,
    1,
    17,
    18,
    24,
    31,
    38,
    54,
    55,
    56,
    57,
)

TRACE_FIELDS = {  # name → shape of one sample
    "t": (),
    "pose_desired": (9,),
    "pose_measured": (9,),
    "force_desired_n": (),
    "wrench_measured": (6,),
    "true_fz_n": (),
    "mode": (),
    "state": (),
    "tau": (7,),
    "q": (7,),  # measured joint angles (rad)
}


class ScanEnv:
    """One scan at a time of one subject; see the module docstring."""

    def __init__(self, subject: Subject, config: EnvConfig = EnvConfig()):
        self.subject = subject
        self.config = config
        tool = replace(TOOL, probe_mass_kg=TOOL.probe_mass_kg * config.controller_probe_mass_scale)
        self.robot = RobotModel(scanning_robot_urdf(tool))
        self.kinematics = ControllerKinematics(scanning_robot_urdf(tool))  # the compiled runs' (docs/control.md)
        self.scene: Scene | None = None
        self.before_tick: Callable[[float], None] | None = None  # called at the start of every step (sim s)
        self.clearances: dict[str, float] = {}  # the probe's, at the last observation once an oracle is out
        self._oracle_out = False

    # ------------------------------------------------------------------ lifecycle
    def home_pose(self) -> np.ndarray:
        """The probe's home pose (4×4, world): ``start_gap_m`` above the start point of the
        subject as it lies, with the trial's positioning error, or of its nominal placement
        (:class:`StartPlacement`)."""
        scene, cfg = self.scene, self.config
        if cfg.start.mode == "blind":
            nominal = NeckSurface(scene.body, subject_pose_in_world(self.subject.placement.sample(None), scene.body))
            return nominal.probe_pose(cfg.start_height_m, scene.scan_line_angle_rad, -cfg.start_gap_m)
        along, across, yaw = cfg.start.error(self.seed)
        pose = scene.neck.probe_pose(cfg.start_height_m + along, scene.scan_line_angle_rad, -cfg.start_gap_m)
        pose[:3, 3] += pose[:3, 1] * across
        pose[:3, :3] = pose[:3, :3] @ rot_z(yaw)
        return pose

    def reset(self, seed: int | None) -> Observation:
        """A new trial: the scene of ``seed``, the probe at its home pose, time 0."""
        if self.scene is not None:
            self.scene.close()
        cfg = self.config
        self.seed = seed
        self.scene = scene = Scene(self.subject, seed=seed, config=cfg.scene)
        q_home = self.robot.inverse_kinematics(self.home_pose()).q
        scene.reset(q_home)
        self.controller = HybridForceImpedanceController(self.robot, self._gains(cfg.mode))
        self.controller.reset(self.robot.gravity(q_home))
        self.controller.pose = self.robot.frame_pose(q_home)
        self.monitor = SafetyMonitor(cfg.safety)
        lim = cfg.safety
        self.reference = ReferenceGenerator(
            self.controller.pose, cfg.reference_lowpass_s, lim.max_speed_m_s, lim.max_angular_speed_rad_s
        )
        self.state = EnvState.RUNNING
        self.end_reason: str | None = None
        self.stop_time: float | None = None  # when the scan's retract began
        self._hold_since: float | None = None
        self._hold_kind: str | None = None
        self._retract: dict | None = None
        self._abort_requested: str | None = None  # the end reason of a requested abort
        self._ticks = 0
        self._traces: dict[str, list] = {name: [] for name in TRACE_FIELDS}
        self.executed_action = np.full(15, np.nan)
        self._pending: list[np.ndarray] = []
        self._faults: dict[str, Callable] = {}
        self._frames: dict[str, tuple[float, np.ndarray]] = {}  # source → (time delivered (s), latest frame)
        self.tick_state = np.zeros(TK_SIZE)
        self._stream_due = OBSERVATION_DT_S  # when the last submitted action is due (the first chunk: now)
        self.last_wrench = self.tick_state[TK_LAST_WRENCH : TK_LAST_WRENCH + 6]  # the F/T reading the last step used
        self.last_wrench[:] = scene.wrench_reading
        self.tick_state[TK_BOX : TK_BOX + 6] = [*lim.workspace_min_m, *lim.workspace_max_m]
        self.tick_state[TK_NOISY] = 1.0 if cfg.scene.force_torque.force_noise_n > 0 else 0.0
        self.tick_state[TK_COLLECTING] = 1.0 if cfg.mode == "data_collection" else 0.0
        self._hand_params = cfg.hand.kernel_params()
        self._last_finite_q = np.array(q_home, dtype=float)
        # A compiled run's counters (RUN_*), trace rows (TR_*) and address table (_compiled_ticks)
        self._run, self._run_traces = np.zeros(RUN_SIZE), np.empty((0, TR_SIZE))
        self._run_table = native.CachedAddressTable()
        return self.observe()

    # The envelope as the simulator saw it, every 1 kHz step (for tests and the reliability campaign):
    @property
    def peak_true_fz_n(self) -> float:
        """The true normal contact force's maximum (N)."""
        return float(self.tick_state[TK_PEAK])

    @property
    def workspace_excursion_m(self) -> float:
        """How far the probe's measured position ever left the workspace box (m); 0 if never."""
        return float(self.tick_state[TK_EXCURSION])

    @property
    def _stream_due(self) -> float:
        return float(self.tick_state[TK_DUE])

    @_stream_due.setter
    def _stream_due(self, t: float) -> None:
        self.tick_state[TK_DUE] = t

    def _gains(self, mode: str) -> ControllerGains:
        """The controller's gains for ``mode``, its approach no faster than the safety limit."""
        cfg = self.config
        gains = cfg.controller.model_copy(
            update={"approach_speed_m_s": min(cfg.controller.approach_speed_m_s, cfg.safety.approach_speed_m_s)}
        )
        return gains.data_collection() if mode == "data_collection" else gains

    @property
    def stream_due_s(self) -> float:
        """When the last submitted action is due (s); the watchdog holds after it."""
        return self._stream_due

    @property
    def oracle(self) -> Oracle:
        """The trial's ground truth for a demonstrator; from now on each observation also
        measures the probe's clearances (``clearances``)."""
        if not self._oracle_out:
            self._oracle_out = True
            self.clearances = self._measure_clearances()
        return Oracle(self)

    def _measure_clearances(self) -> dict[str, float]:
        return {part: self.scene.probe_clearance_m(part) for part in Oracle.PARTS}

    @property
    def done(self) -> bool:
        return self.state == EnvState.RESTING

    @property
    def events(self) -> list[SafetyEvent]:
        return self.monitor.events

    @property
    def time(self) -> float:
        return self.scene.time

    def request_abort(self, reason: str = "abort_request") -> None:
        """Abort: the first control step that starts after this call commands the retract and
        ends the scan with ``reason`` (``abort_request``, ``robot_stop``, ``shutdown``, …)."""
        self._abort_requested = self._abort_requested or reason
        self.tick_state[TK_ABORT] = 1.0  # what a compiled run checks before each step

    def finish(self, reason: str) -> None:
        """End the scan normally (``policy_stop``, ``did_not_stop``, ...): retract, then rest."""
        self._start_retract(reason)

    # ------------------------------------------------------------------ policy interface
    @property
    def actions_left(self) -> int:
        """How many actions of the running chunk are still to be executed."""
        return len(self._pending)

    def chain_origin(self) -> np.ndarray:
        """The pose a chunk submitted now chains from (world, 4×4): the measured pose (docs/control.md);
        the hand of the data-collection mode is compliant by design, so a sonographer's chunk
        continues their own intent."""
        return (self.reference.intent if self.config.mode == "data_collection" else self.controller.pose).copy()

    def submit(self, actions: np.ndarray, elapsed: int = 0) -> bool:
        """Run this chunk next (H × 15), chained from :meth:`chain_origin` now. A chunk requested
        ``elapsed`` observation steps ago (a policy that thought while the robot moved) skips the
        actions whose time has passed and chains the rest from the pose measured now, where the
        running chunk has brought the robot (decision 50). The next ``n_exec`` actions are
        executed. Returns False (and holds) if the monitor refuses it; False without a hold if
        none of its actions is left to run (the stream stays dry: the watchdog's)."""
        if self.state in (EnvState.RETRACTING, EnvState.RESTING):
            return False
        if self.monitor.active_fault() is not None:
            return False  # a faulty reading holds; the policy is asked again once it clears
        t = self.time
        actions = np.asarray(actions, dtype=float) if isinstance(actions, np.ndarray | list) else actions
        chunk = isinstance(actions, np.ndarray) and actions.ndim == 2
        if chunk and elapsed >= len(actions):
            return False
        head = actions[: elapsed + self.config.n_exec] if chunk else actions  # the passed actions and the next
        executed = head[elapsed:] if chunk else actions
        targets = chain_targets(self.chain_origin(), executed) if self._well_formed(head) else []
        if not self.monitor.check_chunk(t, head, targets):
            self._start_hold("policy_output")
            return False
        keyframes = [
            Keyframe(t + (k + 1) * OBSERVATION_DT_S, T, self.monitor.clamp_force(t, float(a[FZ_INDEX])))
            for k, (T, a) in enumerate(zip(targets, executed, strict=True))
        ]
        self.reference.submit(t, keyframes)
        self._stream_due = keyframes[-1].t
        self._pending = list(executed)
        if self.state == EnvState.HOLDING and self._hold_kind in RESUMABLE_HOLDS:
            self.state, self._hold_since, self._hold_kind = EnvState.RUNNING, None, None
        return True

    def hold(self, kind: str, **values: Any) -> None:
        """Hold the pose with force control and report ``kind`` (a hold detected outside the
        environment, e.g. ``lag``: the paced loop fell too far behind the wall clock); the next
        accepted chunk resumes the scan, and a hold longer than ``fault_retract_s`` retracts."""
        if self.state in (EnvState.RETRACTING, EnvState.RESTING):
            return
        self.monitor.report(self.time, kind, "hold", **values)
        self._start_hold(kind)

    def retract(self, kind: str, **values: Any) -> None:
        """Retract now for a fault detected outside the environment (``recording``: the episode
        cannot be written) and end the scan with ``safety:<kind>``."""
        if self.state in (EnvState.RETRACTING, EnvState.RESTING):
            return
        self.monitor.report(self.time, kind, "retract", **values)
        self._start_retract(f"safety:{kind}")

    @staticmethod
    def _well_formed(actions) -> bool:
        return (
            isinstance(actions, np.ndarray)
            and actions.ndim == 2
            and actions.shape[1] == 15
            and bool(np.all(np.isfinite(actions)))
        )

    def step(self) -> Observation:
        """Advance Δt = 0.1 s (100 control steps) and observe."""
        running = self._pending and self.state == EnvState.RUNNING
        self.executed_action = self._pending.pop(0) if running else np.full(15, np.nan)
        left = STEPS_PER_OBSERVATION
        while left > 0 and not self.done:
            left -= self._compiled_ticks(left) if self._nominal() else 0
            if left > 0 and not self.done:  # the next step is not nominal: the full tick
                self.tick()
                left -= 1
        if not self.done and self.state != EnvState.RETRACTING and self.time >= self.config.max_duration_s - 1e-9:
            self.finish("did_not_stop")
        return self.observe()

    def observe(self) -> Observation:
        """The observation now; the frame's ground truth goes to ``self.truth`` (not to policies).

        Each image source delivers a frame per Δt unless a fault withholds it; the observation
        carries each source's latest valid frame (:meth:`_deliver_frames`)."""
        scene = self.scene
        rgbd = scene.render_camera().masked_rgbd() if self.config.render_camera else _blank_rgbd(self.config)
        if self.config.render_ultrasound:
            us, labels = scene.render_ultrasound()
        else:
            shape = (self.config.scene.ultrasound.height_px, self.config.scene.ultrasound.width_px)
            us, labels = np.zeros(shape, np.uint8), np.zeros(shape, np.int8)
        self.truth = scene.ground_truth(labels)  # the simulator's truth, whatever the images delivered
        if self._oracle_out:
            self.clearances = self._measure_clearances()
        frames = self._deliver_frames(scene.time, {"us": us, "rgbd": rgbd})
        return Observation(
            t=round(scene.time, 9),
            us=frames["us"],
            rgbd=frames["rgbd"],
            pose=pose9_from_transform(self.controller.pose),
            wrench=np.array(self.last_wrench, dtype=float),
        )

    def _deliver_frames(self, t: float, rendered: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The frames an observation may carry: a fault may withhold a source's new frame
        (``None``) or corrupt it, and a non-finite frame is refused, so each source keeps its
        latest valid frame and the time it came. A refused frame or one older than
        ``max_image_age_s`` holds the scan (the policy must not act on it); the hold ends at
        the first observation whose frames are all fresh and valid again."""
        refused = []
        for source, frame in rendered.items():
            if source in self._faults:
                frame = self._faults[source](t, frame.copy())
            if frame is not None and not np.all(np.isfinite(frame)):
                refused.append(source)
            elif frame is not None or source not in self._frames:
                self._frames[source] = (t, frame if frame is not None else np.zeros_like(rendered[source]))
        hold = self.monitor.check_images(t, {s: t - self._frames[s][0] for s in rendered}, refused)
        if hold is not None:
            self._start_hold(hold)
        elif self.state == EnvState.HOLDING and self._hold_kind in IMAGE_HOLDS:
            self._fault_cleared(t)
        return {source: self._frames[source][1] for source in rendered}

    def drain_traces(self) -> dict[str, np.ndarray]:
        """The controller traces recorded since the last call (decimated), as arrays."""
        out = {
            name: np.concatenate(blocks) if blocks else np.empty((0, *TRACE_FIELDS[name]))
            for name, blocks in self._traces.items()
        }
        self._traces = {name: [] for name in TRACE_FIELDS}
        return out

    # ------------------------------------------------------------------ the 1 kHz step
    def inject_sensor_fault(self, sensor: str, fault: Callable[[float, np.ndarray], np.ndarray] | None) -> None:
        """Fault injection: ``fault(t, reading)`` replaces every reading of ``sensor`` until
        removed with ``None``: the 1 kHz ``"wrench"``, ``"q"`` or ``"dq"``, or the Δt frames
        ``"us"`` and ``"rgbd"`` (for which ``None`` withholds the frame: no new frame came). A
        fault with an ``at_s`` attribute (those of :mod:`ultradp.faults`) must return every
        reading before that time unchanged."""
        if sensor not in (*JOINT_SENSORS, *IMAGE_SOURCES):
            raise ValueError(f"unknown sensor {sensor!r}; faults can be injected into wrench, q, dq, us, rgbd")
        if fault is None:
            self._faults.pop(sensor, None)
        else:
            self._faults[sensor] = fault

    def tick(self) -> None:
        """One 1 kHz step: reference, safety, control, physics."""
        scene, cfg = self.scene, self.config
        t = scene.time
        if self.before_tick is not None:
            self.before_tick(t)
        if self._abort_requested and self.state not in (EnvState.RETRACTING, EnvState.RESTING):
            self.monitor.report(t, "abort", "retract", reason=self._abort_requested)
            self._start_retract(self._abort_requested)
        state = scene.joint_state()
        wrench = scene.wrench_reading
        if self._faults:
            wrench = self._faults["wrench"](t, wrench.copy()) if "wrench" in self._faults else wrench
            for name in ("q", "dq"):
                if name in self._faults:
                    setattr(state, name, self._faults[name](t, getattr(state, name).copy()))
        stale = self._wrench_repeats(wrench)
        self.last_wrench[:] = wrench
        ctl = self.controller
        joints_ok = math.isfinite(float(state.q.sum() + state.dq.sum()))
        response = self.monitor.check_step(
            t, wrench, joints_ok, ctl.pose[:3, 3], ctl.velocity, scene.robot_contacts, stale
        )
        if response == "retract" and self.state not in (EnvState.RETRACTING, EnvState.RESTING):
            self._start_retract(f"safety:{self.monitor.events[-1].kind}")
        elif response == "hold":
            self._start_hold(self.monitor.active_fault() or "sensor_fault")
        elif self.state == EnvState.HOLDING and self._hold_kind in SENSOR_HOLDS:
            self._fault_cleared(t)
        self._watchdog(t)
        trusted = self._hold_kind != "sensor_fault"  # the monitor found the readings valid
        target, force = self._reference(t, trusted)
        fz = float(wrench[2]) if trusted else math.nan
        if cfg.mode == "data_collection":
            if self.state in (EnvState.RUNNING, EnvState.HOLDING):
                com, _, velocity = scene.mount_state()
                scene.hand_wrench = np.empty(6)
                hand_wrench(self._hand_params, ctl.pose, target, com, velocity, scene.hand_wrench)
            else:
                scene.hand_wrench = np.zeros(6)  # the robot retracts on its own
        if joints_ok:
            tau = ctl.update(state.q, state.dq, fz, target, force)
            self._last_finite_q[:] = state.q
        else:  # never a command from a faulty reading: gravity where the robot last was
            tau = self.robot.gravity(self._last_finite_q)
        scene.step(tau)
        _envelope_as_seen(self.tick_state, scene.true_contact_force_n(), ctl.pose)
        self._ticks += 1
        if self._ticks % cfg.trace_decimation == 0:
            row = np.empty((1, TR_SIZE))
            row[0, TR_T], row[0, TR_TARGET:TR_FORCE], row[0, TR_FORCE] = t, target.ravel(), force
            row[0, TR_WRENCH:TR_TAU], row[0, TR_TAU:TR_Q], row[0, TR_Q:TR_POSE] = wrench, tau, state.q
            row[0, TR_POSE:TR_MODE], row[0, TR_MODE] = ctl.pose.ravel(), ctl.mode
            row[0, TR_SETPOINT], row[0, TR_TRUE_FZ] = ctl.force_setpoint_n, scene.true_contact_force_n()
            self._append_traces(row)

    def _nominal(self) -> bool:
        """Whether the next steps may run compiled (:meth:`_compiled_ticks`): the scan follows
        the policy's chunks (autonomously, or a sonographer's hand in the data-collection mode),
        no caller's hook or abort is pending, no injected fault of a 1 kHz reading has begun (its
        steps compile until it does; :meth:`_fault_onset`), and no condition the step's checks
        track is present."""
        return (
            self.config.compiled_steps
            and self.before_tick is None
            and self.state == EnvState.RUNNING
            and not self._abort_requested
            and self.scene.time < self._fault_onset()
            and self.monitor.step_conditions_clear()
        )

    def _fault_onset(self) -> float:
        """The earliest sim time (s) at which an injected fault may change a 1 kHz reading
        (``wrench``, ``q``, ``dq``; the image sources' faults act on observations alone) or a
        perturbation move the subject (:meth:`Scene.perturbation_onset`): a fault of
        :mod:`ultradp.faults` begins at its ``at_s``, any other from the start."""
        onsets = (getattr(f, "at_s", -math.inf) for sensor, f in self._faults.items() if sensor in JOINT_SENSORS)
        return min(min(onsets, default=math.inf), self.scene.perturbation_onset())

    def _compiled_ticks(self, n: int) -> int:
        """Up to ``n`` 1 kHz steps in one compiled call (:func:`_nominal_run`) while they stay
        nominal: the first step whose checks would report anything (docs/control.md) is left
        undone, for :meth:`tick`, and so are the steps from an abort's request or a fault's
        onset on. Returns how many ran; each did what :meth:`tick` would have, the controller's
        kinematics from :class:`ControllerKinematics` instead of Pinocchio."""
        scene, reference, controller = self.scene, self.reference, self.controller
        decimation = self.config.trace_decimation
        run = self._run
        run[:] = self._ticks, 0.0, 0.0, decimation
        if len(self._run_traces) < n // decimation + 1:
            self._run_traces = np.empty((n // decimation + 1, TR_SIZE))
        traces = self._run_traces
        arrays = (self.tick_state, self.monitor.reading_limits, reference.state, reference.keys, controller.state)
        arrays += (controller.params, self._hand_params, run, traces, self._last_finite_q)
        arrays += self.kinematics.table_arrays() + tuple(scene.run_arrays(n))
        done = _nominal_run(self._run_table.of(arrays), n, scene.time, self._fault_onset())
        scene.end_run(done, run[RUN_TOUCHING] == 1.0)
        self._ticks = int(run[RUN_TICKS])
        self._append_traces(traces[: int(run[RUN_TRACED])])
        return done

    def _wrench_repeats(self, wrench: np.ndarray) -> bool:
        """Whether the F/T reading has repeated bit for bit ``STALE_WRENCH_READINGS`` times in a
        row; only a noisy sensor can tell (an ideal, noise-free one repeats legitimately)."""
        repeats = _repeats(self.tick_state, wrench)
        self.tick_state[TK_REPEATS] = repeats
        return repeats >= STALE_WRENCH_READINGS - 1

    def _reference(self, t: float, trusted: bool) -> tuple[np.ndarray, float]:
        if self.state == EnvState.RETRACTING:
            return self._retract_target(t)
        if self.state == EnvState.RESTING:
            return self._retract["rest"], 0.0
        self.reference.step(t)
        force = self.reference.force_n if trusted else 0.0
        return self.reference.pose, force

    def _watchdog(self, t: float) -> None:
        due = self._stream_due
        if self.state == EnvState.RUNNING and t > due + 1e-9:
            self.monitor.report(t, "watchdog", "hold", last_action_due_s=due)
            self._start_hold("watchdog")
        limit = self.config.safety.fault_retract_s
        if self._hold_kind == "watchdog":
            limit = self.config.safety.watchdog_retract_s
        if self.state == EnvState.HOLDING and t - self._hold_since >= limit - 1e-9:
            self.monitor.report(t, self._hold_kind, "retract", held_s=t - self._hold_since)
            self._start_retract(f"safety:{self._hold_kind}")

    def _fault_cleared(self, t: float) -> None:
        """The faulty reading a hold was for is valid again: the hold goes on for another fault
        still present (its time counted from the hold's start), or the scan runs again from the
        pose held, the policy given one Δt to send the next chunk."""
        remaining = self.monitor.active_fault()
        if remaining is not None:
            self._hold_kind = remaining
            return
        self.state, self._hold_since, self._hold_kind = EnvState.RUNNING, None, None
        self.reference.hold()
        self._stream_due = t + OBSERVATION_DT_S

    def _start_hold(self, kind: str) -> None:
        """Hold for ``kind``; already holding, the hold keeps its start and the more serious kind."""
        if self.state in (EnvState.RETRACTING, EnvState.RESTING):
            return
        if self.state == EnvState.HOLDING:
            kind = min(kind, self._hold_kind, key=lambda k: HOLD_PRIORITY.index(k) if k in HOLD_PRIORITY else 99)
        else:
            self._hold_since = self.time
            self.reference.hold()  # keep the pose, keep force control
        if kind == "sensor_fault" and self._hold_kind != "sensor_fault":
            self.reference.hold(self.controller.pose, 0.0)  # no trusted force: hold the measured pose
        self.state, self._hold_kind = EnvState.HOLDING, kind
        self._pending = []

    def _start_retract(self, reason: str) -> None:
        if self.state in (EnvState.RETRACTING, EnvState.RESTING):
            return
        if self.config.mode == "data_collection":  # the robot retracts by itself, from the posture it is in
            q = self.scene.joint_state().q
            self.controller = HybridForceImpedanceController(self.robot, self._gains("autonomous"), q_rest=q)
            self.controller.reset(self.robot.gravity(q))
            self.controller.pose = self.robot.frame_pose(q)
        self.end_reason = self.end_reason or reason
        self.stop_time = self.time
        self.state = EnvState.RETRACTING
        self._retract = {"start": self.controller.pose.copy(), "t0": self.time, "liftoff": None}
        self._pending = []

    def _retract_target(self, t: float) -> tuple[np.ndarray, float]:
        """Along −z of the probe at the retract speed until ≥ clearance beyond lift-off, and at
        most ``clearance + MAX_INDENTATION_M`` from where it began: a F/T reading that never
        shows the lift-off (a drifting or stuck sensor) must not keep the robot retracting."""
        r, lim = self._retract, self.config.safety
        start = r["start"]
        beam = start[:3, 2]
        measured = self.controller.pose[:3, 3]
        fz = self.last_wrench[2]
        if r["liftoff"] is None and not (np.isfinite(fz) and fz > 0.5 * self.config.controller.contact_threshold_n):
            r["liftoff"] = measured.copy()
        travelled = lim.retract_speed_m_s * (t - r["t0"])
        target = start.copy()
        target[:3, 3] = start[:3, 3] - beam * travelled
        cleared = r["liftoff"] is not None and (r["liftoff"] - measured) @ beam >= lim.retract_clearance_m
        if cleared or (start[:3, 3] - measured) @ beam >= lim.retract_clearance_m + MAX_INDENTATION_M:
            r["rest"] = target
            self.state = EnvState.RESTING
        return target, 0.0

    def _append_traces(self, rows: np.ndarray) -> None:
        """Samples of the controller traces (``TRACE_FIELDS``) from trace rows (``TR_*``, one
        per sample): the step's time (s), its reference pose and force (N), F/T reading, torques
        and joint reading, and after the step the measured pose, the controller's mode, F_d (N)
        and the true F_z; the scan's state is the one now."""
        contact = rows[:, TR_MODE] == ControlMode.CONTACT
        fields = {
            "t": rows[:, TR_T],
            "pose_desired": pose9_from_transform(rows[:, TR_TARGET:TR_FORCE].reshape(-1, 4, 4)),
            "pose_measured": pose9_from_transform(rows[:, TR_POSE:TR_MODE].reshape(-1, 4, 4)),
            "force_desired_n": np.where(contact, rows[:, TR_SETPOINT], rows[:, TR_FORCE]),
            "wrench_measured": rows[:, TR_WRENCH:TR_TAU],
            "true_fz_n": rows[:, TR_TRUE_FZ],
            "mode": rows[:, TR_MODE],
            "state": np.full(len(rows), float(self.state)),
            "tau": rows[:, TR_TAU:TR_Q],
            "q": rows[:, TR_Q:TR_POSE],
        }
        for name, values in fields.items():
            self._traces[name].append(values.copy())


def _blank_rgbd(config: EnvConfig) -> np.ndarray:
    return np.zeros((config.scene.camera.height, config.scene.camera.width, 4), dtype=np.float32)


@numba.njit(cache=True)
def _repeats(tick, wrench):  # pragma: no cover - compiled
    """How many F/T readings in a row ``wrench`` makes equal to the one before (0 for an ideal
    sensor: only a noisy one can tell a stuck reading)."""
    if tick[TK_NOISY] == 0.0:
        return 0.0
    last = tick[TK_LAST_WRENCH : TK_LAST_WRENCH + 6]
    for i in range(6):
        if not wrench[i] == last[i]:
            return 0.0
    return tick[TK_REPEATS] + 1.0


@numba.njit(cache=True)
def _envelope_as_seen(tick, true_fz, pose):  # pragma: no cover - compiled
    """After a step: the true F_z's peak and the measured position's excursion from the box."""
    tick[TK_PEAK] = max(tick[TK_PEAK], true_fz)
    outside = -np.inf
    for axis in range(3):
        outside = max(outside, tick[TK_BOX + axis] - pose[axis, 3], pose[axis, 3] - tick[TK_BOX + 3 + axis])
    if outside > tick[TK_EXCURSION]:
        tick[TK_EXCURSION] = outside


@numba.njit(cache=True, nogil=True)
def _nominal_tick(table, k, t, T, J, nle, touching_subject):  # pragma: no cover - compiled
    """Step ``k`` of a compiled run at time ``t`` (s), the robot's kinematics at the measured
    state given (face pose ``T``, Jacobian ``J``, C(q, q̇)q̇ + g ``nle``): :meth:`ScanEnv.tick`
    of a running, autonomous scan. First the checks of :meth:`SafetyMonitor.check_step` and the
    watchdog: if any would report, nothing is done and a code ≥ 2 says so. Otherwise the
    reference, the sonographer's hand (data-collection mode), the controller and the physics
    step; returns whether the probe touches the skin."""

    tick, limits = native.table_flat(table, K_TICK), native.table_flat(table, K_LIMITS)
    ref_state, keys = native.table_flat(table, K_REF_STATE), native.table_matrix(table, K_REF_KEYS)
    ctl_state, ctl_params = native.table_flat(table, K_CTL_STATE), native.table_flat(table, K_CTL_PARAMS)
    buffer = native.table_flat(table, K_SCENE + S_BUFFER)
    ids = native.table_ints(table, K_SCENE + S_IDS)
    q = native.table_flat(table, K_SCENE + S_QPOS)[ids[Q_ADR] : ids[Q_ADR] + 7]
    dq = native.table_flat(table, K_SCENE + S_QVEL)[ids[DOF_ADR] : ids[DOF_ADR] + 7]
    wrench = buffer[WRENCH : WRENCH + 6]
    if not np.isfinite(q.sum() + dq.sum()):
        return 2  # a sensor fault
    if touching_subject:
        return 3  # a robot contact
    pose = ctl_state[CTL_POSE : CTL_POSE + 16].reshape(4, 4)
    for axis in range(3):
        if not tick[TK_BOX + axis] <= pose[axis, 3] <= tick[TK_BOX + 3 + axis]:
            return 4  # outside the workspace
    repeats = _repeats(tick, wrench)
    if repeats >= STALE_WRENCH_READINGS - 1:
        return 5  # a stuck F/T reading
    if _check_readings(wrench, ctl_state[CTL_VELOCITY : CTL_VELOCITY + 6], limits) != 0:
        return 6  # a faulty reading, the abort force or a speed over the limit
    if t > tick[TK_DUE] + 1e-9:
        return 7  # the watchdog
    tick[TK_REPEATS] = repeats
    tick[TK_LAST_WRENCH : TK_LAST_WRENCH + 6] = wrench
    reference_step(t, ref_state, keys)
    target = ref_state[REF_POSE : REF_POSE + 16].reshape(4, 4)
    if tick[TK_COLLECTING] == 1.0:
        hand_from_table(table, K_SCENE, native.table_flat(table, K_HAND), pose, target)
    control_update(
        ctl_state, ctl_params, T, J, nle, q, dq, wrench[2], target, ref_state[REF_FORCE], buffer[TAU : TAU + 7]
    )
    touching = step_from_table(table, K_SCENE, k)
    results = native.table_matrix(table, K_SCENE + S_RESULTS)
    _envelope_as_seen(tick, results[k + 1, 8] if touching else 0.0, pose)
    return NOMINAL_TOUCHING if touching else NOMINAL


@numba.njit(cache=True, nogil=True)
def _nominal_run(table, n, t, onset):  # pragma: no cover - compiled
    """Up to ``n`` steps of :func:`_nominal_tick` from time ``t`` (s), in one call: before each,
    the abort flag (``TK_ABORT``, set from any thread), the onset of a fault (``onset``, s),
    the controller's kinematics (:func:`face_kinematics`), the subject's breathing over the
    step and the robot's contacts with the subject; after each, the run's counters and, every
    ``RUN_DECIMATION`` steps of the scan, a trace row. Ends before the first step that is not
    nominal; returns how many ran. The clock advances as MuJoCo's does (``time += timestep``)."""
    tick, run = native.table_flat(table, K_TICK), native.table_flat(table, K_RUN)
    traces, last_q = native.table_matrix(table, K_TRACES), native.table_flat(table, K_LAST_Q)
    ref_state, ctl_state = native.table_flat(table, K_REF_STATE), native.table_flat(table, K_CTL_STATE)
    buffer, results = native.table_flat(table, K_SCENE + S_BUFFER), native.table_matrix(table, K_SCENE + S_RESULTS)
    functions, ids = native.table_ints(table, K_SCENE + S_FUNCTIONS), native.table_ints(table, K_SCENE + S_IDS)
    q = native.table_flat(table, K_SCENE + S_QPOS)[ids[Q_ADR] : ids[Q_ADR] + 7]
    dq = native.table_flat(table, K_SCENE + S_QVEL)[ids[DOF_ADR] : ids[DOF_ADR] + 7]
    kinematics = native.table_flat(table, K_KINEMATICS + KIN_OUT)
    T = kinematics[OUT_POSE:OUT_JACOBIAN].reshape(4, 4)
    J, nle = kinematics[OUT_JACOBIAN:OUT_BIAS].reshape(6, 7), kinematics[OUT_BIAS:OUT_SIZE]
    done = 0
    while done < n and tick[TK_ABORT] == 0.0 and t < onset:
        face_kinematics(table, K_KINEMATICS, functions, q, dq)
        breathe_from_table(table, K_SCENE, t + TIMESTEP_S)  # the subject where it is at the step's end
        q_before = q.copy()  # the step's joint reading: the last finite one once it is done
        outcome = _nominal_tick(table, done, t, T, J, nle, subject_contacts_from_table(table, K_SCENE) > 0.0)
        if outcome != NOMINAL and outcome != NOMINAL_TOUCHING:
            break
        touching = outcome == NOMINAL_TOUCHING
        last_q[:] = q_before
        run[RUN_TICKS] += 1.0
        run[RUN_TOUCHING] = 1.0 if touching else 0.0
        if run[RUN_TICKS] % run[RUN_DECIMATION] == 0.0:
            row = traces[int(run[RUN_TRACED])]
            row[TR_T] = t
            row[TR_TARGET:TR_FORCE] = ref_state[REF_POSE : REF_POSE + 16]
            row[TR_FORCE] = ref_state[REF_FORCE]
            row[TR_WRENCH:TR_TAU] = tick[TK_LAST_WRENCH : TK_LAST_WRENCH + 6]
            row[TR_TAU:TR_Q] = buffer[TAU : TAU + 7]
            row[TR_Q:TR_POSE] = q_before
            row[TR_POSE:TR_MODE] = ctl_state[CTL_POSE : CTL_POSE + 16]
            row[TR_MODE], row[TR_SETPOINT] = ctl_state[CTL_MODE], ctl_state[CTL_SETPOINT]
            row[TR_TRUE_FZ] = results[done + 1, 8] if touching else 0.0
            run[RUN_TRACED] += 1.0
        done += 1
        t = t + TIMESTEP_S
    return done
