"""The scripted sonographer of docs/expert.md."""

import collections
import dataclasses

import numpy as np
import pytest

from ultradp.policies.expert import (
    CHEST_CLEARANCE_M,
    CORRECTION_S,
    JAW_CLEARANCE_M,
    OVERRUN_M,
    STRATEGIES,
    STRATEGY_SHARES,
    TILT_RAD,
    ExpertPolicy,
)
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig, Observation
from ultradp.sim.subject import Subject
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
    def __init__(self, contact_fraction: float = 1.0, torso_m: float = 0.05, head_m: float = 0.05):
        self.truth = FrameTruth(False, float("nan"), 0.012, 0.015, 0.04, -0.03, False, contact_fraction)
        self.clearances = {"torso": torso_m, "head": head_m}

    def clearance_m(self, part: str) -> float:
        return self.clearances[part]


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


def _roll_of(action: np.ndarray) -> float:
    """The roll about the probe's +x of an action's relative rotation (its 6-D columns)."""
    return float(np.arctan2(action[8], action[7]))


def test_the_chest_in_the_way_moves_the_approach_up_the_neck_and_ends_no_slide_back():
    expert = ExpertPolicy()
    expert.reset(0)
    oracle = _Oracle(torso_m=CHEST_CLEARANCE_M - 0.001)
    expert.bind(oracle)
    expert.phase = "approach"
    near = expert.act([_obs(0.0)]).actions
    assert np.all(near[: expert.n_exec, 0] > 0) and np.all(near[:, 11] == expert.style.force_n)  # cranially, pressing
    oracle.clearances["torso"] = CHEST_CLEARANCE_M + 0.001
    assert np.all(expert.act([_obs(0.4)]).actions[:, 0] == 0)  # clear of it: straight down
    expert.phase = "ascend"  # the artery out of the image: corrections follow one another
    for k in range(2, 200):
        expert.act([_obs(round(0.4 * k, 6))])
        if expert._correction is not None and expert._correction[0] == "slide back":
            oracle.clearances["torso"] = CHEST_CLEARANCE_M - 0.001
            assert expert.act([_obs(round(0.4 * k + 0.1, 6))]).actions[0, 0] > 0  # at the chest it keeps going up
            break
    else:
        pytest.fail("no slide back in 200 chunks")


def _ascending(oracle: _Oracle) -> ExpertPolicy:
    """An expert of seed 0 in the ascent, bound to ``oracle``."""
    expert = ExpertPolicy()
    expert.reset(0)
    expert.bind(oracle)
    expert.phase = "ascend"
    return expert


def test_the_scan_ends_at_the_jaw():
    oracle = _Oracle(head_m=JAW_CLEARANCE_M + 0.001)
    expert = _ascending(oracle)
    assert not expert.act([_obs(0.0)]).done
    oracle.clearances["head"] = JAW_CLEARANCE_M - 0.001
    out = expert.act([_obs(0.4)])
    assert out.done and out.actions is None


def test_a_plane_that_ran_past_the_bifurcation_is_brought_back_before_the_scan_ends():
    oracle = _Oracle()
    expert = _ascending(oracle)
    margin = expert.style.stop_margin_m

    def at(offset_m: float, in_view: bool) -> None:
        oracle.truth = dataclasses.replace(oracle.truth, bifurcation_offset_m=offset_m, bifurcation_in_view=in_view)

    at(-0.002, False)
    assert expert.act([_obs(0.0)]).actions[0, 0] > 0  # below it: up the neck
    at(margin + OVERRUN_M + 0.006, True)  # the probe jumped far past it between two looks
    back = expert.act([_obs(0.4)])
    assert not back.done and np.all(back.actions[: expert.n_exec, 0] < 0)  # caudally, not the end
    at(margin + OVERRUN_M / 2, False)  # back at it, the branches out of this frame: it has seen them
    assert expert.act([_obs(0.8)]).done


def test_the_scan_ends_at_the_bifurcation_only_once_the_image_shows_it():
    oracle = _Oracle()
    expert = _ascending(oracle)
    oracle.truth = dataclasses.replace(oracle.truth, bifurcation_offset_m=expert.style.stop_margin_m + 0.001)
    assert not expert.act([_obs(0.0)]).done  # past the margin, the branches not yet apart in the image
    oracle.truth = dataclasses.replace(oracle.truth, bifurcation_in_view=True)
    assert expert.act([_obs(0.4)]).done


@pytest.mark.parametrize("restored", [True, False])
def test_a_tilt_that_brings_the_array_back_onto_the_skin_is_kept(restored):
    for seed in range(50):
        expert = ExpertPolicy()
        expert.reset(seed)
        expert.style = dataclasses.replace(expert.style, roll_rad=0.0)
        expert._lapses = []  # no slips of the hand: every roll below is the sonographer's choice
        oracle = _Oracle(contact_fraction=0.5)  # partly off the skin: degraded
        expert.bind(oracle)
        expert.phase = "ascend"
        rolls, t = [], 0.0
        while expert._correction is None and t < 2.0:
            rolls.append(_roll_of(expert.act([_obs(t)]).actions[0]))
            t = round(t + 0.1, 6)
        if expert._correction is not None and expert._correction[0] == "tilt":
            break
    else:
        pytest.fail("no tilt drawn in 50 seeds")
    began = expert._correction[1]
    if restored:
        oracle.truth = FrameTruth(True, 64.0, 0.0, 0.015, 0.04, -0.03, False, 1.0)  # centred, all in contact
    while t < began + CORRECTION_S + 0.15 or (restored and t < began + 6.0):
        rolls.append(_roll_of(expert.act([_obs(t)]).actions[0]))
        t = round(t + 0.1, 6)
    assert expert._correction is None  # the tilt is over and no other correction began
    kept = expert._tilt_sign * TILT_RAD if restored else 0.0
    assert sum(rolls) == pytest.approx(kept, abs=np.radians(0.2))


# Subjects of the stratified population on which the behaviour of 2026-12-14 touched the chest (its
# housing, approaching 19 mm up a thick, short neck) and the jaw (a bifurcation 84 mm up a 97 mm neck).
_HEAVY_SHORT_NECK = {
    "sex": "male",
    "bmi": 35.96,
    "neck_length_m": 0.0885,
    "neck_circumference_m": 0.3757,
    "tissue_stiffness_n_per_m": 2966.0,
    "breathing_amplitude_m": 0.00197,
    "breathing_rate_hz": 0.217,
    "cca_diameter_m": 0.00539,
    "cca_depth_m": 0.01975,
    "artery_angle_rad": -0.1422,
    "lateral_offset_m": 0.00976,
    "bifurcation_height_m": 0.07034,
    "heart_rate_hz": 1.15,
    "ijv_diameter_m": 0.00639,
    "age_years": 55.6,
}
_HIGH_BIFURCATION = {
    "sex": "male",
    "bmi": 19.03,
    "neck_length_m": 0.0971,
    "neck_circumference_m": 0.3437,
    "tissue_stiffness_n_per_m": 1666.0,
    "breathing_amplitude_m": 0.00103,
    "breathing_rate_hz": 0.2425,
    "cca_diameter_m": 0.00562,
    "cca_depth_m": 0.0100,
    "artery_angle_rad": 0.0,
    "lateral_offset_m": -0.00375,
    "bifurcation_height_m": 0.08427,
    "heart_rate_hz": 0.895,
    "ijv_diameter_m": 0.01283,
    "age_years": 39.4,
}


@pytest.mark.parametrize(("fields", "seed"), [(_HEAVY_SHORT_NECK, 30000), (_HIGH_BIFURCATION, 37000)])
def test_the_expert_keeps_the_probe_off_the_chest_and_the_jaw(fields, seed, tmp_path):
    subject = Subject(id="edge", **fields)
    summary = run_scan(
        subject, ExpertPolicy(), EnvConfig(mode="data_collection", render_camera=False), seed, tmp_path / "e.zarr"
    )
    assert [e for e in summary["safety_events"] if e["kind"] == "robot_contact"] == []
    assert summary["end_reason"] == "policy_stop"
