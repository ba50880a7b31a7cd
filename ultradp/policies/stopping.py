"""When a scan is over: the bifurcation stop (docs/policy.md, "Stopping"), read by the learned
policies and by the visual-servoing baseline.

The scan ends at the carotid bifurcation, and the landmark network's bifurcation heads read it
from each B-mode frame: the probability that the image shows it (two separate arterial lumens)
and the image plane's offset along the CCA to it (m, clipped to ±15 mm). :class:`BifurcationStop`
reads every frame of the scan once, in time order, and says ``done`` once ``stop_frames``
consecutive frames are *at the bifurcation* — the in-view probability at least
``stop_probability``, or the offset at least ``stop_offset_m`` — after the probe has been in
contact (F_z above ``contact_n``) for ``min_scan_s``. Only what the policy observes enters:
never the ground truth.

:class:`AdvanceStop` is the rule it replaced, kept as a named alternative
(``stop_rule = "advance"``): done when the predicted chunk's advance along the neck and the
probe axis stays below ``stop_motion_m`` for ``stop_patience`` consecutive queries, after the
same time in contact.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np


class _ContactClock:
    """Simulated time since the probe first pressed with more than ``contact_n`` (s)."""

    def __init__(self, contact_n: float):
        self.contact_n = contact_n
        self.since: float | None = None

    def update(self, t: float, fz_n: float) -> float:
        if self.since is None and fz_n > self.contact_n:
            self.since = t
        return t - self.since if self.since is not None else 0.0


class BifurcationStop:
    """The detector's stop: see the module docstring. One instance per scan (``reset``)."""

    def __init__(
        self, stop_probability: float, stop_offset_m: float, stop_frames: int, min_scan_s: float, contact_n: float
    ):
        self.stop_probability, self.stop_offset_m = stop_probability, stop_offset_m
        self.stop_frames, self.min_scan_s, self.contact_n = stop_frames, min_scan_s, contact_n
        self.reset()

    @classmethod
    def from_config(cls, config) -> BifurcationStop:
        """From a :class:`ultradp.policies.settings.BifurcationStopConfig` (a policy's settings)."""
        return cls(
            config.stop_probability, config.stop_offset_m, config.stop_frames, config.min_scan_s, config.contact_n
        )

    def reset(self) -> None:
        self.read_until: float | None = None  # the time of the newest frame read (s)
        self.run = 0  # consecutive frames at the bifurcation
        self.done = False
        self._clock = _ContactClock(self.contact_n)

    def unread(self, times: list[float]) -> list[int]:
        """Which of these frame times (oldest first) have not been read yet."""
        return [i for i, t in enumerate(times) if self.read_until is None or t > self.read_until]

    def read(self, history: Sequence, heads: Callable[[list], list[tuple[float, float]]]) -> bool:
        """Read every observation of ``history`` (oldest first) not read yet, once: ``heads`` gives
        each of those its (probability, offset m) reading; whether the scan is over."""
        unread = [history[i] for i in self.unread([o.t for o in history])]
        if unread:
            for o, (probability, offset_m) in zip(unread, heads(unread), strict=True):
                self.update(o.t, float(o.wrench[2]), probability, offset_m)
        return self.done

    def update(self, t: float, fz_n: float, probability: float, offset_m: float) -> bool:
        """Read one frame (time s, measured F_z N, the heads' probability and offset m); whether
        the scan is over."""
        self.read_until = t
        in_contact_s = self._clock.update(t, fz_n)
        at_bifurcation = bool(np.isfinite(probability) and np.isfinite(offset_m)) and (
            probability >= self.stop_probability or offset_m >= self.stop_offset_m
        )
        self.run = self.run + 1 if at_bifurcation else 0
        self.done = self.done or (in_contact_s >= self.min_scan_s and self.run >= self.stop_frames)
        return self.done


class AdvanceStop:
    """The predicted-advance stop: see the module docstring. One instance per scan (``reset``)."""

    def __init__(self, stop_motion_m: float, stop_patience: int, min_scan_s: float, contact_n: float):
        self.stop_motion_m, self.stop_patience = stop_motion_m, stop_patience
        self.min_scan_s, self.contact_n = min_scan_s, contact_n
        self.reset()

    def reset(self) -> None:
        self.still = 0
        self._clock = _ContactClock(self.contact_n)

    def update(self, t: float, fz_n: float, actions: np.ndarray) -> bool:
        """Read one query's latest observation (time s, F_z N) and its chunk (H × 15)."""
        in_contact_s = self._clock.update(t, fz_n)
        motion = float(np.linalg.norm(actions[:, [0, 2]].sum(axis=0)))  # probe x and z, not the lateral y
        self.still = self.still + 1 if motion < self.stop_motion_m else 0
        return in_contact_s >= self.min_scan_s and self.still >= self.stop_patience
