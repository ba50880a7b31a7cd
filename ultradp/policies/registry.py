"""Policies by name, as the CLI, the evaluation harness and the console ask for them.

Learned policies load their shipped checkpoint (``ultradp/models/weights/<recipe>.pt``) when
made; variants that differ only in how they run (guidance off) share a checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable

from ultradp.policies.base import Policy
from ultradp.policies.expert import ExpertPolicy
from ultradp.policies.scripted import ScriptedPolicy


def _learned(recipe: str, name: str, **inference) -> Callable[[], Policy]:
    def make() -> Policy:
        from ultradp.policies.learned import CHECKPOINTS_DIR, InferenceConfig, LearnedPolicy

        return LearnedPolicy(CHECKPOINTS_DIR / f"{recipe}.pt", InferenceConfig(**inference), name=name)

    return make


POLICIES: dict[str, Callable[[], Policy]] = {
    "scripted": ScriptedPolicy,
    "expert": ExpertPolicy,
    "ultradp": _learned("ultradp", "ultradp"),
    "ultradp-no-guidance": _learned("ultradp", "ultradp-no-guidance", guidance=False),
    "ultradp-no-wrench": _learned("ultradp-no-wrench", "ultradp-no-wrench"),
    "ultradp-no-pose": _learned("ultradp-no-pose", "ultradp-no-pose"),
    "ultradp-no-wrench-pose": _learned("ultradp-no-wrench-pose", "ultradp-no-wrench-pose"),
    "bc": _learned("bc", "bc"),
}


def make_policy(name: str) -> Policy:
    """A fresh policy by name; ``KeyError`` lists the registered names."""
    try:
        factory = POLICIES[name]
    except KeyError:
        raise KeyError(f"unknown policy {name!r}; registered: {', '.join(sorted(POLICIES))}") from None
    return factory()
