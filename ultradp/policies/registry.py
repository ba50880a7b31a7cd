"""Policies by name, as the CLI, the evaluation harness and the console ask for them.

Learned policies load their shipped checkpoint (``ultradp/models/weights/<recipe>.pt``) when
made; variants that differ only in how they run (guidance off) share a checkpoint. The
visual-servoing baseline loads its calibrated and tuned parameters (``weights/vs.json``). A
learned policy's or ``vs``'s name may carry settings (fields of
:class:`~ultradp.policies.learned.InferenceConfig`, of
:class:`~ultradp.policies.visual_servo.VSConfig`) after a colon,
``ultradp:kappa=1.0,inference_steps=4``; the whole spec is the policy's name, so trials of
two settings stay apart in an evaluation. A path to a policy checkpoint (``….pt``, e.g. a
training run's snapshot ``runs/train-ultradp/policy-e050.pt``) names that checkpoint, settings
allowed the same way.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from ultradp.policies.base import Policy
from ultradp.policies.expert import ExpertPolicy
from ultradp.policies.scripted import ScriptedPolicy

CHECKPOINTS_DIR = Path(__file__).resolve().parents[1] / "models" / "weights"

# name → (recipe whose shipped checkpoint it loads, the inference settings it fixes)
LEARNED: dict[str, tuple[str, dict]] = {
    "ultradp": ("ultradp", {}),
    "ultradp-no-guidance": ("ultradp", {"guidance": False}),
    "ultradp-no-wrench": ("ultradp-no-wrench", {}),
    "ultradp-no-pose": ("ultradp-no-pose", {}),
    "ultradp-no-wrench-pose": ("ultradp-no-wrench-pose", {}),
    "bc": ("bc", {}),
}
SCRIPTED: dict[str, Callable[[], Policy]] = {"scripted": ScriptedPolicy, "expert": ExpertPolicy}
CONFIGURED = ("vs",)  # made from a parameters document, settings allowed
POLICIES = sorted([*SCRIPTED, *CONFIGURED, *LEARNED])


def parse_spec(spec: str) -> tuple[str, dict]:
    """``name[:key=value,…]`` → the registered name and its settings (values as JSON, else text)."""
    name, _, settings = spec.partition(":")
    if name.endswith(".pt"):
        if not Path(name).is_file():
            raise KeyError(f"no policy checkpoint at {name!r}")
    elif name not in POLICIES:
        raise KeyError(f"unknown policy {name!r}; registered: {', '.join(POLICIES)}")
    if settings and name in SCRIPTED:
        raise ValueError(f"policy {name!r} takes no settings (got {settings!r})")
    overrides = {}
    for item in filter(None, settings.split(",")):
        key, equals, value = item.partition("=")
        if not equals:
            raise ValueError(f"policy setting {item!r} of {spec!r} is not key=value")
        try:
            overrides[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key.strip()] = value
    return name, overrides


def make_policy(spec: str) -> Policy:
    """A fresh policy by name or spec; ``KeyError`` lists the registered names, ``ValueError``
    names a malformed or invalid setting."""
    name, overrides = parse_spec(spec)
    if name in SCRIPTED:
        return SCRIPTED[name]()
    if name == "vs":
        from ultradp.policies.visual_servo import VisualServoPolicy

        return VisualServoPolicy.from_file(overrides=overrides, name=spec)
    from ultradp.policies.learned import LearnedPolicy

    if name.endswith(".pt"):
        return LearnedPolicy(Path(name), overrides, name=spec)
    return LearnedPolicy(checkpoint_path(name), {**LEARNED[name][1], **overrides}, name=spec)


def checkpoint_path(name: str) -> Path:
    """The shipped checkpoint a learned policy loads."""
    return CHECKPOINTS_DIR / f"{LEARNED[name][0]}.pt"
