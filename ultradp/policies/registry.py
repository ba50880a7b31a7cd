"""Policies by name, as the CLI, the evaluation harness and the console ask for them."""

from __future__ import annotations

from collections.abc import Callable

from ultradp.policies.base import Policy
from ultradp.policies.expert import ExpertPolicy
from ultradp.policies.scripted import ScriptedPolicy

POLICIES: dict[str, Callable[[], Policy]] = {
    "scripted": ScriptedPolicy,
    "expert": ExpertPolicy,
}


def make_policy(name: str) -> Policy:
    """A fresh policy by name; ``KeyError`` lists the registered names."""
    try:
        return POLICIES[name]()
    except KeyError:
        raise KeyError(f"unknown policy {name!r}; registered: {', '.join(sorted(POLICIES))}") from None
