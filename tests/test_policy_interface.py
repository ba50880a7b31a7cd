"""The one Policy interface (ultradp/policies/base.py): every policy is a ``Policy`` with the
documented defaults, demonstrators are told apart by type, wrappers forward every member, and
``describe`` validates a spec exactly as building it would."""

from __future__ import annotations

import json

import pytest

from ultradp.faults import FaultyPolicy
from ultradp.policies.base import Demonstrator, Policy, PolicyWrapper, demonstrator
from ultradp.policies.registry import POLICIES, SCRIPTED, describe, make_policy


@pytest.mark.parametrize("spec", ["scripted", "expert", "vs"])
def test_the_policies_without_weights_are_policies_with_plain_configs(spec):
    policy = make_policy(spec)
    assert isinstance(policy, Policy)
    assert isinstance(policy, Demonstrator) == (spec == "expert")
    json.dumps(policy.recorded_config())  # plain JSON, or None
    assert policy.checkpoint_hash is None and policy.inherited_settings == () and policy.n_exec == 4


def test_a_wrapper_forwards_every_member_and_a_wrapped_demonstrator_is_still_bound():
    inner = make_policy("vs:servo_gain=0.25")
    wrapped = FaultyPolicy(inner, "nan", at_s=100.0)
    assert isinstance(wrapped, PolicyWrapper) and wrapped.name == "vs:servo_gain=0.25"
    assert (wrapped.mode, wrapped.n_exec, wrapped.checkpoint_hash) == (inner.mode, inner.n_exec, None)
    assert wrapped.recorded_config() == inner.recorded_config() and wrapped.recorded_config()["servo_gain"] == 0.25
    inner.last_diagnostics = {"landmark_column": 7.0}
    assert wrapped.last_diagnostics == {"landmark_column": 7.0}
    assert demonstrator(wrapped) is None
    expert = make_policy("expert")
    faulty = FaultyPolicy(expert, "nan", at_s=0.0)
    assert demonstrator(faulty) is expert and faulty.mode == "data_collection"  # recorded as the expert's


def test_the_scripted_sweep_takes_its_settings_from_the_spec():
    slow = make_policy("scripted:speed_m_s=0.0005,sweep_length_m=0.1")
    assert slow.name == "scripted:speed_m_s=0.0005,sweep_length_m=0.1"  # its trials stay apart
    assert slow.recorded_config() == {
        **make_policy("scripted").recorded_config(),
        "speed_m_s": 0.0005,
        "sweep_length_m": 0.1,
    }
    assert describe(slow.name).kind == "scripted"
    with pytest.raises(ValueError, match="speed_m_s = 0.5 is out of range"):
        describe("scripted:speed_m_s=0.5")


def test_the_default_diagnostics_cannot_be_mutated_through_one_policy():
    policy = make_policy("scripted")
    with pytest.raises(TypeError):
        policy.last_diagnostics["x"] = 1  # a shared default: read-only
    assert make_policy("scripted").last_diagnostics == {}


@pytest.mark.parametrize(
    "spec",
    [
        "nope",
        "ultradp:kappa=9",
        "vs:servo_gain=-1",
        "ultradp:kappa",
        "scripted:x=1",
        "ultradp:no_such_setting=1",
        "runs/none.pt",
    ],
)
def test_describe_refuses_what_building_refuses(spec):
    with pytest.raises((KeyError, ValueError)) as built:
        make_policy(spec)
    with pytest.raises(built.type):
        describe(spec)


def test_describe_names_what_the_built_policy_names():
    for name in POLICIES:
        description = describe(name)
        assert description.kind == (
            "demonstrator"
            if name in ("expert", "expert-reseeded")
            else "scripted"
            if name in SCRIPTED
            else "vs"
            if name == "vs"
            else "learned"
        )
    learned = describe("bc:kappa=0.5")
    assert learned.checkpoint_hash == make_policy("bc:kappa=0.5").checkpoint_hash
    assert len(learned.checkpoint_hash) == 64
