"""Fixed B-mode cases, and the frames the simulator made of them before its fast kernel.

``tests/data/bmode_reference.npz`` holds, for each case of :data:`CASES`, the image and the
tissue map that ``UltrasoundSimulator.render`` returned at commit e5ff5c2 (the per-pixel
kernel that hashed every scatterer it used). ``tests/test_ultrasound.py`` renders the same
cases with today's simulator and holds its frames to these within the tolerance that
docs/ultrasound.md ("Speed") states.
The file was written by

    MUJOCO_GL=egl python tests/bmode_reference.py tests/data/bmode_reference.npz

run from a checkout of that commit with this file copied in.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ultradp.sim.population import subject_set
from ultradp.sim.scene import Scene, SceneConfig
from ultradp.sim.subject import load_subject
from ultradp.sim.ultrasound import UltrasoundConfig

ZERO = np.zeros(3)

# (subject, scene seed, image size, speckle, s along the CCA (m), indentation (m), lateral (m),
#  roll (rad), pitch about the probe's y (rad), yaw about the beam (rad), time (s))
CASES = {
    "centred": ("default", 0, 128, True, 0.04, 0.0025, 0.0, 0.0, 0.0, 0.0, 0.0),
    "light-touch": ("default", 1, 128, True, 0.02, 0.0004, 0.0, 0.0, 0.0, 0.0, 0.37),
    "bifurcation-off-centre": ("default", 2, 128, True, 0.075, 0.003, 0.004, 0.0, 0.0, 0.0, 0.81),
    "rolled-partial-contact": ("default", 3, 128, True, 0.04, 0.0025, 0.0, 0.17, 0.0, 0.0, 0.2),
    "pitched-and-yawed": ("default", 4, 128, True, 0.05, 0.003, -0.002, 0.0, 0.14, 0.26, 1.3),
    "no-speckle": ("default", 5, 128, False, 0.04, 0.0025, 0.0, 0.0, 0.0, 0.0, 0.5),
    "large": ("default", 6, 256, True, 0.045, 0.002, 0.001, 0.0, 0.05, 0.1, 0.9),
    "stratified-3": ("stratified:3", 7, 128, True, 0.03, 0.004, 0.0, 0.0, 0.0, 0.0, 0.1),
    "stratified-11": ("stratified:11", 8, 128, True, 0.06, 0.0015, -0.003, -0.05, 0.0, 0.0, 2.4),
}


def _subject(name: str):
    if name.startswith("stratified:"):
        return subject_set("stratified")[int(name.split(":")[1])]
    return load_subject(name)


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(4)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def render_case(name: str) -> tuple[np.ndarray, np.ndarray]:
    """The image (uint8) and tissue map (int8) of case ``name``."""
    subject, seed, size, speckle, s, indentation, lateral, roll, pitch, yaw, t = CASES[name]
    config = SceneConfig(breathing=False, ultrasound=UltrasoundConfig(width_px=size, height_px=size, speckle=speckle))
    scene = Scene(_subject(subject), seed=seed, config=config)
    pose = scene.probe_pose_over_artery(s, indentation, lateral_m=lateral, roll_rad=roll)
    pose = pose @ _rotation(1, pitch) @ _rotation(2, yaw)
    contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], ZERO, ZERO)
    labels = np.empty((size, size), np.int8)
    image = scene.ultrasound.render(pose, contact, t, labels)
    scene.close()
    return image, labels


def main(out: Path) -> None:
    frames = {}
    for name in CASES:
        frames[f"{name}/image"], frames[f"{name}/labels"] = render_case(name)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **frames)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
