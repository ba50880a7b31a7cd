"""UltraDP: autonomous robotic carotid ultrasound with a force-aware diffusion policy."""

import os

# MuJoCo picks its OpenGL backend at import; headless EGL unless the user chose another.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Mesa's software rasteriser (llvmpipe) would start a thread per core for each 128×128 wrist
# frame; beside other busy processes they contend like oversized torch teams (docs/policy.md,
# "Threads"). One thread: the same frame idle, 1.5× faster beside a 2-worker evaluation.
os.environ.setdefault("LP_NUM_THREADS", "1")

__version__ = "0.1.0"
