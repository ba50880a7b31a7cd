"""B-mode simulator speed: frames per second on one core at 128×128 and 256×256, against an
earlier version measured in the same run.

Each frame includes the anatomy update (pulsation, head motion, the IJV's flattening from
the contact) and the tissue map; the probe sits on the default subject's CCA at 2.5 mm
indentation. A frame's time is the rendering thread's CPU time (``time.thread_time``), so
that time the shared machine gives to other processes does not count; the wall-clock figure
is printed beside it. The same measurement runs from a git worktree of ``--baseline``
(default: the last commit before the column-major kernels) in a process of its own, and the
ratio is reported; the rendering of the same scene's wrist camera (wall clock: Mesa may
rasterise in a thread of its own) is measured as well. Prints
a table and writes ``benchmarks/results/ultrasound_speed.json``.

    python benchmarks/ultrasound_speed.py [--frames 300] [--baseline REV] [--out PATH]
"""

from __future__ import annotations

import ultradp  # selects MuJoCo's headless EGL backend, so it must precede `import mujoco`

# isort: split
import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np
from results_file import ROOT, baseline_worktree, current_revision, tree_environment, write_results

RESULTS = Path(__file__).parent / "results" / "ultrasound_speed.json"
BASELINE = "90f3d6e"  # main before the column-major B-mode kernels (issue 31, item 2)


def _fps(size: int, frames: int) -> dict[str, float]:
    from ultradp.sim.scene import Scene, SceneConfig
    from ultradp.sim.subject import load_subject
    from ultradp.sim.ultrasound import UltrasoundConfig

    config = SceneConfig(ultrasound=UltrasoundConfig(width_px=size, height_px=size))
    scene = Scene(load_subject("default"), seed=0, config=config)
    pose = scene.probe_pose_over_artery(0.04, 0.0025)
    zero = np.zeros(3)
    contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero)
    labels = np.empty((size, size), np.int8)
    scene.ultrasound.render(pose, contact, 0.0, labels)  # loads the compiled kernel
    cpu, wall = [], []
    for block in range(5):
        t0, w0 = time.thread_time(), time.perf_counter()
        for k in range(frames // 5):
            scene.ultrasound.render(pose, contact, 0.01 * (block * frames + k), labels)
        cpu.append((frames // 5) / (time.thread_time() - t0))
        wall.append((frames // 5) / (time.perf_counter() - w0))
    scene.render_camera()
    t0 = time.perf_counter()  # wall: Mesa may rasterise in a thread of its own
    for _ in range(20):
        scene.render_camera()
    camera_fps = 20 / (time.perf_counter() - t0)
    scene.close()
    return {"fps": float(np.median(cpu)), "fps_wall": float(np.median(wall)), "camera_fps": camera_fps}


def measure(frames: int) -> dict[str, float]:
    """This process's version: the figures of one measurement."""
    numba.set_num_threads(1)
    small, large = _fps(128, frames), _fps(256, max(frames // 4, 5))
    return {
        "fps_128": small["fps"],
        "fps_128_wall": small["fps_wall"],
        "fps_256": large["fps"],
        "camera_rgbd_fps_128": small["camera_fps"],
    }


def _measure_tree(tree: Path, frames: int) -> dict[str, float]:
    """:func:`measure` in a process that imports ``ultradp`` from ``tree``."""
    command = [sys.executable, str(Path(__file__).resolve()), "--measure-only", "--frames", str(frames)]
    done = subprocess.run(command, cwd=tree, env=tree_environment(tree), check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--baseline", default=BASELINE, help="the earlier version (a git revision)")
    parser.add_argument("--measure-only", action="store_true", help=argparse.SUPPRESS)  # each version's subprocess
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.measure_only:
        print(json.dumps(measure(args.frames)))
        return
    with baseline_worktree(args.baseline) as before:
        baseline = _measure_tree(before, args.frames)
        current = _measure_tree(ROOT, args.frames)
    results = {
        **current,
        "baseline": args.baseline,
        "version": current_revision(),
        "baseline_figures": baseline,
        "fps_128_ratio": current["fps_128"] / baseline["fps_128"],
        "fps_256_ratio": current["fps_256"] / baseline["fps_256"],
        "target_fps_128": 1000,  # issue 31
        "frames": args.frames,
        "clock": "thread CPU time (fps_128_wall and camera_rgbd_fps_128: wall clock)",
        "ultradp": ultradp.__version__,
        "numba": numba.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "load_average": os.getloadavg()[0],
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(f"{'metric':<22} {'baseline':>10} {'current':>10} {'ratio':>7}")
    for key in ("fps_128", "fps_128_wall", "fps_256", "camera_rgbd_fps_128"):
        print(f"{key:<22} {baseline[key]:>10.1f} {current[key]:>10.1f} {current[key] / baseline[key]:>7.2f}")
    print(f"{'load_average':<22} {results['load_average']:>10.2f}")
    write_results(args.out, results)


if __name__ == "__main__":
    main()
