import pytest

from ultradp.cli import main
from ultradp.eval.approach import ApproachTrial, approach_fit, approach_trials
from ultradp.policies.registry import make_policy
from ultradp.sim.subject import load_subject


def test_the_fit_recovers_a_constructed_approach():
    # moves half-way to 30 mm whatever the start: motion = −0.5 · start + 15
    starts = (5.0, 20.0, 45.0, 60.0)
    trials = [ApproachTrial(seed, start, start + (-0.5 * start + 15.0), None) for seed, start in enumerate(starts)]
    fit = approach_fit(trials)
    assert fit["slope"] == pytest.approx(-0.5) and fit["aligns_to_mm"] == pytest.approx(30.0)
    still = approach_fit([ApproachTrial(seed, start, start + 1.0, None) for seed, start in enumerate((5, 20, 45))])
    assert still["slope"] == pytest.approx(0.0, abs=1e-9) and still["aligns_to_mm"] is None


def test_the_expert_aligns_in_the_air_and_the_scripted_sweep_does_not():
    """The expert goes to 20–30 mm up the neck wherever it starts (docs/expert.md); the scripted
    policy sweeps the nominal line, blind to the placement."""
    subject = load_subject("unseen-f1")
    expert = approach_fit(approach_trials(make_policy("expert"), subject, [0, 1, 2, 3]))
    scripted = approach_fit(approach_trials(make_policy("scripted"), subject, [0, 1, 2, 3]))
    starts = [t["start_mm"] for t in expert["per_trial"]]
    assert max(starts) - min(starts) > 20  # the placements spread the start along the neck
    assert expert["slope"] < -0.6 and 20 <= expert["aligns_to_mm"] <= 32
    assert abs(scripted["slope"]) < 0.1


@pytest.mark.parametrize(
    ("args", "reason"),
    [(["--policy", "nobody"], "unknown policy 'nobody'"), (["--policy", "expert", "--seeds", "2"], "--seeds 2")],
)
def test_approach_with_bad_input_exits_2_before_any_scan(tmp_path, capsys, args, reason):
    out = tmp_path / "approach.json"
    assert main(["approach", *args, "--out", str(out)]) == 2
    assert reason in capsys.readouterr().err and not out.exists()
