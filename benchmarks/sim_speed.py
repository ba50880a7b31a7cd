"""Simulation speed: the physics step, the control loop, rendering, and whole scans.

Prints a table and writes ``benchmarks/results/sim_speed.json``:

- ``physics_step_us``: one 1 kHz physics step (MuJoCo, tissue model, F/T driver) in contact, as
  a compiled run executes it (``scene.step_from_table``), at a holding torque; the bare
  ``mj_step`` of the same model is measured in the same run as the baseline.
  ``scene_step_call_us``: one ``Scene.step`` called from Python (as ``ScanEnv.tick`` calls it).
- ``full_step_us``: one whole 1 kHz step of a running scan without images (physics, tissue,
  reference, safety checks, controller and its kinematics, and the 10 Hz observation's
  share), the compiled runs as a scan runs them (``EnvConfig.compiled_steps``);
  ``full_step_ratio_to_mj_step`` against the same bare ``mj_step``.
- ``render_ms``: one 128×128 RGB-D frame with the depth mask.
- ``real_time_factor``: simulated / wall time of a 30 s scripted scan with the wrist RGB-D and
  the B-mode image at 10 Hz (the lockstep loop of ``ultradp scan``, policy included,
  recorder excluded); ``recorded_real_time_factor`` the same with the episode recorder;
  ``control_only_real_time_factor`` without any observation images (physics, tissue and
  control alone).
- ``step_us``: one control step split into physics, dynamics (the controller's kinematics as a
  compiled run takes them, ``ControllerKinematics``), control (reference, safety, control law,
  the observation's share) and rendering (wrist RGB-D and B-mode, amortised over the 100 steps
  of an observation). Physics and dynamics are timed alone at the same states; control is the
  rest of a step. ``pinocchio_us``: ``RobotModel.kinematics``, what ``ScanEnv.tick`` calls.

Each figure is a median over repeated blocks; the machines are shared and noisy, so compare
ratios measured in one run. So that time the shared machine gives to other processes counts
as little as it can: the short calls (``mj_step``, ``Scene.step``, the tissue model, Pinocchio)
are timed one by one on the wall clock and their median taken (a call the scheduler
interrupts is an outlier; a CPU clock is a system call of about a microsecond, a fair part of
one step); the held step, the RGB-D frame and the scans' control steps are this process's CPU
time over blocks (``time.process_time``, all its threads: Mesa renders in threads of its own).
The real-time factors are wall clock, and the load average is recorded beside them.

    python benchmarks/sim_speed.py [--steps 3000] [--frames 200] [--scan-s 30] [--out PATH]
"""

from __future__ import annotations

import ultradp  # selects MuJoCo's headless EGL backend, so it must precede `import mujoco`

# isort: split
import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import mujoco
import numba
import numpy as np
from results_file import write_results

from ultradp.control.joint_hold import JointHold
from ultradp.control.robot_model import RobotModel
from ultradp.policies.scripted import ScriptedPolicy
from ultradp.robot_description import scanning_robot_urdf
from ultradp.scan import run_scan
from ultradp.sim import native
from ultradp.sim.env import EnvConfig, EnvState, ScanEnv
from ultradp.sim.kinematics import ControllerKinematics, face_kinematics
from ultradp.sim.scene import TAU, Scene, step_from_table
from ultradp.sim.subject import load_subject

RESULTS = Path(__file__).parent / "results" / "sim_speed.json"


def _median_call(fn, calls: int) -> float:
    """The median wall time (s) of ``calls`` calls of ``fn``, each timed alone."""
    times = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter()
        fn()
        times[k] = time.perf_counter() - t0
    return float(np.median(times))


def _median_per_call(fn, calls: int, blocks: int = 5) -> float:
    """Median over ``blocks`` of the mean CPU time per call (s)."""
    per_block = max(calls // blocks, 1)
    times = []
    for _ in range(blocks):
        t0 = time.process_time()
        for _ in range(per_block):
            fn()
        times.append((time.process_time() - t0) / per_block)
    return float(np.median(times))


def _timed_steps(scene: Scene, hold: JointHold, steps: int) -> float:
    """Median wall time (s) of ``Scene.step`` alone, the holding torque computed outside the timer."""
    times = np.empty(steps)
    for k in range(steps):
        state = scene.joint_state()
        tau = hold.torque(state.q, state.dq)
        t0 = time.perf_counter()
        scene.step(tau)
        times[k] = time.perf_counter() - t0
    return float(np.median(times))


@numba.njit(nogil=True)  # not cached: it inlines the scene's offsets (decision 73)
def _kinematics_block(table, q, dq, n):  # pragma: no cover - compiled
    """``n`` evaluations of the controller's kinematics as a compiled run takes them."""
    for _ in range(n):
        face_kinematics(table, 0, native.FUNCTIONS, q, dq)


@numba.njit(nogil=True)  # not cached: it inlines the scene's offsets (decision 73)
def _physics_steps(table, n):  # pragma: no cover - compiled
    """``n`` physics steps of a compiled run (the torques already in the scene's buffer);
    whether the probe touches the skin after the last."""
    touching = False
    for k in range(n):
        touching = step_from_table(table, 0, k)
    return touching


def _timed_compiled_steps(scene: Scene, hold: JointHold, steps: int) -> float:
    """Median wall time (s) of one physics step as a compiled run executes it (its call from
    Python included, ≈ 1 µs), the holding torque and the run's table made outside the timer (a
    torque held longer, without feedback, pushes the probe off the skin)."""
    times = np.empty(steps)
    for k in range(steps):
        state = scene.joint_state()
        scene._buffer[TAU : TAU + 7] = hold.torque(state.q, state.dq)
        table = native.address_table(scene.run_arrays(1))
        t0 = time.perf_counter()
        touching = _physics_steps(table, 1)
        times[k] = time.perf_counter() - t0
        scene.end_run(1, touching)
    return float(np.median(times))


def _scan_real_time_factor(render: bool, seconds: float) -> tuple[float, float]:
    """(real-time factor, mean control step's CPU µs) of the scripted scan loop for ``seconds``,
    with or without the observation images (wrist RGB-D and B-mode)."""
    env = ScanEnv(load_subject("default"), EnvConfig(render_camera=render, render_ultrasound=render))
    policy = ScriptedPolicy()
    history = [env.reset(0)]
    policy.reset(0)
    ticks = 0
    t0, cpu0 = time.perf_counter(), time.process_time()
    while env.time < seconds and not env.done:
        if env.state in (EnvState.RUNNING, EnvState.HOLDING):
            out = policy.act(history)
            if out.done:
                env.finish("policy_stop")
            else:
                env.submit(out.actions)
        for _ in range(env.config.n_exec if env.state == EnvState.RUNNING else 1):
            history.append(env.step())
            ticks += 100
            if env.done:
                break
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    env.scene.close()
    return env.time / wall, cpu / ticks * 1e6


def _recorded_real_time_factor() -> float:
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        summary = run_scan(load_subject("default"), ScriptedPolicy(), EnvConfig(), 0, f"{folder}/e.zarr")
        return summary["duration_s"] / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--scan-s", type=float, default=30.0, help="simulated seconds of the timed scans")
    parser.add_argument("--skip-recorded", action="store_true", help="skip the recorded scan")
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
    mj_step_s = _median_call(lambda: mujoco.mj_step(scene.model, bare), args.steps)

    def held_step() -> None:
        state = scene.joint_state()
        scene.step(hold.torque(state.q, state.dq))

    held_s = _median_per_call(held_step, args.steps)
    call_s = _timed_steps(scene, hold, args.steps)
    _timed_compiled_steps(scene, hold, 10)  # compiles
    step_s = _timed_compiled_steps(scene, hold, args.steps)
    assert scene.contact.contact_fraction > 0, "the benchmark must step with the probe in contact"
    face, R = scene.probe_transform()[:3, 3], scene.probe_transform()[:3, :3]
    zero = np.zeros(3)
    tissue_s = _median_call(lambda: scene.tissue.evaluate(face, R, zero, zero), args.steps)
    scene.render_camera()  # creates the EGL context
    render_s = _median_per_call(scene.render_camera, args.frames)
    state = scene.joint_state()
    pinocchio_s = _median_call(lambda: robot.kinematics(state.q, state.dq), args.steps)
    kinematics = ControllerKinematics(scanning_robot_urdf())
    rows = native.address_table(kinematics.table_arrays())
    q, dq = state.q.copy(), state.dq.copy()
    dynamics_s = _median_call(lambda: _kinematics_block(rows, q, dq, 100), max(args.steps // 100, 5)) / 100

    _scan_real_time_factor(False, 1.0)  # loads the compiled kernels
    control_rtf, control_tick_us = _scan_real_time_factor(False, args.scan_s)
    full_rtf, full_tick_us = _scan_real_time_factor(True, args.scan_s)
    recorded_rtf = None if args.skip_recorded else _recorded_real_time_factor()
    split = {
        "physics": step_s * 1e6,
        "dynamics": dynamics_s * 1e6,
        "control": control_tick_us - step_s * 1e6 - dynamics_s * 1e6,
        "rendering": full_tick_us - control_tick_us,
    }

    results = {
        "physics_step_us": step_s * 1e6,
        "mj_step_baseline_us": mj_step_s * 1e6,
        "physics_step_ratio_to_mj_step": step_s / mj_step_s,
        "scene_step_call_us": call_s * 1e6,
        "pinocchio_us": pinocchio_s * 1e6,
        "full_step_us": control_tick_us,
        "full_step_ratio_to_mj_step": control_tick_us / (mj_step_s * 1e6),
        "tissue_model_us": tissue_s * 1e6,
        "step_with_joint_hold_us": held_s * 1e6,
        "render_ms": render_s * 1e3,
        "real_time_factor": full_rtf,
        "recorded_real_time_factor": recorded_rtf,
        "control_only_real_time_factor": control_rtf,
        "step_us": split,
        "scan_s": args.scan_s,
        "render_size": [scene.camera.config.width, scene.camera.config.height],
        "steps": args.steps,
        "frames": args.frames,
        "ultradp": ultradp.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "clock": "single calls: median wall; held step, render, scan steps: process CPU; real-time factors: wall",
        "load_average": os.getloadavg()[0],
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    rows = [
        ("physics_step_us", "one 1 kHz physics step in a compiled run", results["physics_step_us"], "µs"),
        ("mj_step_baseline_us", "bare mujoco.mj_step, same model", results["mj_step_baseline_us"], "µs"),
        ("physics_step_ratio", "physics step / mj_step", results["physics_step_ratio_to_mj_step"], "×"),
        ("scene_step_call_us", "Scene.step called from Python", results["scene_step_call_us"], "µs"),
        ("pinocchio_us", "RobotModel.kinematics (Pinocchio)", results["pinocchio_us"], "µs"),
        ("full_step_us", "a whole 1 kHz step of a scan, no images", control_tick_us, "µs"),
        ("full_step_ratio", "full step / mj_step", results["full_step_ratio_to_mj_step"], "×"),
        ("tissue_model_us", "TissueModel.evaluate alone", results["tissue_model_us"], "µs"),
        ("step_with_joint_hold_us", "Scene.step + Pinocchio joint hold", results["step_with_joint_hold_us"], "µs"),
        ("render_ms", "one 128×128 RGB-D frame with depth mask", results["render_ms"], "ms"),
        ("real_time_factor", f"{args.scan_s:g} s scripted scan, RGB-D + US at 10 Hz", full_rtf, "×"),
        ("control_only_rtf", "the same without images", control_rtf, "×"),
        *[(f"step_us.{k}", f"per control step: {k}", v, "µs") for k, v in split.items()],
    ]
    if recorded_rtf is not None:
        rows.append(("recorded_rtf", "ultradp scan with the recorder", recorded_rtf, "×"))
    print(f"{'metric':<24} {'what':<46} {'value':>10}")
    for key, what, value, unit in rows:
        print(f"{key:<24} {what:<46} {value:>8.2f} {unit}")
    write_results(args.out, results)
    scene.close()


if __name__ == "__main__":
    main()
