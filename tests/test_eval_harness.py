"""The evaluation harness: statistics, force rate, pairing, and what policies are shown."""

import dataclasses

import numpy as np
import pytest

from ultradp.eval.harness import summarise, wilson_interval
from ultradp.policies.base import PolicyOutput, constant_chunk
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig, Observation


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-3) and hi == pytest.approx(0.9911, abs=1e-3)
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.2775, abs=1e-3)


def _trial(policy, subject, seed, success):
    return {"policy": policy, "subject": subject, "seed": seed, "trial": 0, "success": success,
            "failure": None if success else "overshot", "mean_fz_n": 2.0, "max_fz_n": 3.0,
            "force_rate_n_per_s": 0.2, "duration_s": 30.0, "safety_events": 0}  # fmt: skip


def test_paired_comparison_counts_discordant_pairs_only():
    trials = [_trial("a", f"s{i}", i, True) for i in range(10)]
    trials += [_trial("b", f"s{i}", i, i < 3) for i in range(10)]
    summary = summarise(trials)
    assert summary["policies"]["a"]["success_rate"] == 1.0 and summary["policies"]["b"]["success_rate"] == 0.3
    paired = summary["paired"]["a vs b"]
    assert paired["pairs"] == 10 and paired["only_first_succeeds"] == 7 and paired["only_second_succeeds"] == 0
    assert paired["mcnemar_p"] == pytest.approx(2 * 0.5**7)
    assert summary["policies"]["b"]["outcomes"] == {"success": 3, "overshot": 7}


class SpyPolicy:
    """Records what the loop hands a policy; approaches and stops."""

    name = "spy"

    def __init__(self):
        self.seen = []

    def reset(self, seed):
        pass

    def act(self, history):
        self.seen.append(list(history))
        if len(self.seen) > 6:
            return PolicyOutput(None, done=True)
        return PolicyOutput(constant_chunk(16, np.array([0.0, 0.0, 0.002]), 2.0))


def test_policies_receive_only_observations(subject, tmp_path):
    spy = SpyPolicy()
    run_scan(subject, spy, EnvConfig(render_camera=False), 0, tmp_path / "e.zarr")
    fields = {f.name for f in dataclasses.fields(Observation)}
    assert fields == {"t", "us", "rgbd", "pose", "wrench"}  # no truth, no subject document
    for history in spy.seen:
        for obs in history:
            assert type(obs) is Observation
            assert set(vars(obs)) == fields
    assert not hasattr(spy, "oracle")  # the loop binds an oracle only to a policy that asks for one
