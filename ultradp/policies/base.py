"""The one Policy interface (docs/architecture.md): everything a policy's author implements or
may override, with its defaults, in this file.

A policy sees the latest observations (oldest first; at most ``HISTORY_LENGTH``, so that a
scan's memory does not grow with its length) and returns a chunk of H actions
(H × 15: relative pose, 9, and wrench, 6; docs/control.md) or ``done``. The loop executes the first
``n_exec`` actions and asks again. Policies see only observations: never ground truth, never
the subject document.

A :class:`Policy` implements ``reset`` and ``act``; the scan loop (``ultradp.scan``), the
evaluation harness, the policy process (``ultradp.policies.remote``) and the console read the
other members, whose defaults below suit a policy without a checkpoint, configuration or
diagnostics. :class:`Demonstrator` is the one exception to "observations only", by design: the
scripted sonographer (``expert``) is handed the trial's ground truth by ``bind(oracle)``, which
the loop calls after ``reset``, and its scans are recorded in the ``data_collection`` mode. A
policy that learns is never a demonstrator. :class:`PolicyWrapper` is the base of a policy that
changes another's answers (the injected faults) and forwards everything else; the loop finds
a demonstrator through its wrappers (:func:`demonstrator`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from ultradp.control.actions import ACTION_DIM, IDENTITY_POSE
from ultradp.sim.env import EnvConfig, Observation, Oracle

HISTORY_LENGTH = 16  # the most observations a policy is shown: the latest 1.6 s


@dataclass(frozen=True)
class PolicyOutput:
    """A chunk (H × 15) or the decision to stop."""

    actions: np.ndarray | None
    done: bool = False


class Policy(ABC):
    """Base of every policy. ``name`` is the spec it was made from (``ultradp:kappa=1.0``), so that
    trials of two settings stay apart."""

    name: str
    mode: str | None = None  # the EnvConfig.mode its scans run in; None: the configuration's
    checkpoint_hash: str | None = None  # sha256 of the checkpoint file its weights came from
    inherited_settings: tuple[str, ...] = ()  # inference settings not chosen on validation for its weights
    n_exec: int = EnvConfig.model_fields["n_exec"].default  # actions it expects executed per chunk
    last_diagnostics: Mapping[str, Any] = MappingProxyType({})  # of the latest act (e.g. landmark_column)

    @abstractmethod
    def reset(self, seed: int | None) -> None:
        """Start a new scan (the seed makes a stochastic policy repeatable)."""

    @abstractmethod
    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        """The next chunk, or done, from the latest observations (at most ``HISTORY_LENGTH``)."""

    def recorded_config(self) -> dict[str, Any] | None:
        """Its configuration as plain JSON, kept with every scan's recording; None: it has none."""
        return None

    def diagnostics(self) -> dict[str, Any] | None:
        """What it reports of a finished scan, kept with the recording and its evaluation record:
        by default why it ended (``last_diagnostics["stop"]``: bifurcation, advance, neck length,
        no skin) when it ended on its own; None: nothing."""
        return {"stop": self.last_diagnostics["stop"]} if "stop" in self.last_diagnostics else None

    def settings(self) -> dict[str, Any] | None:
        """The settings it acts with (plain JSON: a learned policy's inference settings, VS's
        parameters and gains), kept with every evaluation record; None: it has none."""
        return None

    def close(self) -> None:
        """Release what it holds (a process, a file); the default holds nothing."""
        return None


class Demonstrator(Policy):
    """A policy that is handed the trial's ground truth: it runs in the scan's own process
    (never :class:`~ultradp.policies.remote.RemotePolicy`), and its scans are recorded."""

    mode = "data_collection"

    @abstractmethod
    def bind(self, oracle: Oracle) -> None:
        """Take the trial's ground truth (called by the loop after ``reset``)."""


class PolicyWrapper(Policy):
    """A policy that answers through ``inner``: every member forwards to it, ``act`` and ``reset``
    included; a subclass overrides what it changes. A wrapped demonstrator still gets its ground
    truth (:func:`demonstrator`)."""

    def __init__(self, inner: Policy):
        self.inner = inner
        self.name = inner.name

    mode = property(lambda self: self.inner.mode)
    checkpoint_hash = property(lambda self: self.inner.checkpoint_hash)
    inherited_settings = property(lambda self: self.inner.inherited_settings)
    n_exec = property(lambda self: self.inner.n_exec)
    last_diagnostics = property(lambda self: self.inner.last_diagnostics)

    def reset(self, seed: int | None) -> None:
        self.inner.reset(seed)

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        return self.inner.act(history)

    def recorded_config(self) -> dict[str, Any] | None:
        return self.inner.recorded_config()

    def settings(self) -> dict[str, Any] | None:
        return self.inner.settings()

    def diagnostics(self) -> dict[str, Any] | None:
        return self.inner.diagnostics()

    def close(self) -> None:
        self.inner.close()


def demonstrator(policy: Policy) -> Demonstrator | None:
    """The demonstrator that ``policy`` is or wraps (the loop binds it to the trial's ground
    truth); None for every other policy."""
    while isinstance(policy, PolicyWrapper):
        policy = policy.inner
    return policy if isinstance(policy, Demonstrator) else None


def constant_chunk(horizon: int, translation: np.ndarray, force_n: float) -> np.ndarray:
    """H actions each moving by ``translation`` (probe frame, m) and requesting ``force_n``."""
    chunk = np.zeros((horizon, ACTION_DIM))
    chunk[:, :9] = IDENTITY_POSE
    chunk[:, :3] = translation
    chunk[:, 11] = force_n
    return chunk
