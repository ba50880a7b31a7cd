"""The scan judge on constructed episodes whose verdicts are known."""

import numpy as np
import pytest

from ultradp.task import judge

N, WIDTH = 300, 128


def _truth(column=63.5, contact_from=10, stop_offset=0.0, contact=None):
    t = np.arange(N) * 0.1
    truth = {
        "contact_fraction": np.where(np.arange(N) >= contact_from, 1.0, 0.0) if contact is None else contact,
        "cca_in_image": np.ones(N, bool),
        "cca_column": np.full(N, column, float),
        "bifurcation_offset_m": np.linspace(-0.06, stop_offset, N),
    }
    return truth, t


def _verdict(truth, t, end_reason="policy_stop", events=(), stop=N - 1):
    return judge(truth, t, stop, end_reason, list(events), WIDTH)


def test_a_perfect_scan_succeeds():
    v = _verdict(*_truth())
    assert v.success and v.failure is None
    assert v.scan_start_index == 10 and v.scan_period_s == pytest.approx(28.9)
    assert v.clear_and_centred_fraction == 1.0 and v.stop_offset_m == pytest.approx(0.0)


@pytest.mark.parametrize(("off_by", "success"), [(10.0, True), (12.0, True), (13.5, False), (30.0, False)])
def test_off_centre_by_a_known_number_of_columns(off_by, success):
    v = _verdict(*_truth(column=63.5 + off_by))
    assert v.success is success
    assert v.failure == (None if success else "drifted off the artery")
    assert v.centred_fraction == (1.0 if success else 0.0)


def test_a_scan_that_never_stops():
    v = _verdict(*_truth(), end_reason="did_not_stop")
    assert not v.success and v.failure == "did not stop"


@pytest.mark.parametrize(("offset", "failure"), [(0.02, "overshot"), (-0.03, "stopped early"), (0.009, None)])
def test_where_it_stopped(offset, failure):
    v = _verdict(*_truth(stop_offset=offset))
    assert v.failure == failure and v.success is (failure is None)
    assert v.stop_offset_m == pytest.approx(offset)


def test_a_safety_abort():
    events = [{"t": 12.0, "kind": "force_limit", "response": "retract", "values": {"fz_n": 16.0}}]
    v = _verdict(*_truth(), end_reason="safety:force_limit", events=events, stop=120)
    assert not v.success and v.failure == "safety abort" and v.safety_limit_hit


@pytest.mark.parametrize("reason", ["abort_request", "robot_stop", "shutdown"])
def test_a_scan_the_operator_ended_is_aborted_never_a_failure(reason):
    """Issue 28, item 4: a clinician's abort (or the robot's stop, a shutdown) is its own category:
    not a success, not a failure, not a safety limit, even as clear and centred as can be."""
    events = [{"t": 12.0, "kind": "abort", "response": "retract", "values": {"reason": reason}}]
    v = _verdict(*_truth(), end_reason=reason, events=events, stop=120)
    assert v.aborted and not v.success and v.failure is None and not v.safety_limit_hit
    assert v.clear_and_centred_fraction == 1.0  # still measured
    early = _verdict(*_truth(contact_from=200), end_reason=reason, events=events, stop=120)  # before contact
    assert early.aborted and early.failure is None
    limit = [{"t": 11.0, "kind": "force_limit", "response": "retract", "values": {}}, *events]
    assert _verdict(*_truth(), end_reason=reason, events=limit, stop=120).safety_limit_hit  # a limit hit first
    assert not _verdict(*_truth()).aborted


def test_aborted_trials_count_apart_from_the_success_rate_and_the_pairs():
    from ultradp.eval.harness import summarise

    def trial(policy, subject, success, aborted=False):
        failure = None if success or aborted else "drifted off the artery"
        return {"policy": policy, "subject": subject, "seed": 0, "success": success, "failure": failure,
                "aborted": aborted, "max_fz_n": 4.0, "stop_offset_m": 0.0, "end_reason": "policy_stop",
                "safety_events": 0}  # fmt: skip

    trials = [trial("a", "s1", True), trial("a", "s2", False, aborted=True), trial("a", "s3", False)]
    trials += [trial("b", "s1", False), trial("b", "s2", True), trial("b", "s3", False)]
    summary = summarise(trials)
    a = summary["policies"]["a"]
    assert a["n_trials"] == 3 and a["n_judged"] == 2 and a["success_rate"] == 0.5
    assert a["outcomes"] == {"success": 1, "aborted": 1, "drifted off the artery": 1}
    assert a["failure_types"] == {"drifted off the artery": 1}
    assert summary["paired"]["a vs b"]["pairs"] == 2  # s2 left out: a's trial there was aborted
    assert summary["paired"]["a vs b"]["only_first_succeeds"] == 1


def test_a_clamp_is_not_a_safety_abort():
    events = [{"t": 3.0, "kind": "force_clamp", "response": "clamp", "values": {}}]
    assert _verdict(*_truth(), events=events).success


def test_no_contact_and_lost_contact():
    truth, t = _truth(contact=np.zeros(N))
    assert _verdict(truth, t).failure == "no contact"
    flicker = np.where(np.arange(N) % 2 == 0, 1.0, 0.5)  # half the frames below 80 %
    truth, t = _truth(contact=flicker)
    v = _verdict(truth, t)
    assert v.failure == "lost contact" and v.clear_fraction == pytest.approx(0.5, abs=0.01)


def test_the_artery_out_of_the_image_is_not_clear():
    truth, t = _truth()
    truth["cca_in_image"][: N // 2] = False
    truth["cca_column"][: N // 2] = np.nan
    v = _verdict(truth, t)
    assert v.clear_and_centred_fraction == pytest.approx((N - N // 2) / (N - 10), abs=1e-9)
    assert not v.success and v.failure == "drifted off the artery"
