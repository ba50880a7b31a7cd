"""The metrics of docs/evaluation.md on constructed traces whose answers are known."""

import math

import numpy as np
import pytest

from ultradp.eval import metrics
from ultradp.task import judge

WIDTH = 128


def _trace(fz, rate_hz=100.0, seconds=20.0):
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    return t, fz(t)


def test_force_rate_of_a_ramp_is_its_slope():
    t, fz = _trace(lambda t: 1.0 + 0.25 * t)
    assert metrics.force_rate_n_per_s(t, fz, 2.0, 18.0) == pytest.approx(0.25, rel=1e-3)


def test_force_rate_of_a_slow_sine_and_of_steady_force():
    # mean |d/dt A sin(2π f t)| = 4 A f; a 0.2 Hz sine passes the 2 Hz low-pass almost whole
    t, fz = _trace(lambda t: 2.0 + 0.5 * np.sin(2 * np.pi * 0.2 * t))
    assert metrics.force_rate_n_per_s(t, fz, 0.0, 20.0) == pytest.approx(4 * 0.5 * 0.2, rel=0.05)
    t, fz = _trace(lambda t: np.full_like(t, 2.5))
    assert metrics.force_rate_n_per_s(t, fz, 0.0, 20.0) == pytest.approx(0.0, abs=1e-9)


def test_force_rate_ignores_vibration_above_the_low_pass():
    t, fz = _trace(lambda t: 2.0 + 0.5 * np.sin(2 * np.pi * 20.0 * t))
    raw = np.mean(np.abs(np.diff(fz))) / 0.01  # the unfiltered rate is large
    assert raw > 10 and metrics.force_rate_n_per_s(t, fz, 2.0, 18.0) < 0.05


def test_force_rate_of_a_period_too_short_is_nan():
    t, fz = _trace(lambda t: t)
    assert math.isnan(metrics.force_rate_n_per_s(t, fz, 5.0, 5.05))


def test_landmark_distance_in_columns_and_mm():
    centre = (WIDTH - 1) / 2
    columns = np.array([centre + 4, centre - 8, np.nan, centre])
    d = metrics.landmark_distance(columns, WIDTH, spacing_m=0.0003)
    assert d["px"] == pytest.approx(4.0) and d["mm"] == pytest.approx(1.2) and d["found_fraction"] == 0.75
    none = metrics.landmark_distance(np.full(3, np.nan), WIDTH, 0.0003)
    assert math.isnan(none["px"]) and none["found_fraction"] == 0.0


def _frame(offset_m: float) -> np.ndarray:
    """A frame whose content depends only on where the plane is along the artery: a bright bar
    that moves down the image 1 px per mm."""
    img = np.full((64, WIDTH), 40, np.uint8)
    row = int(round(56 + 1000 * offset_m))
    img[row : row + 6, 20:100] = 220
    return img


def test_ssim_compares_frames_at_the_same_place_along_the_artery():
    reference_offsets = np.linspace(-0.050, 0.002, 105)  # the expert: from 50 mm below to 2 mm past
    offsets = np.linspace(-0.040, 0.008, 25)  # a policy: from 10 mm higher, faster, 8 mm past the bifurcation
    reference = np.stack([_frame(o) for o in reference_offsets])
    frames = np.stack([_frame(o) for o in offsets])
    score, matched = metrics.ssim_at_position(frames, offsets, reference, reference_offsets)
    beyond = offsets > 0.002 + metrics.SSIM_MATCH_M  # where the expert never was: left out
    assert matched == pytest.approx(1 - beyond.mean()) and 0 < beyond.sum() < len(offsets)
    assert score > 0.97  # the same place: the same bar, within the 0.5 mm grid of the reference
    # matched at equal fractions of each scan's progress, the same frames would be compared elsewhere
    by_progress = reference[np.round(np.linspace(0, len(reference) - 1, len(frames))).astype(int)]
    assert np.mean([metrics.ssim(f, r) for f, r in zip(frames, by_progress, strict=True)]) < 0.9


def test_ssim_without_frames_or_common_places_is_nan():
    score, matched = metrics.ssim_at_position(np.empty((0, 8, 8)), np.empty(0), np.ones((2, 8, 8)), np.zeros(2))
    assert math.isnan(score) and matched == 0.0
    far = np.full(3, 0.05)  # 50 mm from every reference frame
    score, matched = metrics.ssim_at_position(np.ones((3, 8, 8)), far, np.ones((2, 8, 8)), np.zeros(2))
    assert math.isnan(score) and matched == 0.0


def _scan(column_offset=0.0, stop_offset=0.0, end_reason="policy_stop", events=(), n=200, contact_from=10):
    t = np.arange(n) * 0.1
    truth = {
        "contact_fraction": np.where(np.arange(n) >= contact_from, 1.0, 0.0),
        "cca_in_image": np.ones(n, bool),
        "cca_column": np.full(n, (WIDTH - 1) / 2 + column_offset),
        "bifurcation_offset_m": np.linspace(-0.05, stop_offset, n),
    }
    verdict = judge(truth, t, n - 1, end_reason, list(events), WIDTH)
    return truth, verdict


def test_the_proxy_scores_a_perfect_scan_ten():
    truth, verdict = _scan()
    proxy = metrics.expert_score_proxy(truth, verdict, "policy_stop", 0.0, WIDTH)
    assert proxy["score"] == pytest.approx(10.0)
    assert set(proxy) == {"score", *metrics.PROXY_WEIGHTS} and sum(metrics.PROXY_WEIGHTS.values()) == pytest.approx(1)


def test_the_proxy_on_known_faults():
    truth, verdict = _scan(column_offset=WIDTH / 4)  # a quarter width off: centring 0.5
    assert metrics.expert_score_proxy(truth, verdict, "policy_stop", 0.0, WIDTH)["score"] == pytest.approx(
        10 - 10 * 0.25 * 0.5
    )
    truth, verdict = _scan(stop_offset=0.020)  # 10 mm beyond the tolerance: half the stopping credit
    proxy = metrics.expert_score_proxy(truth, verdict, "policy_stop", 0.0, WIDTH)
    assert proxy["stopping"] == pytest.approx(0.5) and proxy["score"] == pytest.approx(10 - 0.75)
    truth, verdict = _scan()  # a force rate of 0.5 N/s: smoothness 1/e
    proxy = metrics.expert_score_proxy(truth, verdict, "policy_stop", 0.5, WIDTH)
    assert proxy["smoothness"] == pytest.approx(math.exp(-1))
    truth, verdict = _scan(end_reason="did_not_stop")
    assert metrics.expert_score_proxy(truth, verdict, "did_not_stop", 0.0, WIDTH)["stopping"] == 0.0


def test_the_proxy_halves_a_safety_abort_and_zeroes_no_contact():
    events = [{"t": 12.0, "kind": "force_limit", "response": "retract", "values": {}}]
    truth, verdict = _scan(end_reason="safety:force_limit", events=events)
    proxy = metrics.expert_score_proxy(truth, verdict, "safety:force_limit", 0.0, WIDTH)
    assert proxy["stopping"] == 0.0 and proxy["score"] == pytest.approx((10 - 1.5) / 2)
    truth, verdict = _scan(contact_from=10_000)
    assert metrics.expert_score_proxy(truth, verdict, "policy_stop", 0.0, WIDTH)["score"] == 0.0
