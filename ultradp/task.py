"""The task: what a carotid scan must do, and the judge that says whether one did it
(docs/evaluation.md). It sits at the bottom of the package (numpy only), so that the
demonstrator, the baselines, the dataset, the evaluation and the console all read the same
thresholds and one verdict per trial.

- **Scan period**: from the first frame with ≥ 80 % of the array in contact to the stop (the
  last frame before the retract began).
- **Clear**: the CCA in the image and ≥ 80 % contact. **Centred**: the CCA's centre within 10 %
  of the image width of the centre column.
- **Success**: clear and centred for more than 60 % of the scan period, AND the scan stopped on
  its own (``policy_stop``) with the image plane within ±10 mm of the bifurcation along the
  CCA, AND no safety limit was hit.
- **Aborted**, a category of its own and never a failure: the operator or the system ended the
  scan (:data:`OPERATOR_ENDS`: a clinician's abort, the robot's stop, the server's shutdown), so
  the policy had no chance to finish it; its fractions are measured, its success not judged.
- **Failure type** (the first that applies): ``safety abort`` (a safety limit's retract),
  ``no contact`` (never 80 % contact), ``did not stop`` (90 s), ``stopped early`` / ``overshot``
  (the stop more than 10 mm before / past the bifurcation), ``lost contact`` or ``drifted off
  the artery`` (not clear and centred for more than 60 %: whichever of contact and centring
  failed more often).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

CONTACT_N = 0.5  # F_z (N) that counts as touching the skin (the dataset's approach split, the learned stop's default)
CONTACT_CLEAR = 0.8  # fraction of the array in contact for a clear image
CENTRED_FRACTION_OF_WIDTH = 0.10
SUCCESS_FRACTION = 0.6
STOP_TOLERANCE_M = 0.010

OPERATOR_ENDS = ("abort_request", "robot_stop", "shutdown")  # end reasons that are nobody's failure
FAILURES = (
    "safety abort",
    "no contact",
    "did not stop",
    "stopped early",
    "overshot",
    "lost contact",
    "drifted off the artery",
)


@dataclass(frozen=True)
class Verdict:
    success: bool
    failure: str | None
    scan_start_index: int | None
    stop_index: int | None
    scan_period_s: float
    clear_fraction: float
    centred_fraction: float
    clear_and_centred_fraction: float
    stop_offset_m: float  # plane position at the stop − bifurcation, along the CCA
    safety_limit_hit: bool
    aborted: bool = False  # ended by the operator or the system (OPERATOR_ENDS): neither success nor failure

    def as_dict(self) -> dict:
        return asdict(self)


def judge(
    truth: dict[str, np.ndarray],
    t: np.ndarray,
    stop_index: int,
    end_reason: str,
    safety_events: list[dict],
    width_px: int,
) -> Verdict:
    """The verdict from per-frame ground truth (``gt/*`` streams as arrays), frame times,
    the index of the stop frame, the episode's end reason and safety events."""
    contact = np.asarray(truth["contact_fraction"], dtype=float)
    in_image = np.asarray(truth["cca_in_image"], dtype=bool)
    column = np.asarray(truth["cca_column"], dtype=float)
    offset = np.asarray(truth["bifurcation_offset_m"], dtype=float)
    aborted = end_reason in OPERATOR_ENDS
    safety_hit = end_reason.startswith("safety:") or any(
        e.get("response") == "retract" and e.get("kind") != "abort" for e in safety_events
    )  # an abort's own retract is not a safety limit's
    touching = np.nonzero(contact >= CONTACT_CLEAR)[0]
    start = int(touching[0]) if len(touching) else None
    stop = int(min(max(stop_index, 0), len(t) - 1))
    if start is None or start > stop:
        failure = None if aborted else "safety abort" if safety_hit else "no contact"
        return Verdict(False, failure, start, stop, 0.0, 0.0, 0.0, 0.0, float(offset[stop]), safety_hit, aborted)
    period = slice(start, stop + 1)
    good_contact = contact[period] >= CONTACT_CLEAR
    centre = (width_px - 1) / 2
    centred = in_image[period] & (
        np.abs(np.nan_to_num(column[period], nan=1e9) - centre) <= CENTRED_FRACTION_OF_WIDTH * width_px
    )
    clear = in_image[period] & good_contact
    both = clear & centred
    fraction = float(both.mean())
    stop_offset = float(offset[stop])
    stopped_well = end_reason == "policy_stop" and abs(stop_offset) <= STOP_TOLERANCE_M
    success = fraction > SUCCESS_FRACTION and stopped_well and not safety_hit and not aborted
    failure = None
    if not success and not aborted:
        if safety_hit:
            failure = "safety abort"
        elif end_reason == "did_not_stop":
            failure = "did not stop"
        elif end_reason == "policy_stop" and stop_offset < -STOP_TOLERANCE_M:
            failure = "stopped early"
        elif end_reason == "policy_stop" and stop_offset > STOP_TOLERANCE_M:
            failure = "overshot"
        else:
            failure = (
                "lost contact" if (~good_contact).sum() >= (good_contact & ~centred).sum() else "drifted off the artery"
            )
    return Verdict(
        success=success,
        failure=failure,
        scan_start_index=start,
        stop_index=stop,
        scan_period_s=float(t[stop] - t[start]),
        clear_fraction=float(clear.mean()),
        centred_fraction=float(centred.mean()),
        clear_and_centred_fraction=fraction,
        stop_offset_m=stop_offset,
        safety_limit_hit=safety_hit,
        aborted=aborted,
    )


def episode_truth(episode) -> dict[str, np.ndarray]:
    """A recorded episode's per-frame ground truth (its ``gt/*`` streams, without the prefix)."""
    return {name.removeprefix("gt/"): episode[name] for name in episode.committed if name.startswith("gt/")}


def judge_episode(episode) -> Verdict:
    """The verdict of a recorded episode (:class:`ultradp.data.episode.Episode`)."""
    t = episode["obs/t"]
    truth = episode_truth(episode)
    summary = episode.attrs.get("summary", {})
    stop_t = summary.get("stop_t_s")
    stop_index = int(np.searchsorted(t, stop_t + 1e-9) - 1) if stop_t is not None else len(t) - 1
    width = episode.attrs["config"]["scene"]["ultrasound"]["width_px"]
    return judge(truth, t, stop_index, episode.attrs.get("end_reason", ""), episode.events, width)
