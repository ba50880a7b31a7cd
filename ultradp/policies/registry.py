"""Policies by name, as the CLI, the evaluation harness and the console ask for them.

Learned policies load their shipped checkpoint (``ultradp/models/weights/<recipe>.pt``) when
made; variants that differ only in how they run (guidance off) share a checkpoint. The
visual-servoing baseline loads its calibrated and tuned parameters (``weights/vs.json``). A
learned policy's or ``vs``'s name may carry settings (fields of
:class:`~ultradp.policies.settings.InferenceConfig`, of
:class:`~ultradp.policies.settings.VSConfig`) after a colon,
``ultradp:kappa=1.0,inference_steps=4``; the whole spec is the policy's name, so trials of
two settings stay apart in an evaluation. A path to a policy checkpoint (``….pt``, e.g. a
training run's snapshot ``runs/train-ultradp/policy-e050.pt``) names that checkpoint, settings
allowed the same way.

:func:`make_policy` builds a policy; :func:`describe` validates a spec as it would and says
what the spec names (its kind and checkpoint file's hash) without building anything or
importing torch: the console's web process describes, only its robot and policy processes build.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ultradp.documents import file_sha256
from ultradp.policies.base import Demonstrator, Policy
from ultradp.policies.expert import ExpertPolicy, ReseededExpert
from ultradp.policies.scripted import ScriptedConfig, ScriptedPolicy
from ultradp.policies.settings import InferenceConfig, VSConfig

CHECKPOINTS_DIR = Path(__file__).resolve().parents[1] / "models" / "weights"

# name → (recipe whose shipped checkpoint it loads, the inference settings it fixes)
LEARNED: dict[str, tuple[str, dict]] = {
    "ultradp": ("ultradp", {}),
    "ultradp-no-guidance": ("ultradp", {"guidance": False}),
    "ultradp-wide": ("ultradp-wide", {}),  # the wide recipe: demonstrations over the whole accepted range
    "ultradp-no-wrench": ("ultradp-no-wrench", {}),
    "ultradp-no-pose": ("ultradp-no-pose", {}),
    "ultradp-no-wrench-pose": ("ultradp-no-wrench-pose", {}),
    "bc": ("bc", {}),
}
SCRIPTED: dict[str, Callable[[], Policy]] = {
    "scripted": ScriptedPolicy,
    "expert": ExpertPolicy,
    "expert-reseeded": ReseededExpert,
}
CONFIGURED = ("vs",)  # made from a parameters document, settings allowed
SETTABLE_SCRIPTED = ("scripted",)  # scripted, settings (ScriptedConfig fields) allowed
POLICIES = sorted([*SCRIPTED, *CONFIGURED, *LEARNED])
# The product's policy: what a console scan or `ultradp scan` runs when none is named. The paper's
# recipe (`ultradp`) stays the reproduction; the wide recipe generalises better on the
# `validation-wide` population (docs/decisions.md, decision 72).
PRODUCT_POLICY = "ultradp-wide"


def parse_spec(spec: str) -> tuple[str, dict]:
    """``name[:key=value,…]`` → the registered name and its settings (values as JSON, else text)."""
    name, _, settings = spec.partition(":")
    if name.endswith(".pt"):
        if not Path(name).is_file():
            raise KeyError(f"no policy checkpoint at {name!r}")
    elif name not in POLICIES:
        raise KeyError(f"unknown policy {name!r}; registered: {', '.join(POLICIES)}")
    if settings and name in SCRIPTED and name not in SETTABLE_SCRIPTED:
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


def _scripted_config(spec: str, overrides: dict) -> ScriptedConfig:
    return ScriptedConfig.from_dict(overrides, source=f"settings of policy {spec!r}")


def make_policy(spec: str) -> Policy:
    """A fresh policy by name or spec; ``KeyError`` lists the registered names, ``ValueError``
    names a malformed or invalid setting."""
    name, overrides = parse_spec(spec)
    if name == "scripted":
        return ScriptedPolicy(_scripted_config(spec, overrides), name=spec)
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


@dataclass(frozen=True)
class PolicyDescription:
    """What a valid spec names: its registered name (or checkpoint path), its kind, and for a
    learned policy the checkpoint file and that file's sha256 (as the built policy's
    ``checkpoint_hash``)."""

    spec: str
    name: str
    kind: Literal["scripted", "demonstrator", "vs", "learned"]
    checkpoint: Path | None = None
    checkpoint_hash: str | None = None


def describe(spec: str) -> PolicyDescription:
    """The spec checked as :func:`make_policy` checks it — ``KeyError`` for an unknown name or a
    missing checkpoint, ``ValueError`` for a malformed or invalid setting — without building it."""
    name, overrides = parse_spec(spec)
    if name == "scripted":
        _scripted_config(spec, overrides)
    if name in SCRIPTED:
        kind = "demonstrator" if issubclass(SCRIPTED[name], Demonstrator) else "scripted"
        return PolicyDescription(spec, name, kind)
    if name == "vs":
        VSConfig.from_dict(overrides, source=f"settings of policy {spec!r}")
        return PolicyDescription(spec, name, "vs")
    path = Path(name) if name.endswith(".pt") else checkpoint_path(name)
    if not path.is_file():
        raise KeyError(f"no policy checkpoint at {path}")
    InferenceConfig.from_dict({**LEARNED.get(name, ("", {}))[1], **overrides}, source=f"settings of policy {spec!r}")
    return PolicyDescription(spec, name, "learned", path, file_sha256(path))
