"""Simulation speed: one 1 kHz physics step with the tissue model, and one RGB-D frame.

Prints a table and writes ``benchmarks/results/sim_speed.json``. Each figure is the median
over repeated blocks; the bare ``mj_step`` of the same model is measured in the same run as
the baseline, and the table reports the ratio to it (the machines are shared and noisy).

    python benchmarks/sim_speed.py [--steps 3000] [--frames 200] [--out PATH]
"""

from __future__ import annotations

import ultradp  # selects MuJoCo's headless EGL backend, so it must precede `import mujoco`

# isort: split
import argparse
import json
import platform
import time
from pathlib import Path

import mujoco
import numpy as np

from ultradp.control.joint_hold import JointHold
from ultradp.control.robot_model import RobotModel
from ultradp.sim.scene import Scene
from ultradp.sim.subject import load_subject

RESULTS = Path(__file__).parent / "results" / "sim_speed.json"


def _median_per_call(fn, calls: int, blocks: int = 5) -> float:
    """Median over ``blocks`` of the mean time per call (s)."""
    per_block = max(calls // blocks, 1)
    times = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(per_block):
            fn()
        times.append((time.perf_counter() - t0) / per_block)
    return float(np.median(times))


def _timed_steps(scene: Scene, hold: JointHold, steps: int) -> float:
    """Median time (s) of ``Scene.step`` alone, the holding torque computed outside the timer."""
    times = np.empty(steps)
    for k in range(steps):
        state = scene.joint_state()
        tau = hold.torque(state.q, state.dq)
        t0 = time.perf_counter()
        scene.step(tau)
        times[k] = time.perf_counter() - t0
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the JSON")
    args = parser.parse_args()

    robot = RobotModel()
    scene = Scene(load_subject("default"), seed=0)
    start = scene.neck.probe_pose(0.03, scene.scan_line_angle_rad, 0.0025)
    q = robot.inverse_kinematics(start).q
    scene.reset(q)
    hold = JointHold(robot, q)

    bare = mujoco.MjData(scene.model)
    bare.qpos[:] = scene.data.qpos
    mj_step_s = _median_per_call(lambda: mujoco.mj_step(scene.model, bare), args.steps)

    def held_step() -> None:
        state = scene.joint_state()
        scene.step(hold.torque(state.q, state.dq))

    held_s = _median_per_call(held_step, args.steps)
    step_s = _timed_steps(scene, hold, args.steps)
    assert scene.contact.contact_fraction > 0, "the benchmark must step with the probe in contact"
    face, R = scene.probe_transform()[:3, 3], scene.probe_transform()[:3, :3]
    zero = np.zeros(3)
    tissue_s = _median_per_call(lambda: scene.tissue.evaluate(face, R, zero, zero), args.steps)
    scene.render_camera()  # creates the EGL context
    render_s = _median_per_call(scene.render_camera, args.frames)

    results = {
        "physics_step_us": step_s * 1e6,
        "mj_step_baseline_us": mj_step_s * 1e6,
        "physics_step_ratio_to_mj_step": step_s / mj_step_s,
        "tissue_model_us": tissue_s * 1e6,
        "step_with_joint_hold_us": held_s * 1e6,
        "render_ms": render_s * 1e3,
        "render_size": [scene.camera.config.width, scene.camera.config.height],
        "steps": args.steps,
        "frames": args.frames,
        "ultradp": ultradp.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    rows = [
        ("physics_step_us", "one 1 kHz Scene.step (tissue, F/T, contacts)", results["physics_step_us"], "µs"),
        ("mj_step_baseline_us", "bare mujoco.mj_step, same model", results["mj_step_baseline_us"], "µs"),
        ("physics_step_ratio", "Scene.step / mj_step", results["physics_step_ratio_to_mj_step"], "×"),
        ("tissue_model_us", "TissueModel.evaluate alone", results["tissue_model_us"], "µs"),
        ("step_with_joint_hold_us", "Scene.step + Pinocchio joint hold", results["step_with_joint_hold_us"], "µs"),
        ("render_ms", "one 128×128 RGB-D frame with depth mask", results["render_ms"], "ms"),
    ]
    print(f"{'metric':<24} {'what':<46} {'value':>10}")
    for key, what, value, unit in rows:
        print(f"{key:<24} {what:<46} {value:>8.2f} {unit}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")
    scene.close()


if __name__ == "__main__":
    main()
