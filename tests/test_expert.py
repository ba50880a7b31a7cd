"""The scripted sonographer of docs/expert.md."""

import collections

import numpy as np
import pytest

from ultradp.policies.expert import STRATEGIES, STRATEGY_SHARES, ExpertPolicy
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig, Observation
from ultradp.sim.truth import FrameTruth


def test_the_expert_scans_the_default_subject(subject, tmp_path):
    summary = run_scan(
        subject, ExpertPolicy(), EnvConfig(mode="data_collection", render_camera=False), 0, tmp_path / "e.zarr"
    )
    assert summary["end_reason"] == "policy_stop" and summary["safety_events"] == []
    verdict = summary["verdict"]
    assert verdict["success"] and verdict["clear_and_centred_fraction"] > 0.75
    assert 0.0 <= verdict["stop_offset_m"] <= 0.010


class _Oracle:
    def __init__(self):
        self.truth = FrameTruth(False, float("nan"), 0.012, 0.015, 0.04, -0.03, False, 1.0)


def _obs(t: float) -> Observation:
    return Observation(t, np.full((128, 128), 90, np.uint8), np.zeros((8, 8, 4), np.float32), np.zeros(9), np.zeros(6))


def test_corrections_are_drawn_at_their_documented_shares():
    counts = collections.Counter()
    for seed in range(12):
        expert = ExpertPolicy()
        expert.reset(seed)
        expert.bind(_Oracle())  # the artery stays out of the image: every frame is degraded
        expert.phase = "ascend"
        for k in range(400):
            out = expert.act([_obs(round(0.4 * k, 6))])
            assert out.actions.shape == (16, 15) and np.all(np.isfinite(out.actions))
        counts.update(strategy for _, strategy in expert.corrections)
    total = sum(counts.values())
    assert total > 1000
    for strategy, share in zip(STRATEGIES, STRATEGY_SHARES, strict=True):
        assert counts[strategy] / total == pytest.approx(share, abs=0.04)
        assert counts[strategy] / total >= 0.15


def test_each_strategy_moves_the_hand_its_own_way():
    expert = ExpertPolicy()
    expert.reset(0)
    expert.bind(_Oracle())
    expert.phase = "ascend"
    seen = {}
    for k in range(200):
        out = expert.act([_obs(round(0.4 * k, 6))])
        if expert._correction is not None and expert._correction[0] not in seen:
            seen[expert._correction[0]] = out.actions[0]
    assert set(seen) == set(STRATEGIES)
    assert seen["press harder"][11] > expert.style.force_n + 1.0  # more force
    assert seen["slide back"][0] < 0  # caudally
    assert abs(seen["tilt"][8]) > np.sin(np.radians(3))  # a roll about +x: R[2, 1], the 6-D rotation's last
