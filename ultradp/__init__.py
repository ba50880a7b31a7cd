"""UltraDP: autonomous robotic carotid ultrasound with a force-aware diffusion policy."""

import hashlib
import os
import shutil
import sys
import time
from pathlib import Path

# MuJoCo picks its OpenGL backend at import; headless EGL unless the user chose another.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Mesa's software rasteriser (llvmpipe) would start a thread per core for each 128×128 wrist
# frame; beside other busy processes they contend like oversized torch teams (docs/policy.md,
# "Threads"). One thread: the same frame idle, 1.5× faster beside a 2-worker evaluation.
os.environ.setdefault("LP_NUM_THREADS", "1")

__version__ = "0.1.0"

# The modules whose source numba's machine code is built from (decision 73): those with compiled
# code and the ultradp modules they import constants from.
COMPILED_SOURCES = (
    "control/actions.py",
    "control/controller.py",
    "control/robot_model.py",
    "control/safety.py",
    "documents.py",
    "geometry.py",
    "robot_description.py",
    "sim/anatomy.py",
    "sim/body.py",
    "sim/env.py",
    "sim/hand.py",
    "sim/kinematics.py",
    "sim/native.py",
    "sim/scene.py",
    "sim/sensors.py",
    "sim/subject.py",
    "sim/tissue.py",
    "sim/truth.py",
    "sim/ultrasound.py",
)


STALE_CACHE_S = 86400.0  # another digest's folder untouched this long is removed


def sources_sha256(names: tuple[str, ...], package: Path = Path(__file__).resolve().parent) -> str:
    """The sha256 of the named sources of ``package``, each by its relative path and bytes: a
    module, or a folder for every ``.py`` file below it (in sorted order)."""
    digest = hashlib.sha256()
    for name in names:
        path = package / name
        for source in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            digest.update(source.relative_to(package).as_posix().encode() + b"\0" + source.read_bytes())
    return digest.hexdigest()


def numba_cache_dir(package: Path = Path(__file__).resolve().parent) -> Path:
    """Where numba keeps this source's machine code: a folder named by the digest of every
    module in ``COMPILED_SOURCES``. Numba checks a cached function only against the file that
    defines it, while the compiled 1 kHz steps inline offsets and sizes from other modules and
    write MjData through raw addresses (``ultradp.sim.native``): machine code cached before one
    of those modules changed would write at the old offsets. Under the package's
    ``__pycache__`` where it is writable, else the user's cache; the folder's time is renewed at
    each import, and other digests' folders not imported for a day are removed. The digest is
    taken at import: a process that runs on while those modules are edited keeps its folder."""
    root = package / "__pycache__"
    if not os.access(root if root.exists() else package, os.W_OK):
        root = Path(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")) / "ultradp"
    current = root / f"numba-{sources_sha256(COMPILED_SOURCES, package)[:16]}"
    try:
        current.mkdir(parents=True, exist_ok=True)
        os.utime(current)  # in use: numba writes one level below, which leaves this folder's time alone
    except OSError:
        return current  # numba finds a writable place of its own
    for stale in root.glob("numba-*"):
        try:
            if stale != current and time.time() - stale.stat().st_mtime > STALE_CACHE_S:
                shutil.rmtree(stale, ignore_errors=True)
        except OSError:
            pass
    return current


# Ours unless the user chose a folder: a process of another checkout, or of this one since edited,
# inherits the variable and is keyed again by its own sources.
if os.environ.get("NUMBA_CACHE_DIR", "") == os.environ.get("ULTRADP_NUMBA_CACHE_DIR", ""):
    os.environ["NUMBA_CACHE_DIR"] = os.environ["ULTRADP_NUMBA_CACHE_DIR"] = str(numba_cache_dir())
    if "numba" in sys.modules:  # imported first: it read its settings already
        sys.modules["numba"].core.config.reload_config()
