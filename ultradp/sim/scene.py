"""The simulated scene: the Panda with its scanning tool over a supine subject, in MuJoCo.

Assembled in code with ``MjSpec``: the robot from :mod:`ultradp.robot_description` (the same
URDF Pinocchio loads), a patient table, and the subject's torso, neck and head built from
the subject document and placed on the table by the trial's seed. The subject is kinematic
(a mocap body): it yields only through the tissue model, whose wrench acts on the probe;
its opposite acts on the subject and is reported. MuJoCo's own contacts handle every other
pair, and any contact between a robot part and the subject or the table is reported.

One :meth:`Scene.step` is 1 ms: the torques and the tissue wrench computed at the current
state are applied, physics advances, the F/T driver reads the step's interaction wrench
(1 ms latency, as a real sensor's), and the new state's kinematics, collisions and tissue
contact are computed, so that everything read after a step describes the same instant. The
subject's motion for the new instant is set first (it moves only where the new kinematics
are computed). All but that motion is one compiled call, :func:`_physics_step`, which calls
MuJoCo itself (:mod:`ultradp.sim.native`).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numba
import numpy as np

from ultradp.control.robot_model import READY_Q
from ultradp.documents import StrictModel
from ultradp.geometry import pose9_from_transform, rot_x, rot_z, transform
from ultradp.robot_description import (
    CAMERA_FRAME,
    FT_SENSOR_LINK,
    JOINT_ARMATURE,
    PANDA_JOINTS,
    PROBE_FACE_FRAME,
    PROBE_LINK,
    TOOL,
    TOOL_MOUNT_LINK,
    scanning_robot_urdf,
)
from ultradp.sim import native
from ultradp.sim.anatomy import Anatomy, AnatomyMotion
from ultradp.sim.body import FLATTEN_ANGLE_RAD, BodyGeometry, NeckSurface
from ultradp.sim.hand import hand_wrench
from ultradp.sim.sensors import (
    CameraConfig,
    CameraFrame,
    ForceTorqueConfig,
    ForceTorqueSensor,
    WristCamera,
    read_wrench,
)
from ultradp.sim.subject import PlacementSample, Subject
from ultradp.sim.tissue import ContactState, TissueModel, TissueParams, _elastic_bed
from ultradp.sim.truth import FrameTruth, frame_truth
from ultradp.sim.ultrasound import UltrasoundConfig, UltrasoundSimulator

TIMESTEP_S = 0.001
TABLE_TOP_Z_M = 0.30  # world z of the table top; the robot base is at the origin
TABLE_CENTRE_XY_M = (0.67, 0.05)
TABLE_SIZE_M = (0.62, 1.90, 0.75)  # width (x), length (y), height below the top
NECK_NOMINAL_XY_M = (0.64, 0.0)  # where the neck base lies at zero placement offset
FLOOR_Z_M = TABLE_TOP_Z_M - TABLE_SIZE_M[2]

# Collision groups: robot geoms collide with the environment, never with each other.
ROBOT_GROUP, ENVIRONMENT_GROUP = 1, 2
SUBJECT_PARTS = ("torso", "neck", "head")


class SceneConfig(StrictModel):
    """Everything about the scene that is not the subject."""

    tissue: TissueParams = TissueParams()
    force_torque: ForceTorqueConfig = ForceTorqueConfig()
    camera: CameraConfig = CameraConfig()
    ultrasound: UltrasoundConfig = UltrasoundConfig()
    breathing: bool = True  # move the subject with its documented breathing


@dataclass(frozen=True)
class RobotContact:
    """A MuJoCo contact between a robot link and the subject or the table."""

    link: str
    other: str  # "torso", "neck", "head" or "table"
    depth_m: float
    position: tuple[float, float, float]

    @property
    def touches_subject(self) -> bool:
        return self.other in SUBJECT_PARTS


@dataclass
class JointState:
    """Measured joint positions (rad), velocities (rad/s) and applied torques (N·m)."""

    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray


def subject_pose_in_world(placement: PlacementSample, body: BodyGeometry) -> np.ndarray:
    """World from subject: head toward world +y, anterior up, the subject's right toward the
    robot (world −x), offset and yawed by the placement."""
    base = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns: subject x, y, z
    position = np.array(
        [NECK_NOMINAL_XY_M[0] + placement.x_m, NECK_NOMINAL_XY_M[1] + placement.y_m, TABLE_TOP_Z_M + body.axis_height_m]
    )
    return transform(rot_z(placement.yaw_rad) @ base, position)


@numba.njit(cache=True)
def _apply_at_com(xfrc, force, torque, point, com):  # pragma: no cover - compiled
    """MuJoCo's applied wrench of a body (at its centre of mass) from a force and a torque
    acting about ``point`` (world)."""
    r0, r1, r2 = point[0] - com[0], point[1] - com[1], point[2] - com[2]
    xfrc[0], xfrc[1], xfrc[2] = force[0], force[1], force[2]
    xfrc[3] = torque[0] + r1 * force[2] - r2 * force[1]
    xfrc[4] = torque[1] + r2 * force[0] - r0 * force[2]
    xfrc[5] = torque[2] + r0 * force[1] - r1 * force[0]


# The MjData arrays the compiled step reads and writes (their addresses, in this order), the
# integers it needs, and its float64 buffer (Scene._buffer): inputs, scratch and the F/T reading.
STEP_FIELDS = ("ctrl", "xfrc_applied", "site_xpos", "site_xmat", "xipos", "xmat", "ximat", "xpos", "sensordata")
# Scene._step_ids, the last: the subject-contact sensor's address in sensordata.
PROBE, MOUNT, FACE_SITE, FORCE_ADR, TORQUE_ADR, NU, OBJ_BODY, OBJ_SITE, Q_ADR, DOF_ADR, MODEL, DATA = range(12)
CONTACTS_ADR = 12
TAU, HAND, DRAWS, ACC, VEL, FACE_VEL, SKIN_VEL, WRENCH, MOUNT_VEL, BUFFER_SIZE = 0, 7, 13, 25, 31, 37, 43, 46, 52, 58
# The scene's rows of a compiled run's address table (Scene.run_arrays), from its first row on.
(
    S_FUNCTIONS,
    S_FIELDS,
    S_IDS,
    S_BUFFER,
    S_FT,
    S_DRAWS,
    S_RESULTS,
    S_NECK_POSE,
    S_R,
    S_DR,
    S_NECK_SIZE,
    S_ELEMENTS,
    S_TISSUE,
    S_QPOS,
    S_QVEL,
    S_MOTION,
    S_SUBJECT_POSE,
    S_MOCAP,
    S_ROWS,
) = range(19)
# Scene._motion: whether the subject breathes (1), its rest position (world, m), its anterior axis
# (world), the breathing's angular frequency (rad/s), phase (rad) and amplitude (m).
M_BREATHES, M_REST, M_ANTERIOR, M_OMEGA, M_PHASE, M_AMPLITUDE, M_SIZE = 0, 1, 4, 7, 8, 9, 10


@numba.njit(cache=True)
def breathing_offset(motion, t, gain):  # pragma: no cover - compiled
    """The subject's rise along its anterior axis (m) and its rate (m/s) at time ``t`` (s):
    A·gain·sin(ω t + φ) and its derivative, the breathing of ``motion`` (``M_*``)."""
    omega = motion[M_OMEGA]
    phase = omega * t + motion[M_PHASE]
    amplitude = motion[M_AMPLITUDE] * gain
    return amplitude * math.sin(phase), amplitude * omega * math.cos(phase)


@numba.njit(cache=True)
def breathe(motion, t, subject_pose, neck_pose, mocap_position, skin_velocity):  # pragma: no cover - compiled
    """The subject as it breathes at time ``t`` (s), without any perturbation: its pose and the
    neck's (4×4, world; their translations), the mocap body's position and the skin's velocity
    (world, m/s). Nothing moves unless ``motion[M_BREATHES]``."""
    if motion[M_BREATHES] == 0.0:
        return
    rise, rate = breathing_offset(motion, t, 1.0)
    for axis in range(3):
        position = motion[M_REST + axis] + rise * motion[M_ANTERIOR + axis]
        subject_pose[axis, 3] = neck_pose[axis, 3] = mocap_position[axis] = position
        skin_velocity[axis] = rate * motion[M_ANTERIOR + axis]


@numba.njit(cache=True, inline="always")
def breathe_from_table(table, first, t):  # pragma: no cover - compiled
    """:func:`breathe` at ``t`` for a compiled run (:meth:`Scene.run_arrays` from row ``first``)."""
    breathe(
        native.table_flat(table, first + S_MOTION),
        t,
        native.table_matrix(table, first + S_SUBJECT_POSE),
        native.table_matrix(table, first + S_NECK_POSE),
        native.table_flat(table, first + S_MOCAP),
        native.table_flat(table, first + S_BUFFER)[SKIN_VEL : SKIN_VEL + 3],
    )


@numba.njit(cache=True, inline="always")
def subject_contacts_from_table(table, first):  # pragma: no cover - compiled
    """How many contacts a robot part has with the subject (MuJoCo's contact sensor, as the last
    mj_step1 or mj_forward found them), for a compiled run."""
    ids = native.table_ints(table, first + S_IDS)
    fields = native.table_ints(table, first + S_FIELDS)
    return native.float64_view(fields[8] + 8 * ids[CONTACTS_ADR], 1)[0]


@numba.njit(cache=True, nogil=True)
def _physics_step(
    functions,
    model,
    data,
    fields,
    ids,
    buffer,
    ft_state,
    draws,
    tissue_force,
    tissue_torque,
    contact,
    neck_pose,
    r_table,
    dr_table,
    step,
    length,
    elements,
    tissue_params,
):  # pragma: no cover - compiled
    """One 1 ms step (module docstring) of ``model``/``data`` (addresses): the torques
    ``buffer[TAU]`` and the hand's wrench ``buffer[HAND]`` applied with the tissue's wrench of
    the last state (``tissue_force``, ``tissue_torque``: on the probe, world), mj_step2, the F/T reading
    into ``buffer[WRENCH]`` (``ft_state``: :class:`ForceTorqueSensor`'s; ``draws``, 12 standard
    normal values, its noise), mj_step1, and the new state's tissue contact into ``contact``. Returns whether
    the probe touches the skin."""
    p, face = ids[PROBE], ids[FACE_SITE]
    ctrl = native.float64_view(fields[0], ids[NU])
    xfrc = native.float64_view(fields[1], 6 * (max(p, ids[MOUNT]) + 1))
    site_xpos = native.float64_view(fields[2], 3 * (face + 1))
    site_xmat = native.float64_view(fields[3], 9 * (face + 1))
    xipos = native.float64_view(fields[4], 3 * (p + 1))
    xmat = native.float64_view(fields[5], 9 * (p + 1))
    ximat = native.float64_view(fields[6], 9 * (p + 1))
    xpos = native.float64_view(fields[7], 3 * (p + 1))
    sensordata = native.float64_view(fields[8], max(ids[FORCE_ADR], ids[TORQUE_ADR]) + 3)
    ctrl[:] = buffer[TAU : TAU + ids[NU]]
    face_position, com = site_xpos[3 * face : 3 * face + 3], xipos[3 * p : 3 * p + 3]
    _apply_at_com(xfrc[6 * p : 6 * p + 6], tissue_force, tissue_torque, face_position, com)
    xfrc[6 * ids[MOUNT] : 6 * ids[MOUNT] + 6] = buffer[HAND : HAND + 6]
    native.call_model_data(functions[native.STEP2], model, data)
    address = buffer.ctypes.data
    body, site = ids[OBJ_BODY], ids[OBJ_SITE]
    native.call_object_motion(functions[native.OBJECT_ACCELERATION], model, data, body, p, address + 8 * ACC, 1)
    native.call_object_motion(functions[native.OBJECT_VELOCITY], model, data, body, p, address + 8 * VEL, 1)
    read_wrench(
        ft_state,
        TIMESTEP_S,
        draws,
        sensordata,
        ids[FORCE_ADR],
        ids[TORQUE_ADR],
        xmat[9 * p : 9 * p + 9],
        ximat[9 * p : 9 * p + 9],
        xipos[3 * p : 3 * p + 3],
        xpos[3 * p : 3 * p + 3],
        buffer[ACC : ACC + 6],
        buffer[VEL : VEL + 6],
        buffer[WRENCH : WRENCH + 6],
    )
    native.call_model_data(functions[native.STEP1], model, data)
    native.call_object_motion(functions[native.OBJECT_VELOCITY], model, data, site, face, address + 8 * FACE_VEL, 0)
    return _elastic_bed(
        face_position,
        site_xmat[9 * face : 9 * face + 9].reshape(3, 3),
        buffer[FACE_VEL + 3 : FACE_VEL + 6],
        buffer[FACE_VEL : FACE_VEL + 3],
        buffer[SKIN_VEL : SKIN_VEL + 3],
        neck_pose,
        r_table,
        dr_table,
        step,
        length,
        elements,
        tissue_params,
        contact,
    )


@numba.njit(cache=True, inline="always")
def step_from_table(table, first, k):  # pragma: no cover - compiled
    """Step ``k`` of a compiled run (:meth:`Scene.run_arrays` from row ``first`` of ``table``):
    :func:`_physics_step` with draws row ``k`` and the tissue's results row ``k`` (the last
    state's) → row ``k + 1``; the torques already in the buffer."""

    ids = native.table_ints(table, first + S_IDS)
    results, size = native.table_matrix(table, first + S_RESULTS), native.table_flat(table, first + S_NECK_SIZE)
    return _physics_step(
        native.table_ints(table, first + S_FUNCTIONS),
        ids[MODEL],
        ids[DATA],
        native.table_ints(table, first + S_FIELDS),
        ids,
        native.table_flat(table, first + S_BUFFER),
        native.table_flat(table, first + S_FT),
        native.table_matrix(table, first + S_DRAWS)[k],
        results[k, :3],
        results[k, 3:6],
        results[k + 1],
        native.table_matrix(table, first + S_NECK_POSE),
        native.table_flat(table, first + S_R),
        native.table_flat(table, first + S_DR),
        size[0],
        size[1],
        native.table_matrix(table, first + S_ELEMENTS),
        native.table_flat(table, first + S_TISSUE),
    )


@numba.njit(cache=True, inline="always")
def hand_from_table(table, first, params, face, face_target):  # pragma: no cover - compiled
    """The sonographer's hand for the next step of a compiled run (:meth:`Scene.run_arrays`
    from row ``first``), into the buffer's ``HAND``: :func:`hand_wrench` with ``params`` for the
    probe face at ``face`` wanted at ``face_target``, from the tool mount's state now."""
    ids, fields = native.table_ints(table, first + S_IDS), native.table_ints(table, first + S_FIELDS)
    functions, buffer = native.table_ints(table, first + S_FUNCTIONS), native.table_flat(table, first + S_BUFFER)
    mount = ids[MOUNT]
    xipos = native.float64_view(fields[4], 3 * (mount + 1))
    address = buffer.ctypes.data + 8 * MOUNT_VEL
    native.call_object_motion(
        functions[native.OBJECT_VELOCITY], ids[MODEL], ids[DATA], ids[OBJ_BODY], mount, address, 0
    )
    velocity = np.empty(6)  # [v; ω]: MuJoCo gives [ω; v]
    velocity[:3], velocity[3:] = buffer[MOUNT_VEL + 3 : MOUNT_VEL + 6], buffer[MOUNT_VEL : MOUNT_VEL + 3]
    hand_wrench(params, face, face_target, xipos[3 * mount : 3 * mount + 3], velocity, buffer[HAND : HAND + 6])


def _consecutive(addresses: list[int]) -> slice:
    """The arm's joints' addresses in qpos or qvel, as the slice they are (a slice reads faster)."""
    if list(addresses) != list(range(addresses[0], addresses[0] + len(addresses))):
        raise ValueError(f"the arm's joint addresses {addresses} are not consecutive")
    return slice(int(addresses[0]), int(addresses[0]) + len(addresses))


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q


class Scene:
    """The physics world of one trial: robot, tool, sensors, table and subject."""

    def __init__(self, subject: Subject, seed: int | None = 0, config: SceneConfig = SceneConfig()):
        self.subject = subject
        self.seed = seed
        self.config = config
        self.placement = subject.placement.sample(seed)
        self.body = BodyGeometry.from_subject(subject)
        self.world_from_subject = subject_pose_in_world(self.placement, self.body)
        self.neck = NeckSurface(self.body, self.world_from_subject)
        self.spec = self._build_spec()
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self._ids()
        self.tissue = TissueModel(self.neck, subject.tissue_stiffness_n_per_m, config.tissue)
        rng = np.random.default_rng(np.random.SeedSequence([0x5E45] + ([] if seed is None else [seed])))
        self._breathing_phase = float(rng.uniform(0.0, 2 * np.pi))
        self._rest_pose = self.world_from_subject.copy()
        self._motion = np.zeros(M_SIZE)
        self._motion[M_BREATHES] = config.breathing and subject.breathing_amplitude_m != 0.0
        self._motion[M_REST : M_REST + 3] = self._rest_pose[:3, 3]
        self._motion[M_ANTERIOR : M_ANTERIOR + 3] = self._rest_pose[:3, 2]
        self._motion[M_OMEGA] = 2 * math.pi * subject.breathing_rate_hz
        self._motion[M_PHASE] = self._breathing_phase
        self._motion[M_AMPLITUDE] = subject.breathing_amplitude_m
        self._buffer = np.zeros(BUFFER_SIZE)  # the compiled step's (_physics_step)
        self.skin_velocity = self._buffer[SKIN_VEL : SKIN_VEL + 3]  # the skin's own velocity (world, m/s)
        self._face_velocity = self._buffer[FACE_VEL : FACE_VEL + 6]
        self.ft_sensor = ForceTorqueSensor(self.model, self.probe_body, config.force_torque, rng)
        self._step_ids = np.array(
            [
                self.probe_body,
                self.mount_body,
                self.face_site,
                self.ft_sensor.force_adr,
                self.ft_sensor.torque_adr,
                self.model.nu,
                mujoco.mjtObj.mjOBJ_BODY,
                mujoco.mjtObj.mjOBJ_SITE,
                self.qpos_adr.start,
                self.dof_adr.start,
                self.model._address,
                self.data._address,
                self.model.sensor_adr[self.model.sensor("subject_contacts").id],
            ],
            dtype=np.int64,
        )
        self._fields = native.field_addresses(self.data, STEP_FIELDS)
        # A compiled run's F/T draws, the tissue's results and the neck's (step, length) (:meth:`run_arrays`)
        self._run_draws, self._run_results = np.empty((0, 12)), np.empty((1, self.tissue.result_size))
        self._run_neck_size, self._run_rng_state, self._run_length = np.empty(2), None, 0
        self.camera = WristCamera(self.model, "wrist_camera", config.camera, rng)
        self.anatomy = Anatomy.from_subject(subject, self.body)
        self.motion = AnatomyMotion(subject, seed)
        self.ultrasound = UltrasoundSimulator(
            self.anatomy,
            self.motion,
            self.neck,
            subject.tissue_stiffness_n_per_m,
            config.ultrasound,
            speckle_seed=zlib.crc32(subject.id.encode()),
            noise_seed=seed,
        )
        self.contact = ContactState.none(config.tissue.n_array)
        self.robot_contacts: list[RobotContact] = []
        self.hand_wrench = np.zeros(6)  # an external wrench on the tool mount (world, at its centre of mass)
        self._displacement: Callable[[float], np.ndarray] | None = None
        self._displace_neck_only = False
        self._breathing_gain: Callable[[float], float] | None = None
        self._head_rise: dict | None = None
        self.reset(READY_Q)

    # ----------------------------------------------------------------- construction
    @property
    def scan_line_angle_rad(self) -> float:
        """Angle θ of the nominal scan line on the neck (over the carotid's side)."""
        return FLATTEN_ANGLE_RAD if self.subject.scanned_side == "right" else -FLATTEN_ANGLE_RAD

    def _build_spec(self) -> mujoco.MjSpec:
        urdf = scanning_robot_urdf().replace(
            "</robot>",
            '<mujoco><compiler fusestatic="false" discardvisual="true" strippath="false"/></mujoco></robot>',
        )
        spec = mujoco.MjSpec.from_string(urdf)
        spec.option.timestep = TIMESTEP_S
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.visual.global_.offwidth = max(640, self.config.camera.width)
        spec.visual.global_.offheight = max(480, self.config.camera.height)
        spec.visual.map.znear = 0.005
        spec.stat.extent = 2.0

        for geom in spec.geoms:
            geom.contype, geom.conaffinity = ROBOT_GROUP, ENVIRONMENT_GROUP
            geom.rgba = [0.93, 0.93, 0.95, 1.0]
        for name in PANDA_JOINTS:
            joint = spec.joint(name)
            joint.armature = JOINT_ARMATURE
            limit = joint.actfrcrange[1]  # the URDF's effort limit (N·m)
            spec.add_actuator(
                name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrllimited=True, ctrlrange=[-limit, limit]
            )

        probe = spec.body(PROBE_LINK)
        nose = TOOL.nose_length_m
        probe.add_geom(
            name="probe_nose",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=0,
            conaffinity=0,
            size=[TOOL.face_width_m / 2, TOOL.face_length_m / 2, nose / 2],
            pos=[0, 0, TOOL.probe_length_m - nose / 2],
            rgba=[0.2, 0.2, 0.25, 1],
        )
        probe.add_site(name="ft_site", pos=[0, 0, 0])
        spec.body(PROBE_FACE_FRAME).add_site(name="probe_face", pos=[0, 0, 0])
        spec.body(FT_SENSOR_LINK).geoms[0].rgba = [0.6, 0.6, 0.62, 1]
        spec.add_sensor(
            name="ft_force", type=mujoco.mjtSensor.mjSENS_FORCE, objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_site"
        )
        spec.add_sensor(
            name="ft_torque", type=mujoco.mjtSensor.mjSENS_TORQUE, objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_site"
        )
        # How many contacts the robot (the subtree of its base) has with the subject's body: the
        # compiled runs' check for a robot contact (robot_contacts lists them; table contacts aside).
        spec.add_sensor(
            name="subject_contacts",
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_XBODY,
            objname=spec.worldbody.first_body().name,
            reftype=mujoco.mjtObj.mjOBJ_BODY,
            refname="subject",
            intprm=[1, 0, 1],  # data "found", no reduction, one slot
        )
        cam = self.config.camera
        # MuJoCo cameras look along their −z with +y up: the optical frame turned by π about x.
        spec.body(CAMERA_FRAME).add_camera(name="wrist_camera", quat=_quat(rot_x(np.pi)), fovy=cam.fovy_deg)

        world = spec.worldbody
        env = dict(contype=ENVIRONMENT_GROUP, conaffinity=ROBOT_GROUP)
        world.add_light(
            name="ceiling",
            pos=[0.5, 0.0, 1.8],
            dir=[0, 0, -1],
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
            diffuse=[0.7, 0.7, 0.7],
        )
        world.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[3, 3, 0.1],
            pos=[0, 0, FLOOR_Z_M],
            rgba=[0.35, 0.37, 0.4, 1],
            contype=0,
            conaffinity=0,
        )
        world.add_geom(
            name="pedestal",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.15, 0.15, -FLOOR_Z_M / 2],
            pos=[0, 0, FLOOR_Z_M / 2],
            rgba=[0.25, 0.25, 0.3, 1],
            contype=0,
            conaffinity=0,
        )
        w, length, h = TABLE_SIZE_M
        world.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[w / 2, length / 2, h / 2],
            pos=[*TABLE_CENTRE_XY_M, TABLE_TOP_Z_M - h / 2],
            rgba=[0.3, 0.45, 0.6, 1],
            **env,
        )

        T = self.world_from_subject
        subject = world.add_body(name="subject", mocap=True, pos=T[:3, 3], quat=_quat(T[:3, :3]))
        skin = [0.87, 0.72, 0.62, 1.0]
        torso = self.body.torso
        subject.add_geom(
            name="torso",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            size=list(torso.semi_axes),
            pos=list(torso.centre),
            rgba=skin,
            **env,
        )
        vertices, faces = self.neck.mesh()
        spec.add_mesh(name="neck_mesh", uservert=vertices.ravel().tolist(), userface=faces.ravel().tolist())
        subject.add_geom(name="neck", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="neck_mesh", rgba=skin, **env)
        head = self.body.head
        turn = self.placement.head_turn_rad * (1.0 if self.subject.scanned_side == "right" else -1.0)
        pivot = np.array([self.body.neck_length_m, 0.0, 0.0])  # the head turns about the neck axis
        R_head = rot_x(turn)
        subject.add_geom(
            name="head",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            size=list(head.semi_axes),
            pos=(pivot + R_head @ (np.array(head.centre) - pivot)).tolist(),
            quat=_quat(R_head),
            rgba=skin,
            **env,
        )
        return spec

    def _ids(self) -> None:
        m = self.model
        self.probe_body = m.body(PROBE_LINK).id
        self.mount_body = m.body(TOOL_MOUNT_LINK).id
        self.face_site = m.site("probe_face").id
        self.qpos_adr = _consecutive([m.jnt_qposadr[m.joint(j).id] for j in PANDA_JOINTS])
        self.dof_adr = _consecutive([m.jnt_dofadr[m.joint(j).id] for j in PANDA_JOINTS])
        self.torque_limit = m.actuator_ctrlrange[:, 1].copy()
        self._other_names = {m.geom(name).id: name for name in (*SUBJECT_PARTS, "table")}
        self._robot_geoms = {g for g in range(m.ngeom) if m.geom_contype[g] == ROBOT_GROUP}
        self._probe_geoms = [g for g in sorted(self._robot_geoms) if m.geom_bodyid[g] == self.probe_body]
        self._neck_geom = m.geom("neck").id
        self._neck_rest_offset = m.geom_pos[self._neck_geom].copy()  # the mesh's centre, subject frame

    # ----------------------------------------------------------------- stepping
    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Put the robot at joint positions ``q`` (rad), velocities ``dq`` (rad/s), time 0."""
        mujoco.mj_resetData(self.model, self.data)
        self._move_subject(self.data.time)
        self.data.qpos[self.qpos_adr] = q
        self.data.qvel[self.dof_adr] = 0.0 if dq is None else dq
        mujoco.mj_forward(self.model, self.data)
        self._buffer[WRENCH : WRENCH + 6] = 0.0  # no reading yet
        self._update_state()

    def step(self, tau: np.ndarray) -> None:
        """Advance 1 ms applying joint torques ``tau`` (N·m; MuJoCo clamps them to the drives'
        effort limits, the motors' ``ctrlrange``)."""
        d, buffer, tissue, neck = self.data, self._buffer, self.tissue, self.neck
        buffer[TAU : TAU + 7] = tau
        buffer[HAND : HAND + 6] = self.hand_wrench
        self.ft_sensor.rng.standard_normal(out=buffer[DRAWS : DRAWS + 12])
        self._move_subject(d.time + TIMESTEP_S)
        result = np.zeros(tissue.result_size)
        touching = _physics_step(
            native.FUNCTIONS,
            self.model._address,
            d._address,
            self._fields,
            self._step_ids,
            buffer,
            self.ft_sensor.state,
            buffer[DRAWS : DRAWS + 12],
            self.contact.force_on_probe_world,
            self.contact.torque_on_probe_world,
            result,
            neck.world_from_subject,
            *neck.kernel_args,
            tissue.elements_local,
            tissue.kernel_params,
        )
        self._stepped(result, touching)

    @property
    def wrench_reading(self) -> np.ndarray:
        """The F/T driver's last reading (probe frame, at the face; N, N·m): a copy."""
        return self._buffer[WRENCH : WRENCH + 6].copy()

    def buffer_torques(self) -> np.ndarray:
        """The joint torques the last step applied (N·m): a copy."""
        return self._buffer[TAU : TAU + 7].copy()

    def _stepped(self, result: np.ndarray, touching: bool) -> None:
        """After a step: the contact (``result``: the tissue model's) and the robot's contacts."""
        self.contact = self.tissue.state(result) if touching else self.tissue.no_contact
        self.robot_contacts = self._robot_contacts()

    # ------------------------------------------------------------ compiled runs of steps
    def run_arrays(self, n: int) -> list[np.ndarray]:
        """The arrays of the scene's rows of the address table of a run of up to ``n`` compiled
        steps (``S_*`` order; :func:`step_from_table`): the same objects from run to run unless
        a run is longer than any before (:class:`native.CachedAddressTable`). It draws the run's
        F/T noise ahead; the run ends with :meth:`end_run`."""
        self._buffer[HAND : HAND + 6] = self.hand_wrench
        if len(self._run_draws) < n:
            self._run_draws = np.empty((n, 12))
            self._run_results = np.empty((n + 1, self.tissue.result_size))  # the kernel writes each row whole
        rng = self.ft_sensor.rng
        self._run_rng_state = rng.bit_generator.state
        self._run_length = n
        rng.standard_normal(out=self._run_draws[:n])
        c = self.contact
        self._run_results[0, :3], self._run_results[0, 3:6] = c.force_on_probe_world, c.torque_on_probe_world
        self._run_neck_size[:] = self.neck.kernel_args[2], self.neck.kernel_args[3]
        return [
            native.FUNCTIONS,
            self._fields,
            self._step_ids,
            self._buffer,
            self.ft_sensor.state,
            self._run_draws,
            self._run_results,
            self.neck.world_from_subject,
            self.neck.kernel_args[0],
            self.neck.kernel_args[1],
            self._run_neck_size,
            self.tissue.elements_local,
            self.tissue.kernel_params,
            self.data.qpos,
            self.data.qvel,
            self._motion,
            self.world_from_subject,
            self.data.mocap_pos,
        ]

    def end_run(self, steps: int, touching: bool) -> None:
        """The run took ``steps`` steps, the last of them ending with the probe on the skin or
        not (``touching``): the contact and the robot's contacts as after :meth:`step` (the
        contact a copy: the next run reuses its rows); the F/T noise stream continues after
        their draws, as had each been drawn by :meth:`step`; ``hand_wrench`` is the one the
        last step applied."""
        if not 0 <= steps <= self._run_length:
            raise RuntimeError(f"end_run: {steps} steps of a run of {self._run_length} (run_arrays first)")
        if steps > 0:
            self._stepped(self._run_results[steps].copy(), touching)
        self.hand_wrench = self._buffer[HAND : HAND + 6].copy()
        if steps < self._run_length:
            rng = self.ft_sensor.rng
            rng.bit_generator.state = self._run_rng_state
            rng.standard_normal((steps, 12))
        self._run_length = 0

    def perturb(
        self,
        displacement: Callable[[float], np.ndarray] | None = None,
        breathing_gain: Callable[[float], float] | None = None,
        head_rise: tuple[float, float] | None = None,
        neck_only: bool = False,
    ) -> None:
        """Fault injection, a sudden movement of the subject (the reliability campaign's subject
        faults): ``displacement(t)`` moves the whole body by that much (world, m) beside its
        breathing, or with ``neck_only`` the neck alone (its surface, the anatomy under it and
        its collision mesh) while the torso and head stay, as in a swallow; ``breathing_gain(t)``
        scales the breathing amplitude; ``head_rise = (at_s, speed_m_s)`` moves the head from
        ``at_s`` straight toward the robot's link 7 (where it is then) until it touches the
        robot, and leaves it there. A head turn is the anatomy's
        (:meth:`ultradp.sim.anatomy.AnatomyMotion.add_turn`)."""
        self._displacement, self._breathing_gain = displacement, breathing_gain
        self._displace_neck_only = neck_only
        self._head_rise = None if head_rise is None else {"at_s": head_rise[0], "speed_m_s": head_rise[1]}

    def perturbation_onset(self) -> float:
        """The start (sim s) of the first step that a perturbation (:meth:`perturb`) may move
        otherwise than the subject's breathing: a displacement or breathing gain of
        :mod:`ultradp.faults` or the reliability campaign says when it begins (``at_s``), any
        other from the start; ∞ without any. A step reads the perturbation at its end and a
        displacement's rate a step later, hence two steps before ``at_s``. Compiled runs of steps
        end there (docs/control.md, "Compiled steps")."""
        onsets = [getattr(f, "at_s", -math.inf) for f in (self._displacement, self._breathing_gain) if f is not None]
        if self._head_rise is not None:
            onsets.append(self._head_rise["at_s"])
        return min(onsets, default=math.inf) - 2 * TIMESTEP_S

    def _move_subject(self, t: float) -> None:
        """The subject as it lies at time ``t`` (s). Breathing: the body rises and falls along its
        anterior axis (subject +z), d(t) = A sin(2π f t + φ), φ drawn from the trial's seed; plus
        an injected perturbation."""
        motion = self._motion
        if self._head_rise is not None:
            self._raise_head(t)
        if self._displacement is None and self._breathing_gain is None:  # as in a compiled run
            neck, mocap = self.neck.world_from_subject, self.data.mocap_pos[0]
            breathe(motion, t, self.world_from_subject, neck, mocap, self.skin_velocity)
            return
        rise = rate = 0.0
        if motion[M_BREATHES]:
            rise, rate = breathing_offset(motion, t, self._breathing_gain(t) if self._breathing_gain else 1.0)
        (rx, ry, rz), (ax, ay, az) = motion[M_REST : M_REST + 3], motion[M_ANTERIOR : M_ANTERIOR + 3]
        position = (rx + rise * ax, ry + rise * ay, rz + rise * az)
        velocity = (rate * ax, rate * ay, rate * az)
        neck_position = position
        if self._displacement is not None:
            now, soon = self._displacement(t), self._displacement(t + TIMESTEP_S)
            neck_position = tuple(p + d for p, d in zip(position, now, strict=True))
            velocity = tuple(v + (b - a) / TIMESTEP_S for v, a, b in zip(velocity, now, soon, strict=True))
            if self._displace_neck_only:  # the neck's mesh slides on the subject's body, which stays
                self.model.geom_pos[self._neck_geom] = self._neck_rest_offset + self._rest_pose[:3, :3].T @ now
            else:
                position = neck_position
        self.world_from_subject[:3, 3] = position
        self.neck.world_from_subject[:3, 3] = neck_position
        self.data.mocap_pos[0] = position
        self.skin_velocity[:] = velocity

    def _raise_head(self, t: float) -> None:
        rise = self._head_rise
        if t < rise["at_s"]:
            return
        head = self.model.geom("head").id
        if "start" not in rise:  # aim at link 7 as it is at the fault's onset (subject frame)
            T = self.world_from_subject
            link = T[:3, :3].T @ (self.data.xpos[self.model.body("panda_link7").id] - T[:3, 3])
            rise["start"] = self.model.geom_pos[head].copy()
            rise["distance_m"] = float(np.linalg.norm(link - rise["start"]))
            rise["direction"] = (link - rise["start"]) / rise["distance_m"]
        if any(c.other == "head" for c in self.robot_contacts):
            rise["distance_m"] = 0.0  # they met: the head stays where it is
        if rise["distance_m"] > 0.0:
            travel = min(rise["speed_m_s"] * (t - rise["at_s"]), rise["distance_m"])
            self.model.geom_pos[head] = rise["start"] + rise["direction"] * travel

    def _update_state(self) -> None:
        m, d = self.model, self.data
        vel = self._face_velocity
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self.face_site, vel, 0)
        self.contact = self.tissue.evaluate(
            d.site_xpos[self.face_site], d.site_xmat[self.face_site].reshape(3, 3), vel[3:], vel[:3], self.skin_velocity
        )
        self.robot_contacts = self._robot_contacts()

    def _robot_contacts(self) -> list[RobotContact]:
        m, d = self.model, self.data
        found = []
        for i in range(d.ncon):
            con = d.contact[i]
            pair = (int(con.geom1), int(con.geom2))
            for robot, other in (pair, pair[::-1]):
                if robot in self._robot_geoms and other in self._other_names:
                    link = m.body(m.geom_bodyid[robot]).name
                    found.append(RobotContact(link, self._other_names[other], float(-con.dist), tuple(con.pos)))
        return found

    # ----------------------------------------------------------------- readings
    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    def joint_state(self) -> JointState:
        d = self.data
        return JointState(d.qpos[self.qpos_adr].copy(), d.qvel[self.dof_adr].copy(), d.actuator_force.copy())

    def probe_clearance_m(self, part: str, within_m: float = 0.05) -> float:
        """The least distance (m) from the probe's housing (its collision geometry, which starts
        ``TOOL.nose_length_m`` above the face) to a body part (``"torso"``, ``"head"``, ``"neck"``)
        at the current state; ``within_m`` when farther; negative while they overlap."""
        m, d, other = self.model, self.data, self.model.geom(part).id
        return min(float(mujoco.mj_geomDistance(m, d, g, other, within_m, None)) for g in self._probe_geoms)

    def probe_transform(self) -> np.ndarray:
        """True world pose of the probe face (4×4)."""
        d = self.data
        return transform(d.site_xmat[self.face_site].reshape(3, 3).copy(), d.site_xpos[self.face_site].copy())

    def mount_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tool mount's centre of mass (world, m), rotation, and velocity [v; ω] (world)."""
        m, d = self.model, self.data
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, self.mount_body, vel, 0)
        return d.xipos[self.mount_body].copy(), d.xmat[self.mount_body].reshape(3, 3).copy(), np.r_[vel[3:], vel[:3]]

    def probe_pose(self) -> np.ndarray:
        """The 9-D probe pose (docs/control.md): position (m) and 6-D rotation, world."""
        return pose9_from_transform(self.probe_transform())

    def render_camera(self) -> CameraFrame:
        """The wrist camera's masked RGB-D frame at the current state."""
        return self.camera.render(self.data)

    def true_contact_force_n(self) -> float:
        """The simulator's true normal contact force F_z (N), for safety judgements in tests."""
        return float(self.contact.wrench_probe[2])

    def probe_pose_over_artery(
        self, s_m: float, indentation_m: float = 0.0, lateral_m: float = 0.0, roll_rad: float = 0.0
    ) -> np.ndarray:
        """A transverse probe pose (4×4, world; the oracle's, for experts and tests) on the skin
        above the CCA's centreline at ``s_m`` along it (rest anatomy, no head motion), moved
        ``lateral_m`` along the probe's +y, ``indentation_m`` into the skin."""
        a = self.anatomy
        centre = a.cca_start + a.cca_dir * s_m
        world = self.world_from_subject[:3, :3] @ centre + self.world_from_subject[:3, 3]
        skin, _, _ = self.neck.nearest(world[None])
        q = np.linalg.inv(self.world_from_subject) @ np.r_[skin[0], 1.0]
        pose = self.neck.probe_pose(q[0], math.atan2(q[1], q[2]), indentation_m, roll_rad=roll_rad)
        pose[:3, 3] += pose[:3, 1] * lateral_m
        return pose

    def render_ultrasound(self) -> tuple[np.ndarray, np.ndarray]:
        """The B-mode image (uint8) at the current state, and its tissue map (int8 labels)."""
        cfg = self.config.ultrasound
        labels = np.empty((cfg.height_px, cfg.width_px), dtype=np.int8)
        image = self.ultrasound.render(self.probe_transform(), self.contact, self.time, labels)
        return image, labels

    def ground_truth(self, labels: np.ndarray) -> FrameTruth:
        """What a judge knows about the current frame (docs/evaluation.md); ``labels`` from
        :meth:`render_ultrasound`."""
        return frame_truth(
            self.anatomy,
            self.motion,
            self.neck,
            self.probe_transform(),
            self.contact,
            self.time,
            labels,
            self.config.ultrasound,
        )

    def body_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The subject's torso, neck and head and the table as triangle meshes in world, as
        simulated now: name → (vertices N × 3 (m), faces M × 3). What the 3D view draws."""
        m, d = self.model, self.data
        vertices, faces = self.neck.mesh()
        T = self.neck.world_from_subject
        meshes = {"neck": ((T[:3, :3] @ vertices.T).T + T[:3, 3], faces)}
        sphere, sphere_faces = _unit_mesh("sphere")
        cube, cube_faces = _unit_mesh("cube")
        for name in ("torso", "head", "table"):
            g = m.geom(name).id
            local = (sphere if name != "table" else cube) * m.geom_size[g]
            R, p = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
            meshes[name] = ((R @ local.T).T + p, sphere_faces if name != "table" else cube_faces)
        return meshes

    def close(self) -> None:
        self.camera.close()


def _unit_mesh(kind: str, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere (radius 1, ``n`` segments) or cube (half-size 1) as a triangle mesh."""
    if kind == "cube":
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        return corners, np.array([t for a, b, c, e in quads for t in ((a, b, c), (a, c, e))])
    theta, phi = np.meshgrid(np.linspace(0, np.pi, n // 2 + 1), np.linspace(0, 2 * np.pi, n, endpoint=False))
    vertices = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    rows, cols = n, n // 2 + 1
    index = np.arange(rows * cols).reshape(rows, cols)
    a, b = index[:, :-1], index[:, 1:]
    c, e = np.roll(a, -1, axis=0), np.roll(b, -1, axis=0)
    faces = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, c], -1).reshape(-1, 3)])
    return vertices.reshape(-1, 3), faces
