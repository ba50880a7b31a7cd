"""Simulated sensors: the F/T sensor with its driver, and the wrist RGB-D camera.

The F/T sensor sits between the tool mount and the probe. Its driver removes the probe's
gravity and inertia (known mass, centre of mass and inertia; the probe's acceleration from
the robot's kinematics) and reports the contact wrench ``w`` (docs/control.md): the wrench
the probe exerts on the subject, in the probe frame, at the face centre (N, N·m). The
reading carries Gaussian noise, a residual bias drawn per scene and a random-walk drift.

The camera renders RGB and depth (z-depth, m) offscreen with EGL; the paper's depth mask
keeps only pixels in the near range, removing the table and the background.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Annotated

import mujoco
import numba
import numpy as np

from ultradp.documents import StrictModel, bounded
from ultradp.robot_description import TOOL


class ForceTorqueConfig(StrictModel):
    """Noise model of the F/T reading (per axis, standard deviations)."""

    force_noise_n: Annotated[float, bounded(0.0, 1.0, "N", "white noise")] = 0.03
    torque_noise_nm: Annotated[float, bounded(0.0, 0.05, "N·m", "white noise")] = 0.0008
    force_bias_n: Annotated[float, bounded(0.0, 1.0, "N", "residual bias after tare, drawn per scene")] = 0.05
    torque_bias_nm: Annotated[float, bounded(0.0, 0.05, "N·m", "residual bias after tare")] = 0.001
    force_drift_n_per_sqrt_s: Annotated[float, bounded(0.0, 0.5, "N/√s", "random-walk drift")] = 0.004
    torque_drift_nm_per_sqrt_s: Annotated[float, bounded(0.0, 0.01, "N·m/√s", "random-walk drift")] = 0.0001

    @classmethod
    def ideal(cls) -> ForceTorqueConfig:
        """No noise, bias or drift."""
        return cls(
            force_noise_n=0,
            torque_noise_nm=0,
            force_bias_n=0,
            torque_bias_nm=0,
            force_drift_n_per_sqrt_s=0,
            torque_drift_nm_per_sqrt_s=0,
        )


# Where the sensor's numbers start in ForceTorqueSensor.state (six per axis: bias, drift, random-walk
# and noise scales; three: the probe's principal inertia, the face centre), for the compiled step.
FT_BIAS, FT_DRIFT, FT_WALK, FT_NOISE, FT_INERTIA, FT_FACE, FT_MASS, FT_STATE_SIZE = 0, 6, 12, 18, 24, 27, 30, 31


class ForceTorqueSensor:
    """The F/T sensor and its driver, reading MuJoCo's force/torque sensors at the probe.

    Its numbers live in :attr:`state` (bias, drift, random-walk and noise scales per axis, the
    probe's principal inertia, the face centre in the sensor frame, the probe's mass); the
    scene's compiled step reads a wrench with :func:`read_wrench` every 1 kHz step."""

    def __init__(self, model: mujoco.MjModel, probe_body: int, config: ForceTorqueConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.force_adr = int(model.sensor_adr[model.sensor("ft_force").id])
        self.torque_adr = int(model.sensor_adr[model.sensor("ft_torque").id])
        self.state = np.zeros(FT_STATE_SIZE)
        scale = np.array([config.force_bias_n] * 3 + [config.torque_bias_nm] * 3)
        self.state[FT_BIAS : FT_BIAS + 6] = rng.normal(0.0, 1.0, 6) * scale  # drawn per scene
        walk = [config.force_drift_n_per_sqrt_s] * 3 + [config.torque_drift_nm_per_sqrt_s] * 3
        self.state[FT_WALK : FT_WALK + 6] = walk
        self.state[FT_NOISE : FT_NOISE + 6] = [config.force_noise_n] * 3 + [config.torque_noise_nm] * 3
        self.state[FT_INERTIA : FT_INERTIA + 3] = model.body_inertia[probe_body]  # principal moments (kg·m²)
        self.state[FT_FACE : FT_FACE + 3] = [0.0, 0.0, TOOL.probe_length_m]  # face centre, sensor frame
        self.state[FT_MASS] = model.body_subtreemass[probe_body]


@numba.njit(cache=True)
def read_wrench(
    state, dt, draws, sensordata, force_adr, torque_adr, xmat, ximat, xipos, xpos, acc, vel, out
):  # pragma: no cover - compiled
    """One 1 kHz reading into ``out`` (probe frame, at the face; N, N·m): the contact wrench
    (:func:`_compensate`, from MuJoCo's force and torque sensors and the probe body's pose
    ``xmat``, ``ximat``, ``xipos``, ``xpos``, acceleration ``acc`` and velocity ``vel``, both
    local) plus bias, the random-walk drift advanced by ``dt`` (s) and noise, from 12 standard
    normal ``draws``."""
    walk_step = state[FT_WALK : FT_WALK + 6] * math.sqrt(dt)
    error = _reading_error(
        state[FT_BIAS : FT_BIAS + 6], state[FT_DRIFT : FT_DRIFT + 6], walk_step, state[FT_NOISE : FT_NOISE + 6], draws
    )
    _compensate(
        sensordata[force_adr : force_adr + 3],
        sensordata[torque_adr : torque_adr + 3],
        xmat,
        ximat,
        xipos - xpos,
        acc,
        vel,
        state[FT_MASS],
        state[FT_INERTIA : FT_INERTIA + 3],
        state[FT_FACE : FT_FACE + 3],
        error,
        out,
    )


@numba.njit(cache=True)
def _reading_error(bias, drift, walk_step, noise, draws):  # pragma: no cover - compiled
    """Advance the random-walk drift in place; the reading's error: bias + drift + noise."""
    error = np.empty(6)
    for i in range(6):
        drift[i] += walk_step[i] * draws[i]
        error[i] = bias[i] + drift[i] + noise[i] * draws[6 + i]
    return error


@numba.njit(cache=True)
def _compensate(
    raw_force, raw_torque, xmat, ximat, com_world, acc, vel, mass, inertia, face, error, out
):  # pragma: no cover
    """The driver's arithmetic. MuJoCo's force and torque sensors give what the sensor exerts
    on the probe (in the sensor frame, about its origin); subtracting the probe's inertial
    wrench m(a − g), Iα + ω×Iω + c×m(a − g) leaves the contact wrench, moved to the face;
    ``error`` (the reading's bias, drift and noise) is added. ``acc`` and ``vel`` are the
    probe's, in its principal-inertia frame at its centre of mass (linear acceleration a − g)."""
    R = xmat.reshape(3, 3)
    Ri = ximat.reshape(3, 3)
    to_sensor = R.T @ Ri
    alpha, lin, omega = acc[:3], acc[3:], vel[:3]
    Iw = inertia * omega
    angular = inertia * alpha + np.cross(omega, Iw)
    inertial_force = to_sensor @ (mass * lin)
    com = R.T @ com_world
    inertial_torque = to_sensor @ angular + np.cross(com, inertial_force)
    force = raw_force - inertial_force
    torque = raw_torque - inertial_torque - np.cross(face, force)
    out[:3] = force + error[:3]
    out[3:] = torque + error[3:]


class CameraConfig(StrictModel):
    """The wrist RGB-D camera (a RealSense D405-like unit)."""

    width: Annotated[int, bounded(16, 640, "px", "image width")] = 128
    height: Annotated[int, bounded(16, 480, "px", "image height")] = 128
    fovy_deg: Annotated[float, bounded(20.0, 90.0, "°", "vertical field of view (D405 depth: 87° × 58°)")] = 58.0
    near_m: Annotated[float, bounded(0.0, 0.5, "m", "depth mask: nearest depth kept")] = 0.07
    # The face centre is 0.147 m away; the table lies beyond 0.185 m.
    far_m: Annotated[float, bounded(0.05, 1.0, "m", "depth mask: farthest depth kept")] = 0.18
    depth_noise_m: Annotated[float, bounded(0.0, 0.01, "m", "depth noise")] = 0.0002


@dataclass
class CameraFrame:
    """One wrist-camera frame: RGB (H×W×3, uint8), depth (H×W, m) and the depth mask."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray

    def masked_rgbd(self) -> np.ndarray:
        """The policy's 4-channel input (H×W×4, float32): RGB in [0, 1] and depth (m),
        zero outside the mask."""
        out = np.concatenate([self.rgb.astype(np.float32) / 255.0, self.depth[..., None].astype(np.float32)], axis=2)
        out[~self.mask] = 0.0
        return out


def _load_bundled_llvm_first() -> None:
    """Import Triton, if installed, before the process's first GL context. Mesa's software
    rasteriser (llvmpipe) loads the system's libLLVM with that context; Triton, which torch
    imports with torchvision (``torch._dynamo`` probes for it), carries its own LLVM, and loaded
    after Mesa's it binds to Mesa's symbols and crashes the process (SIGSEGV): a scan rendered
    and then a learned policy loaded, in one process, died so. Loaded first, each keeps its own."""
    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


class WristCamera:
    """Offscreen renderer of the wrist camera (EGL headless, created on first use) through
    MuJoCo's own rendering calls (``mjv_updateScene``, ``mjr_render``, ``mjr_readPixels``), so
    that one render gives both the colour and the depth buffer: ``mujoco.Renderer`` renders the
    scene a second time for depth (with its segmentation colours), which cost ≈ a third of a
    frame. The depth is that of the surfaces the colour image shows (docs/simulation.md)."""

    def __init__(self, model: mujoco.MjModel, camera: str, config: CameraConfig, rng: np.random.Generator):
        self.config = config
        self._model = model
        self._rng = rng
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = model.camera(camera).id
        if model.cam_projection[self._camera.fixedcamid] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
            raise ValueError(f"camera {camera!r} is orthographic; the depth conversion assumes a perspective camera")
        self._option = mujoco.MjvOption()
        self._viewport = mujoco.MjrRect(0, 0, config.width, config.height)
        self._gl: mujoco.GLContext | None = None
        self._context: mujoco.MjrContext | None = None
        self._scene: mujoco.MjvScene | None = None
        # Window depth (reversed z, 1 at the near plane, 0 at the far) → metric z-depth (m):
        # z = d / (w + c) from the perspective projection's near and far planes.
        extent = model.stat.extent
        near, far = np.float32(model.vis.map.znear * extent), np.float32(model.vis.map.zfar * extent)
        self._depth_c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        self._depth_d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))

    def _ensure(self) -> mujoco.MjvScene:
        if self._context is None:
            _load_bundled_llvm_first()
            gl = mujoco.GLContext(self.config.width, self.config.height)
            gl.make_current()
            try:
                context = mujoco.MjrContext(self._model, mujoco.mjtFontScale.mjFONTSCALE_150)
            except Exception:
                gl.free()
                raise
            self._gl, self._context = gl, context
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
            self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
            self._scene = mujoco.MjvScene(self._model, maxgeom=10000)
            # Shadows and reflections cost ≈20 ms a frame in software GL and a D405 needs neither.
            self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._gl.make_current()
        return self._scene

    def _render(self, data: mujoco.MjData, with_depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """One render at the current state: the colour image (H×W×3, uint8) and, if asked, the
        window depth (H×W, float32), both top row first (OpenGL's rows run bottom up)."""
        scene = self._ensure()
        mujoco.mjv_updateScene(self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
        mujoco.mjr_render(self._viewport, scene, self._context)
        shape = (self.config.height, self.config.width)
        rgb, window = np.empty((*shape, 3), np.uint8), np.empty(shape, np.float32) if with_depth else None
        mujoco.mjr_readPixels(rgb, window, self._viewport, self._context)
        return np.flipud(rgb).copy(), None if window is None else np.flipud(window)

    def render(self, data: mujoco.MjData) -> CameraFrame:
        """Render RGB and depth at the current state and apply the depth mask."""
        rgb, window = self._render(data, with_depth=True)
        depth = (self._depth_d / (window.astype(np.float64) + self._depth_c)).astype(np.float32)
        if self.config.depth_noise_m > 0:
            depth = depth + self._rng.normal(0.0, self.config.depth_noise_m, depth.shape).astype(np.float32)
        mask = (depth >= self.config.near_m) & (depth <= self.config.far_m)
        return CameraFrame(rgb=rgb, depth=np.where(mask, depth, 0.0).astype(np.float32), mask=mask)

    def segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """Geom id seen at each pixel (−1 for the background): a render whose colours are the
        scene's object ids (MuJoCo's segmentation flags)."""
        flags = self._ensure().flags
        saved = flags.copy()
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            rgb = self._render(data, with_depth=False)[0].astype(np.int64)
        finally:
            flags[:] = saved
        segid = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # 0: nothing, else 1 + the scene geom's index
        geoms = self._scene.geoms[: self._scene.ngeom]
        lookup = np.full(len(geoms) + 2, -1, np.int64)  # the last: any id past the scene's
        for g in geoms:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[g.segid + 1] = g.objid
        return lookup[np.minimum(segid, len(geoms) + 1)]

    def close(self) -> None:
        """Free the renderer's GL resources, its own GL context current while they go (the names
        of GL objects repeat from one context to the next)."""
        if self._context is not None:
            with self._gl.as_current():
                self._context.free()
            self._gl.free()
            self._context = self._gl = self._scene = None

    def __del__(self) -> None:
        self.close()
