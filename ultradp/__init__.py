"""UltraDP: autonomous robotic carotid ultrasound with a force-aware diffusion policy."""

import os

# MuJoCo picks its OpenGL backend at import; headless EGL unless the user chose another.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
