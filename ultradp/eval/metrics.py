"""The metrics of docs/evaluation.md, each a function of recorded arrays (the judge, :mod:`.judge`, gives
success, the failure type and the scan period they are taken over).

- :func:`force_rate_n_per_s`: mean |dF_z/dt| of the measured force, zero-phase 2nd-order
  Butterworth low-pass at 2 Hz, sampled at 10 Hz, over the scan period.
- :func:`landmark_distance`: mean |artery centre column − image centre| over the frames where
  the artery is found, in columns and in mm; fed the landmark network's columns it is the
  paper's measure, fed the ground-truth columns it is the true one.
- :func:`ssim_at_position`: SSIM (blur σ = ``SSIM_BLUR_PX``) with the expert's video of the same
  subject and start, each frame matched to the reference frame at the nearest position along
  the artery (the ground-truth offset from the bifurcation), within ``SSIM_MATCH_M``; the frames
  the reference never imaged there are left out. (Before 2026-12-22 frames were matched at equal
  fractions of each scan's own progress, so scans that started at different heights were
  compared at different places; that figure is gone.)
- :func:`expert_score_proxy`: the automatic stand-in for a sonographer's 0–10 rating, its
  formula fixed below before any evaluation ran (docs/results.md reports it apart from the
  blinded human ratings of the console).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.signal import butter, filtfilt

from ultradp.task import CONTACT_CLEAR, STOP_TOLERANCE_M, Verdict

FORCE_LOWPASS_HZ = 2.0
FORCE_SAMPLE_DT_S = 0.1
SSIM_BLUR_PX = 2.0  # σ of the Gaussian blur before SSIM (px of the 128-px image, 0.3 mm)
SSIM_MATCH_M = 0.001  # a frame is compared with a reference frame at most this far along the artery


def ssim(a: np.ndarray, b: np.ndarray, blur_sigma_px: float = SSIM_BLUR_PX, window: int = 7) -> float:
    """Mean SSIM of two uint8 images after a Gaussian blur of σ = ``blur_sigma_px`` (so that
    identical speckle does not dominate), with a ``window``×``window`` uniform window."""
    x, y = (cv2.GaussianBlur(np.asarray(img, np.float64), (0, 0), blur_sigma_px) for img in (a, b))
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mean = lambda img: cv2.blur(img, (window, window))  # noqa: E731
    mx, my = mean(x), mean(y)
    vx, vy, cxy = mean(x * x) - mx * mx, mean(y * y) - my * my, mean(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(s.mean())


def force_rate_n_per_s(trace_t: np.ndarray, fz_n: np.ndarray, start_s: float, stop_s: float) -> float:
    """Mean |dF_z/dt| (N/s) between ``start_s`` and ``stop_s`` of the measured F_z sampled at
    ``trace_t`` (any rate ≥ 10 Hz: the recorder's 100 Hz trace leaves a 2 Hz low-pass exact),
    low-passed without phase lag and sampled every 0.1 s. NaN for a period under 0.1 s."""
    trace_t, fz_n = np.asarray(trace_t, float), np.asarray(fz_n, float)
    samples_t = np.arange(start_s, stop_s + 1e-9, FORCE_SAMPLE_DT_S)
    if len(samples_t) < 2 or len(trace_t) < 16:
        return float("nan")
    rate_hz = 1.0 / float(np.median(np.diff(trace_t)))
    b, a = butter(2, FORCE_LOWPASS_HZ / (rate_hz / 2))
    smooth = np.interp(samples_t, trace_t, filtfilt(b, a, fz_n))
    return float(np.mean(np.abs(np.diff(smooth))) / FORCE_SAMPLE_DT_S)


def landmark_distance(columns: np.ndarray, width_px: int, spacing_m: float) -> dict[str, float]:
    """Mean distance of the artery's centre column from the image centre ((W − 1)/2) over the
    frames where it was found (finite ``columns``): ``px``, ``mm``, and ``found_fraction``, the
    share of frames with an artery. ``px`` and ``mm`` are NaN when no frame has one."""
    columns = np.asarray(columns, float)
    found = np.isfinite(columns)
    if not found.any():
        return {"px": float("nan"), "mm": float("nan"), "found_fraction": 0.0}
    px = float(np.mean(np.abs(columns[found] - (width_px - 1) / 2)))
    return {"px": px, "mm": px * spacing_m * 1e3, "found_fraction": float(found.mean())}


def ssim_at_position(
    frames: np.ndarray, offsets_m: np.ndarray, reference_frames: np.ndarray, reference_offsets_m: np.ndarray
) -> tuple[float, float]:
    """Mean SSIM (:func:`ssim`) of each frame with the reference frame nearest to it along the
    artery (``offsets_m``: each frame's ground-truth offset of the image plane from the
    bifurcation, m), over the frames with a reference frame within ``SSIM_MATCH_M``; and the
    fraction of frames so matched. (NaN, 0.0) when none is."""
    offsets, reference = np.asarray(offsets_m, float), np.asarray(reference_offsets_m, float)
    if len(frames) == 0 or len(reference_frames) == 0:
        return float("nan"), 0.0
    distance = np.abs(offsets[:, None] - reference[None, :])
    nearest = np.argmin(distance, axis=1)
    matched = distance[np.arange(len(offsets)), nearest] <= SSIM_MATCH_M
    if not matched.any():
        return float("nan"), 0.0
    scores = [ssim(frames[i], reference_frames[nearest[i]]) for i in np.flatnonzero(matched)]
    return float(np.mean(scores)), float(matched.mean())


# ---------------------------------------------------------------------- the expert-score proxy
# Fixed before any evaluation (issue 7); changing it needs a new name, never new weights.
PROXY_WEIGHTS = {"visibility": 0.30, "centring": 0.25, "contact": 0.15, "smoothness": 0.15, "stopping": 0.15}
PROXY_SMOOTH_RATE_N_PER_S = 0.5  # the force rate at which smoothness has fallen to 1/e
PROXY_STOP_FALLOFF_M = 0.020  # stopping credit falls linearly to 0 this far beyond the ±10 mm tolerance


def expert_score_proxy(
    truth: dict[str, np.ndarray], verdict: Verdict, end_reason: str, force_rate: float, width_px: int
) -> dict:
    """A 0–10 score with the parts a sonographer weighs, from ground truth over the scan period:

    - visibility: the share of frames with the CCA in the image;
    - centring: the mean of max(0, 1 − |column − centre| / (W/2)) over the frames (0 where
      the CCA is not in the image);
    - contact: the share of frames with ≥ 80 % of the array in contact;
    - smoothness: exp(−r / 0.5 N/s), r the mean contact-force rate (:func:`force_rate_n_per_s`);
    - stopping: 1 for a stop of its own within ±10 mm of the bifurcation, falling linearly to
      0 at 30 mm; 0 for a scan that did not end with ``policy_stop``.

    score = 10 · Σ wᵢ · partᵢ with the weights of ``PROXY_WEIGHTS`` (they sum to 1), halved
    when a safety limit was hit; 0 without a scan period (never in contact). Returns the score
    and its parts."""
    if verdict.scan_start_index is None or verdict.stop_index is None or verdict.stop_index < verdict.scan_start_index:
        return {"score": 0.0, **dict.fromkeys(PROXY_WEIGHTS, 0.0)}
    period = slice(verdict.scan_start_index, verdict.stop_index + 1)
    in_image = np.asarray(truth["cca_in_image"], bool)[period]
    column = np.asarray(truth["cca_column"], float)[period]
    off = np.abs(np.nan_to_num(column, nan=width_px) - (width_px - 1) / 2)
    stopped_itself = end_reason == "policy_stop" and not verdict.safety_limit_hit
    beyond = max(abs(verdict.stop_offset_m) - STOP_TOLERANCE_M, 0.0)
    parts = {
        "visibility": float(in_image.mean()),
        "centring": float(np.mean(np.where(in_image, np.clip(1.0 - off / (width_px / 2), 0.0, 1.0), 0.0))),
        "contact": float(np.mean(np.asarray(truth["contact_fraction"], float)[period] >= CONTACT_CLEAR)),
        "smoothness": math.exp(-force_rate / PROXY_SMOOTH_RATE_N_PER_S) if math.isfinite(force_rate) else 0.0,
        "stopping": max(0.0, 1.0 - beyond / PROXY_STOP_FALLOFF_M) if stopped_itself else 0.0,
    }
    score = 10.0 * sum(PROXY_WEIGHTS[k] * v for k, v in parts.items())
    return {"score": score * (0.5 if verdict.safety_limit_hit else 1.0), **parts}
