"""Shared fixtures. ``ultradp`` is imported first: it selects MuJoCo's headless EGL backend."""

import ultradp  # noqa: F401  (must precede mujoco)

# isort: split
import numpy as np
import pytest

from ultradp.control.robot_model import RobotModel
from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.sensors import ForceTorqueConfig
from ultradp.sim.subject import Subject, load_subject


@pytest.fixture(scope="session")
def subject() -> Subject:
    return load_subject("default")


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return RobotModel()


@pytest.fixture
def ideal_scene(subject: Subject) -> Scene:
    """The default subject's scene with a noiseless F/T sensor."""
    scene = Scene(subject, seed=0, config=SceneConfig(force_torque=ForceTorqueConfig.ideal()))
    yield scene
    scene.close()


def place_probe(scene: Scene, robot: RobotModel, height_m: float, indentation_m: float, roll_rad: float = 0.0):
    """Put the robot (by IK) where the probe face sits on the scan line at ``height_m``,
    ``indentation_m`` into the skin, rolled by ``roll_rad``; returns the target pose."""
    target = scene.neck.probe_pose(height_m, scene.scan_line_angle_rad, indentation_m, roll_rad=roll_rad)
    scene.reset(robot.inverse_kinematics(target).q)
    np.testing.assert_allclose(scene.probe_transform(), target, atol=1e-4)
    return target
