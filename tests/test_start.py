"""The start (docs/control.md, "The start"): placed on the subject as it lies, within the stated
positioning error, whatever the trial's placement on the table; blind, on the nominal placement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ultradp.sim.env import EnvConfig, ScanEnv, StartPlacement
from ultradp.sim.scene import Scene


def _spread_seeds(subject, count: int = 6) -> list[int]:
    """Seeds whose placements span the jitter along the table, both ends included."""
    seeds = np.arange(400)
    along = np.array([subject.placement.sample(int(s)).y_m for s in seeds])
    order = np.argsort(along)
    return [int(seeds[order[k]]) for k in np.linspace(0, len(seeds) - 1, count).astype(int)]


def _home(subject, config: EnvConfig, seed: int) -> tuple[np.ndarray, Scene]:
    env = ScanEnv(subject, config)
    env.scene, env.seed = Scene(subject, seed=seed, config=config.scene), seed
    return env.home_pose(), env.scene


def test_a_placed_start_lies_within_its_error_of_the_lower_neck_across_the_whole_jitter_range(subject):
    config = EnvConfig(render_camera=False, render_ultrasound=False)
    start = config.start
    seeds = _spread_seeds(subject)
    spread = [subject.placement.sample(s).y_m for s in seeds]
    assert max(spread) - min(spread) > 1.6 * subject.placement.jitter_y_m  # the range, near both ends
    errors = []
    for seed in seeds:
        pose, scene = _home(subject, config, seed)
        ideal = scene.neck.probe_pose(config.start_height_m, scene.scan_line_angle_rad, -config.start_gap_m)
        scene.close()
        offset = ideal[:3, :3].T @ (pose[:3, 3] - ideal[:3, 3])  # in the error-free pose's frame
        yaw = np.arctan2(ideal[:3, 1] @ pose[:3, 0], ideal[:3, 0] @ pose[:3, 0])
        errors.append((offset[0], offset[1], yaw))
        assert abs(offset[0]) <= start.along_error_m + 5e-4, f"seed {seed}: {offset[0] * 1e3:.2f} mm along"
        assert abs(offset[1]) <= start.across_error_m + 5e-4, f"seed {seed}: {offset[1] * 1e3:.2f} mm across"
        assert abs(yaw) <= start.yaw_error_rad + 1e-6 and abs(offset[2]) < 1e-3
    errors = np.array(errors)
    assert np.ptp(errors[:, 0]) > start.along_error_m / 2  # the error is drawn, not zero
    again, scene = _home(subject, config, seeds[0])
    scene.close()
    assert np.allclose(again[:3, 3], _home(subject, config, seeds[0])[0][:3, 3])  # the seed's, every time


def test_a_blind_start_misses_the_subject_by_its_placement(subject):
    blind = EnvConfig(render_camera=False, render_ultrasound=False, start=StartPlacement(mode="blind"))
    seeds = _spread_seeds(subject, 2)  # the placements nearest the foot and the head ends
    misses = []
    for seed in seeds:
        pose, scene = _home(subject, blind, seed)
        ideal = scene.neck.probe_pose(blind.start_height_m, scene.scan_line_angle_rad, -blind.start_gap_m)
        scene.close()
        misses.append(ideal[:3, :3].T[0] @ (pose[:3, 3] - ideal[:3, 3]))
    assert misses[0] * misses[1] < 0 and min(abs(m) for m in misses) > 0.02  # ±20 mm and more along the neck


def test_the_start_error_model_is_validated():
    with pytest.raises(ValueError, match="start.along_error_m"):
        EnvConfig.from_dict({"start": {"along_error_m": 0.5}})
    with pytest.raises(ValueError, match="start.mode"):
        EnvConfig.from_dict({"start": {"mode": "guess"}})
    assert StartPlacement().error(None) == (0.0, 0.0, 0.0)


def _start_height_m(subject, seed: int, mode: str) -> float:
    """The home pose's height above the clavicle of the subject as it lies (m)."""
    pose, scene = _home(
        subject, EnvConfig(render_camera=False, render_ultrasound=False, start=StartPlacement(mode=mode)), seed
    )
    height = (np.linalg.inv(scene.neck.world_from_subject) @ np.r_[pose[:3, 3], 1.0])[0]
    scene.close()
    return float(height)


def test_the_demonstrations_began_from_starts_that_contain_the_placed_one():
    """The paper-scale dataset (`ultradp dataset generate`: 10 scans of each training subject)
    was recorded from the blind start; the placed start lies inside the heights it began from."""
    from ultradp.generate import plan
    from ultradp.sim.population import subject_set
    from ultradp.sim.subject import Subject

    jobs = plan(subject_set("train"), 10, 0, Path("unused"), "expert")
    blind, placed = [], []
    for job in jobs[::3]:  # every third of the 210 scans
        subject = Subject.from_dict(job.subject)
        blind.append(_start_height_m(subject, job.seed, "blind"))
        placed.append(_start_height_m(subject, job.seed, "placed"))
    blind, placed = np.array(blind), np.array(placed)
    assert np.percentile(blind, 10) < placed.min() and placed.max() < np.percentile(blind, 90)
    assert 0.024 < placed.min() and placed.max() < 0.037
    band = (blind >= placed.min()) & (blind <= placed.max())
    assert band.sum() >= 8  # demonstrations that began inside the placed start's band
