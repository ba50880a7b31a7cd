"""B-mode simulator speed: frames per second on one core at 128×128 and 256×256.

Each frame includes the anatomy update (pulsation, head motion, the IJV's flattening from
the contact) and the tissue map; the probe sits on the default subject's CCA at 2.5 mm
indentation. Prints a table and writes ``benchmarks/results/ultrasound_speed.json``; the
rendering of the same scene's wrist camera is measured in the same run as a baseline.

    python benchmarks/ultrasound_speed.py [--frames 300] [--out PATH]
"""

from __future__ import annotations

import ultradp  # selects MuJoCo's headless EGL backend, so it must precede `import mujoco`

# isort: split
import argparse
import os
import platform
import time
from pathlib import Path

import numba
import numpy as np
from results_file import write_results

from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.subject import load_subject
from ultradp.sim.ultrasound import UltrasoundConfig

RESULTS = Path(__file__).parent / "results" / "ultrasound_speed.json"


def _fps(size: int, frames: int) -> tuple[float, float]:
    config = SceneConfig(ultrasound=UltrasoundConfig(width_px=size, height_px=size))
    scene = Scene(load_subject("default"), seed=0, config=config)
    pose = scene.probe_pose_over_artery(0.04, 0.0025)
    zero = np.zeros(3)
    contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero)
    labels = np.empty((size, size), np.int8)
    scene.ultrasound.render(pose, contact, 0.0, labels)  # loads the compiled kernel
    blocks = []
    for block in range(5):
        t0 = time.perf_counter()
        for k in range(frames // 5):
            scene.ultrasound.render(pose, contact, 0.01 * (block * frames + k), labels)
        blocks.append((frames // 5) / (time.perf_counter() - t0))
    scene.render_camera()
    t0 = time.perf_counter()
    for _ in range(20):
        scene.render_camera()
    camera_fps = 20 / (time.perf_counter() - t0)
    scene.close()
    return float(np.median(blocks)), camera_fps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    numba.set_num_threads(1)
    fps_128, camera_fps = _fps(128, args.frames)
    fps_256, _ = _fps(256, max(args.frames // 4, 5))
    results = {
        "fps_128": fps_128,
        "fps_256": fps_256,
        "camera_rgbd_fps_128": camera_fps,
        "target_fps_128": 1000,  # issue 31
        "frames": args.frames,
        "ultradp": ultradp.__version__,
        "numba": numba.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "load_average": os.getloadavg()[0],
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(f"{'metric':<22} {'value':>10}")
    for key in ("fps_128", "fps_256", "camera_rgbd_fps_128"):
        print(f"{key:<22} {results[key]:>10.1f}")
    print(f"{'load_average':<22} {results['load_average']:>10.2f}")
    write_results(args.out, results)


if __name__ == "__main__":
    main()
