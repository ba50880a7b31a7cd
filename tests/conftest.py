"""Shared fixtures. ``ultradp`` is imported first: it selects MuJoCo's headless EGL backend.
Then diffusers (and with it torch's compiler stack, triton included), before any test creates an
EGL context: importing triton after one segfaults (decision 29), and tests that run commands in
process (tests/test_cli.py) would otherwise import it late when run on their own."""

import ultradp  # noqa: F401  (must precede mujoco)

# isort: split
import diffusers  # noqa: F401  (before any EGL context; see the docstring)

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


# The conditions every control test runs under (issue: "all with F/T noise and bias on,
# breathing on, and the controller's model given a 10 % probe-mass error").
HARSH = {"controller_probe_mass_scale": 1.1, "render_camera": False}


def harsh_env(subject: Subject, **config):
    """A scan environment under HARSH conditions (noise, bias and breathing are the defaults)."""
    from ultradp.sim.env import EnvConfig, ScanEnv

    cfg = EnvConfig.from_dict({**HARSH, **config})
    assert cfg.scene.force_torque.force_noise_n > 0 and cfg.scene.force_torque.force_bias_n > 0
    assert cfg.scene.breathing and subject.breathing_amplitude_m > 0
    return ScanEnv(subject, cfg)


def hold_chunk(env, force_n: float, translation=(0.0, 0.0, 0.0)):
    """A chunk that requests ``force_n`` and moves by ``translation`` (probe frame) per action."""
    from ultradp.policies.base import constant_chunk

    return constant_chunk(env.config.horizon, np.asarray(translation, dtype=float), force_n)


def run_for(env, seconds: float, chunk=None, record=None):
    """Step ``seconds`` of simulated time, submitting ``chunk`` whenever the last one is spent
    (or refused), as the scan loop asks its policy; returns the controller traces."""
    traces = []
    for _ in range(int(round(seconds / 0.1))):
        if chunk is not None and env.actions_left == 0:
            env.submit(chunk)
        env.step()
        traces.append(env.drain_traces())
        if record is not None:
            record.append(env.observe())
        if env.done:
            break
    return {name: np.concatenate([t[name] for t in traces]) for name in traces[0]}


@pytest.fixture(scope="session")
def postgres():
    """A PostgreSQL server for the session (reliability/postgres.py)."""
    from reliability.postgres import PostgresServer

    try:
        server = PostgresServer()
    except RuntimeError as error:
        pytest.fail(str(error))
    yield server
    server.stop()
