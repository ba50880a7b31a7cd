"""The robot description shared by the simulator (MuJoCo) and the controller (Pinocchio).

Both load the same URDF: example-robot-data's Franka Panda with its hand removed and, on the
flange (``panda_link8``), the scanning tool:

``panda_link8`` → ``tool_mount`` (adapter plate and camera bracket, rotated −45° about z as
Franka's hand is) → ``ft_sensor`` (an ATI Mini40-like F/T sensor; its measurement frame is
the tool-side face) → ``probe`` (a linear ultrasound probe in its holder) → ``probe_face``.
The wrist camera (a RealSense D405-like unit) hangs on the bracket: ``wrist_camera_optical``
uses the ROS optical convention (+z forward, +x right, +y down in the image).

``probe_face`` is the ``probe`` frame (docs/control.md): origin at the centre of the
transducer face, +z along the beam into tissue, +y along the array, +x the elevation
direction. It is defined here once; both models read it from the URDF.
"""

from __future__ import annotations

import functools
import importlib.metadata
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ultradp.geometry import look_at_optical, rpy_from_matrix

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FLANGE_LINK = "panda_link8"
TOOL_MOUNT_LINK = "tool_mount"
FT_SENSOR_LINK = "ft_sensor"
PROBE_LINK = "probe"
PROBE_FACE_FRAME = "probe_face"
CAMERA_FRAME = "wrist_camera_optical"
CAMERA_LINK = "wrist_camera"

# Reflected rotor inertia of the Panda's drives (kg·m²), as MuJoCo Menagerie models it. Both
# MuJoCo and Pinocchio get the same value so that their mass matrices agree.
JOINT_ARMATURE = 0.1


@dataclass(frozen=True)
class ToolGeometry:
    """Dimensions (m) and masses (kg) of the scanning tool on the flange."""

    mount_thickness_m: float = 0.010
    mount_mass_kg: float = 0.10
    ft_thickness_m: float = 0.0122  # ATI Mini40: Ø40 mm × 12.2 mm, 50 g
    ft_radius_m: float = 0.020
    ft_mass_kg: float = 0.050
    probe_length_m: float = 0.140  # sensor face to transducer face
    probe_mass_kg: float = 0.250  # probe and holder, carried by the F/T sensor
    face_length_m: float = 0.038  # along the array (+y)
    face_width_m: float = 0.010  # elevation (+x)
    housing_width_m: float = 0.046
    housing_depth_m: float = 0.022
    # The lowest part of the probe (its nose) is left to the tissue model; MuJoCo's collision
    # geometry of the probe starts this far above the face.
    nose_length_m: float = 0.018
    camera_offset_m: tuple[float, float, float] = (0.065, 0.0, 0.030)  # in tool_mount
    camera_mass_kg: float = 0.060
    camera_size_m: tuple[float, float, float] = (0.042, 0.042, 0.023)


TOOL = ToolGeometry()


def panda_description_dir() -> Path:
    """The installed example-robot-data ``panda_description`` folder."""
    dist = importlib.metadata.distribution("example-robot-data")
    path = Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/panda_description"))
    if not (path / "urdf" / "panda.urdf").is_file():
        raise FileNotFoundError(f"example-robot-data's panda URDF not found under {path}")
    return path


def _box_inertia(mass: float, size: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, z = size
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def _inertial(mass: float, com: tuple[float, float, float], size: tuple[float, float, float]) -> str:
    ixx, iyy, izz = _box_inertia(mass, size)
    return (
        f'<inertial><origin xyz="{com[0]} {com[1]} {com[2]}" rpy="0 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx:.6e}" iyy="{iyy:.6e}" izz="{izz:.6e}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _fixed_joint(name: str, parent: str, child: str, xyz, rpy=(0.0, 0.0, 0.0)) -> str:
    return (
        f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g}" '
        f'rpy="{rpy[0]:.12g} {rpy[1]:.12g} {rpy[2]:.12g}"/></joint>'
    )


def camera_pose_in_mount(tool: ToolGeometry = TOOL) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation of the camera's optical frame in ``tool_mount``.

    The camera looks at the centre of the probe face; image +x is along the probe's +y."""
    eye = np.asarray(tool.camera_offset_m, dtype=float)
    target = np.array([0.0, 0.0, tool.mount_thickness_m + tool.ft_thickness_m + tool.probe_length_m])
    return eye, look_at_optical(eye, target, right=np.array([0.0, 1.0, 0.0]))


def _tool_urdf(tool: ToolGeometry) -> str:
    probe_size = (tool.housing_depth_m, tool.housing_width_m, tool.probe_length_m)
    housing_len = tool.probe_length_m - tool.nose_length_m
    cam_xyz, cam_R = camera_pose_in_mount(tool)
    return "\n".join(
        [
            _fixed_joint("tool_mount_joint", FLANGE_LINK, TOOL_MOUNT_LINK, (0, 0, 0), (0, 0, -np.pi / 4)),
            f'<link name="{TOOL_MOUNT_LINK}">'
            + _inertial(tool.mount_mass_kg, (0.02, 0, tool.mount_thickness_m / 2), (0.09, 0.05, tool.mount_thickness_m))
            + f'<collision><origin xyz="0.02 0 {tool.mount_thickness_m / 2}"/><geometry>'
            f'<box size="0.09 0.05 {tool.mount_thickness_m}"/></geometry></collision></link>',
            _fixed_joint("ft_sensor_joint", TOOL_MOUNT_LINK, FT_SENSOR_LINK, (0, 0, tool.mount_thickness_m)),
            f'<link name="{FT_SENSOR_LINK}">'
            + _inertial(tool.ft_mass_kg, (0, 0, tool.ft_thickness_m / 2), (0.04, 0.04, tool.ft_thickness_m))
            + f'<collision><origin xyz="0 0 {tool.ft_thickness_m / 2}"/><geometry>'
            f'<cylinder radius="{tool.ft_radius_m}" length="{tool.ft_thickness_m}"/></geometry></collision></link>',
            _fixed_joint("probe_joint", FT_SENSOR_LINK, PROBE_LINK, (0, 0, tool.ft_thickness_m)),
            f'<link name="{PROBE_LINK}">'
            + _inertial(tool.probe_mass_kg, (0, 0, 0.45 * tool.probe_length_m), probe_size)
            + f'<collision><origin xyz="0 0 {housing_len / 2}"/><geometry><box size="{tool.housing_depth_m} '
            f'{tool.housing_width_m} {housing_len}"/></geometry></collision></link>',
            _fixed_joint("probe_face_joint", PROBE_LINK, PROBE_FACE_FRAME, (0, 0, tool.probe_length_m)),
            f'<link name="{PROBE_FACE_FRAME}"/>',
            _fixed_joint("wrist_camera_joint", TOOL_MOUNT_LINK, CAMERA_LINK, tuple(cam_xyz), rpy_from_matrix(cam_R)),
            f'<link name="{CAMERA_LINK}">'
            + _inertial(tool.camera_mass_kg, (0, 0, 0), tool.camera_size_m)
            + f'<collision><geometry><box size="{tool.camera_size_m[0]} {tool.camera_size_m[1]} '
            f'{tool.camera_size_m[2]}"/></geometry></collision></link>',
            _fixed_joint("wrist_camera_optical_joint", CAMERA_LINK, CAMERA_FRAME, (0, 0, 0)),
            f'<link name="{CAMERA_FRAME}"/>',
        ]
    )


@functools.cache
def scanning_robot_urdf(tool: ToolGeometry = TOOL) -> str:
    """The Panda URDF with the hand replaced by the scanning tool; mesh paths are absolute."""
    root = panda_description_dir()
    text = (root / "urdf" / "panda.urdf").read_text()
    text = text.replace("package://example-robot-data/robots/panda_description/", f"{root}/")
    cut = text.index('<joint name="panda_hand_joint"')
    return text[:cut] + _tool_urdf(tool) + "\n</robot>\n"
