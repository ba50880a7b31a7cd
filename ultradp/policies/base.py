"""The one Policy protocol (docs/architecture.md).

A policy sees the latest observations (oldest first; at most ``HISTORY_LENGTH``, so that a
scan's memory does not grow with its length) and returns a chunk of H actions
(H × 15: relative pose, 9, and wrench, 6; docs/control.md) or ``done``. The loop executes the first
``n_exec`` actions and asks again. Policies see only observations: never ground truth, never
the subject document.

Demonstrators are the one exception, by design: the scripted sonographer (``expert``) also
has ``bind(oracle)``, which the loop calls after ``reset`` to hand it the trial's ground truth,
and a ``mode`` (``"data_collection"``) in which its scans are recorded. A policy that learns
has neither.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ultradp.control.actions import ACTION_DIM
from ultradp.sim.env import Observation

HISTORY_LENGTH = 16  # the most observations a policy is shown: the latest 1.6 s
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # no motion, 6-D rotation of I


@dataclass(frozen=True)
class PolicyOutput:
    """A chunk (H × 15) or the decision to stop."""

    actions: np.ndarray | None
    done: bool = False


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, seed: int | None) -> None:
        """Start a new scan (the seed makes a stochastic policy repeatable)."""

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        """The next chunk, or done, from the latest observations (at most ``HISTORY_LENGTH``)."""


def constant_chunk(horizon: int, translation: np.ndarray, force_n: float) -> np.ndarray:
    """H actions each moving by ``translation`` (probe frame, m) and requesting ``force_n``."""
    chunk = np.zeros((horizon, ACTION_DIM))
    chunk[:, :9] = IDENTITY_POSE
    chunk[:, :3] = translation
    chunk[:, 11] = force_n
    return chunk
