"""The learned policies' stop (docs/policy.md, "Stopping"): the detector's bifurcation frames end
the scan, not before; on a recorded scan, where the bifurcation is."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ultradp.data.episode import Episode
from ultradp.models.landmark import LandmarkDetector
from ultradp.policies.expert import ExpertPolicy
from ultradp.policies.settings import InferenceConfig
from ultradp.policies.stopping import AdvanceStop, BifurcationStop
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig
from ultradp.sim.population import load_population
from ultradp.task import STOP_TOLERANCE_M


def _stop(**settings) -> BifurcationStop:
    s = InferenceConfig(**settings)
    return BifurcationStop(s.stop_probability, s.stop_offset_m, s.stop_frames, s.min_scan_s, s.contact_n)


def test_consecutive_bifurcation_frames_end_the_scan_only_after_the_time_in_contact():
    stop = _stop(stop_probability=0.5, stop_frames=3, min_scan_s=2.0)
    readings = [(0.0, 0.0, 0.9), (0.1, 0.0, 0.9), (0.2, 0.0, 0.9), (0.3, 0.0, 0.9)]  # in the air: no contact yet
    assert not any(stop.update(t, fz, p, -0.015) for t, fz, p in readings)
    t = 0.4
    for p in (0.9, 0.9, 0.2, 0.9, 0.9):  # touching from 0.4 s; a broken run starts again
        assert not stop.update(t, 3.0, p, -0.015)
        t += 0.1
    while not stop.update(t, 3.0, 0.9, -0.015):  # a run long enough, but not yet 2 s in contact
        t += 0.1
    assert t == pytest.approx(2.4) and stop.run >= 3
    stop.reset()
    assert not stop.done and stop.unread([0.0, 0.1]) == [0, 1]


def test_the_offset_reading_counts_and_a_non_finite_reading_never_does():
    stop = _stop(stop_probability=1.0, stop_offset_m=-0.002, stop_frames=2, min_scan_s=0.0)
    assert not stop.update(0.0, 3.0, 0.0, -0.005)
    assert not stop.update(0.1, 3.0, math.nan, 0.0)  # a NaN reading breaks the run
    assert not stop.update(0.2, 3.0, 0.0, -0.001)
    assert stop.update(0.3, 3.0, 0.0, 0.0)
    assert stop.unread([0.2, 0.3, 0.4]) == [2]


def test_the_advance_rule_counts_advance_not_lateral_centring():
    stop = AdvanceStop(stop_motion_m=0.002, stop_patience=2, min_scan_s=8.0, contact_n=0.5)
    moving, centring = np.zeros((16, 15)), np.zeros((16, 15))
    moving[:, 0] = 0.0002  # 3.2 mm of advance per chunk
    centring[:, 1] = 0.001  # 16 mm of lateral centring per chunk is still "still"
    assert not stop.update(0.0, 3.0, centring)  # contact starts; too early to stop
    assert [stop.update(t, 3.0, centring) for t in (8.0, 8.4)] == [True, True]
    stop.reset()
    assert not any(stop.update(t, 3.0, moving) for t in (0.0, 8.0, 8.4, 8.8, 9.2))


class _PastTheBifurcation(ExpertPolicy):
    """The scripted sonographer, stopping 9 mm past the bifurcation instead of at it: a recorded
    scan with frames on both sides."""

    def reset(self, seed):
        super().reset(seed)
        self.style = replace(self.style, stop_margin_m=0.009, speed_m_s=0.004)


@pytest.fixture(scope="module")
def recorded_scan(tmp_path_factory):
    subject = load_population("unseen").sample(3)
    path = tmp_path_factory.mktemp("stop") / "past.zarr"
    run_scan(subject, _PastTheBifurcation(), EnvConfig(mode="data_collection", render_camera=False), 1, path)
    return Episode(path)


def test_the_shipped_detector_stops_a_recorded_scan_at_its_bifurcation_and_not_before(recorded_scan):
    """The shipped UltraDP's stop settings, on every frame of a scan that went 9 mm past."""
    import torch

    from ultradp.policies.registry import checkpoint_path

    settings = torch.load(checkpoint_path("ultradp"), map_location="cpu", weights_only=True).get("inference", {})
    stop = _stop(**{k: v for k, v in settings.items() if k in InferenceConfig.model_fields})
    readings = LandmarkDetector().detect_batch(recorded_scan["obs/us"])
    offsets = recorded_scan["gt/bifurcation_offset_m"]
    assert offsets.min() < -0.03 and offsets.max() > 0.005  # the scan covers both sides
    fired = None
    for i, (t, wrench, reading) in enumerate(
        zip(recorded_scan["obs/t"], recorded_scan["obs/wrench"], readings, strict=True)
    ):
        if stop.update(float(t), float(wrench[2]), reading.bifurcation_probability, reading.bifurcation_offset_m):
            fired = i
            break
    assert fired is not None, f"never stopped; offsets up to {offsets.max() * 1e3:.1f} mm"
    assert -STOP_TOLERANCE_M <= offsets[fired] <= STOP_TOLERANCE_M, f"stopped at {offsets[fired] * 1e3:.1f} mm"
    below = offsets < -STOP_TOLERANCE_M
    calls = np.array([r.bifurcation_probability >= stop.stop_probability for r in readings])
    assert calls[below].mean() < 0.05  # frames well below it are not called the bifurcation
