"""The scripted sonographer (``expert``): the demonstrator of docs/expert.md.

It has oracle access (``bind(oracle)``) to the trial's per-frame ground truth and records in
the data-collection mode: its chunks are the sonographer's intended hand motion, relative
poses in the probe frame. Every number below is the behaviour model's (docs/expert.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ultradp.control.actions import ACTION_DIM, IDENTITY_POSE, OBSERVATION_DT_S
from ultradp.geometry import rot_x
from ultradp.policies.base import Demonstrator, PolicyOutput
from ultradp.robot_description import TOOL
from ultradp.sim.env import Observation, Oracle
from ultradp.task import CENTRED_FRACTION_OF_WIDTH, CONTACT_CLEAR

BEHAVIOUR = "2026-12-24"  # the date of the behaviour model's latest change (docs/expert.md, "Changes")
STRATEGIES = ("press harder", "tilt", "slide back")
STRATEGY_SHARES = (0.4, 0.3, 0.3)
DEGRADED_FOR_S = 0.3  # before a correction is drawn
CORRECTION_S = 1.0
PRESS_EXTRA_N = 1.2
TILT_RAD = math.radians(4.0)
SLIDE_BACK_M = 0.005
ALIGN_STEP_M = 0.003  # per Δt while aligning in the air
LAPSES_PER_MIN = 2.0
LAPSE_RECOVERY_S = 1.5  # a roll slip levels out with this time constant
MAX_ROLL_RATE_RAD_S = 0.2  # how fast a hand rolls the probe (the face swings about the grip)
CHEST_CLEARANCE_M = 0.005  # the probe's housing kept this far from the chest
CLEAR_CHEST_STEP_M = 0.001  # per executed action: up the neck, away from the chest, while approaching
JAW_CLEARANCE_M = 0.005  # the scan ends where the housing comes this close to the head
OVERRUN_M = 0.003  # past its stop margin by more than this, the plane is brought back before the scan ends
RETURN_SPEED_M_S = 0.005  # caudally, while bringing the plane back to the bifurcation
MAX_KEPT_ROLL_RAD = math.radians(12.0)  # the most roll kept from tilts that restored the contact


@dataclass(frozen=True)
class ExpertStyle:
    """One scan's way of scanning (drawn from the seed)."""

    speed_m_s: float
    force_n: float
    centring_gain: float
    lateral_bias_m: float
    roll_rad: float
    stop_margin_m: float
    settle_s: float
    start_s_m: float  # where along the CCA it makes contact (above the clavicle)
    tremor_m_per_sqrt_s: float = 0.0004

    @classmethod
    def draw(cls, rng: np.random.Generator) -> ExpertStyle:
        return cls(
            speed_m_s=float(rng.uniform(0.002, 0.004)),
            force_n=float(rng.uniform(1.5, 4.0)),
            centring_gain=float(rng.uniform(0.3, 0.6)),
            lateral_bias_m=float(rng.normal(0.0, 0.0005)),
            roll_rad=float(rng.normal(0.0, math.radians(2.0))),
            stop_margin_m=float(rng.uniform(0.0, 0.005)),
            settle_s=float(rng.uniform(0.5, 1.5)),
            start_s_m=float(rng.uniform(0.02, 0.03)),
        )


def _action(dx: float = 0.0, dy: float = 0.0, roll: float = 0.0, force: float = 0.0) -> np.ndarray:
    action = np.zeros(ACTION_DIM)
    action[:9] = IDENTITY_POSE
    action[:3] = (dx, dy, 0.0)
    if roll:
        R = rot_x(roll)
        action[3:9] = np.concatenate([R[:, 0], R[:, 1]])
    action[11] = force
    return action


class ExpertPolicy(Demonstrator):
    name = "expert"  # its scans are recorded in the data-collection mode (docs/expert.md)
    hand = 0  # which of the seed's streams draws its style, hand noise and lapses

    def __init__(self, horizon: int = 16, n_exec: int = 4):
        self.horizon = horizon
        self.n_exec = n_exec
        self.oracle: Oracle | None = None
        self.reset(None)

    def bind(self, oracle: Oracle) -> None:
        self.oracle = oracle

    def reset(self, seed: int | None) -> None:
        stream = [0xE4, 0x9E] + ([] if seed is None else [seed]) + ([self.hand] if self.hand else [])
        self._rng = np.random.default_rng(np.random.SeedSequence(stream))
        self.style = ExpertStyle.draw(self._rng)
        self.phase = "align"
        self._since = 0.0
        self._degraded_since: float | None = None
        self._correction: tuple[str, float] | None = None  # (strategy, start time)
        self._tilt_sign = 1.0
        self._contact_lost = False  # whether the array was partly off the skin when the correction began
        self._roll = 0.0  # roll applied so far, relative to the start of the ascent
        self._kept_roll = 0.0  # of tilts that restored the contact: the hand keeps that angle
        self._bifurcation_seen = False  # whether the image has shown the bifurcation in this scan
        self.corrections: list[tuple[float, str]] = []
        times = np.cumsum(self._rng.exponential(60.0 / LAPSES_PER_MIN, size=16))
        self._lapses: list[tuple[float, str, float]] = []  # (start, "slip" | "roll", signed size)
        for t in times[times < 90.0]:
            sign = float(self._rng.choice([-1.0, 1.0]))
            if self._rng.uniform() < 0.5:
                self._lapses.append((float(t), "slip", sign * float(self._rng.uniform(0.004, 0.006))))
            else:
                self._lapses.append(
                    (float(t), "roll", sign * float(self._rng.uniform(math.radians(6), math.radians(9))))
                )
        self._lapse_index = 0

    def settings(self) -> dict:
        """Which behaviour model it scans with: records of an earlier one are run again."""
        return {"behaviour": BEHAVIOUR}

    def diagnostics(self) -> dict:
        """What the recorder keeps of the expert: its style, every correction and every lapse
        that began during the scan (its time in s, kind, and size in m or rad)."""
        lapses = [{"t": t, "kind": k, "size": v} for t, k, v in self._lapses[: self._lapse_index]]
        return {
            "style": vars(self.style),
            "corrections": [{"t": t, "strategy": s} for t, s in self.corrections],
            "lapses": lapses,
        }

    # ------------------------------------------------------------------ the scan
    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        if self.oracle is None:
            raise RuntimeError("the expert needs its oracle: call bind(oracle) after reset")
        obs, truth, st = history[-1], self.oracle.truth, self.style
        t = obs.t
        error = truth.cca_lateral_m - st.lateral_bias_m  # Δy that centres the artery (docs/control.md)
        if self.phase == "align":  # in the air: over the artery, at the start height
            along = st.start_s_m - truth.plane_s_m
            if abs(error) <= 0.001 and abs(along) <= 0.002:
                self.phase, self._since = "approach", t
            else:
                steps = np.clip([along, error], -ALIGN_STEP_M, ALIGN_STEP_M)
                return PolicyOutput(self._chunk([_action(dx=float(steps[0]), dy=float(steps[1]))]))
        if self.phase == "approach":
            if obs.wrench[2] >= 0.8 * st.force_n:
                self.phase, self._since = "settle", t
            elif self.oracle.clearance_m("torso") < CHEST_CLEARANCE_M:  # the chest is in the way: further up
                step = _action(dx=CLEAR_CHEST_STEP_M, force=st.force_n)
                return PolicyOutput(self._chunk([step] * self.n_exec, force=st.force_n))
            return PolicyOutput(self._chunk([], force=st.force_n))
        if self.phase == "settle":
            if t - self._since >= st.settle_s:
                self.phase = "ascend"
            return PolicyOutput(self._chunk([], force=st.force_n))
        self._bifurcation_seen |= truth.bifurcation_in_view
        overrun = truth.bifurcation_offset_m - st.stop_margin_m
        if overrun > OVERRUN_M and self.oracle.clearance_m("torso") >= CHEST_CLEARANCE_M:
            return PolicyOutput(self._come_back(error))  # the plane ran past the bifurcation: back down to it
        if self._bifurcation_seen and overrun >= 0.0:
            return PolicyOutput(None, done=True)
        if self.oracle.clearance_m("head") < JAW_CLEARANCE_M:  # at the jaw: no further up the neck
            return PolicyOutput(None, done=True)
        return PolicyOutput(self._ascend(obs, truth, error))

    def _come_back(self, error: float) -> np.ndarray:
        """Caudally at RETURN_SPEED_M_S, still centring, at the preferred force: the plane went
        further past the bifurcation than the sonographer meant to stop (docs/expert.md, "Stop")."""
        st, dx = self.style, -RETURN_SPEED_M_S * OBSERVATION_DT_S
        actions = [
            _action(dx=dx, dy=st.centring_gain * error / self.n_exec, force=st.force_n) for _ in range(self.n_exec)
        ]
        return self._chunk(actions, force=st.force_n, dx=dx)

    def _ascend(self, obs: Observation, truth, error: float) -> np.ndarray:
        st = self.style
        force = st.force_n + 1.5 * (1.0 - truth.contact_fraction)
        self._update_correction(obs, truth, error)
        dx, tilt = st.speed_m_s * OBSERVATION_DT_S, 0.0
        if self._correction is not None:
            kind, _ = self._correction
            if kind == "press harder":
                force += PRESS_EXTRA_N
            elif kind == "tilt":
                tilt = self._tilt_sign * TILT_RAD
            elif self.oracle.clearance_m("torso") >= CHEST_CLEARANCE_M:  # slide back, unless at the chest
                dx = -SLIDE_BACK_M * OBSERVATION_DT_S / CORRECTION_S
        slip, roll_slip = self._lapses_at(obs.t)
        goal = st.roll_rad + self._kept_roll + tilt + roll_slip  # the probe's roll relative to the start of the ascent
        step = MAX_ROLL_RATE_RAD_S * OBSERVATION_DT_S * self.n_exec  # over this chunk's executed actions
        roll = float(np.clip(goal - self._roll, -step, step))
        self._roll += roll
        force = float(np.clip(force, 1.0, 5.0))
        actions = []
        for k in range(self.n_exec):
            tremor = self._rng.normal(0.0, st.tremor_m_per_sqrt_s) * math.sqrt(OBSERVATION_DT_S)
            dy = st.centring_gain * error / self.n_exec + tremor + (slip if k == 0 else 0.0)
            actions.append(_action(dx=dx, dy=dy, roll=roll if k == 0 else 0.0, force=force))
        return self._chunk(actions, force=force, dx=dx)

    def _lapses_at(self, t: float) -> tuple[float, float]:
        """The hand's lapses (docs/expert.md): a lateral slip (m) starting now, and the roll
        (rad) left of roll slips, which level out with LAPSE_RECOVERY_S."""
        slip = 0.0
        while self._lapse_index < len(self._lapses) and self._lapses[self._lapse_index][0] <= t:
            start, kind, size = self._lapses[self._lapse_index]
            if kind == "slip":
                slip += size
            self._lapse_index += 1
        roll = sum(
            size * math.exp(-(t - start) / LAPSE_RECOVERY_S)
            for start, kind, size in self._lapses[: self._lapse_index]
            if kind == "roll"
        )
        return slip, roll

    def _tilt_direction(self, obs: Observation, error: float) -> float:
        """+1 rolls the probe's +y edge into the skin (about +x); toward the side whose
        columns went black, else away from the artery's side."""
        dark = obs.us.max(axis=0) == 0
        half = len(dark) // 2
        left, right = dark[:half].sum(), dark[half:].sum()
        if left != right:
            return 1.0 if right > left else -1.0
        return -1.0 if error > 0 else 1.0

    def _update_correction(self, obs: Observation, truth, error: float) -> None:
        t = obs.t
        centred = truth.cca_in_image and abs(truth.cca_lateral_m) <= CENTRED_FRACTION_OF_WIDTH * TOOL.face_length_m
        degraded = not (centred and truth.contact_fraction >= CONTACT_CLEAR)
        if self._correction is not None:
            if t - self._correction[1] < CORRECTION_S - 1e-9:
                return
            restored = self._contact_lost and truth.contact_fraction >= CONTACT_CLEAR
            if self._correction[0] == "tilt" and restored:  # the tilt brought the array back: kept
                kept = self._kept_roll + self._tilt_sign * TILT_RAD
                self._kept_roll = float(np.clip(kept, -MAX_KEPT_ROLL_RAD, MAX_KEPT_ROLL_RAD))
            self._correction, self._degraded_since = None, None
        if not degraded:
            self._degraded_since = None
            return
        self._degraded_since = t if self._degraded_since is None else self._degraded_since
        if t - self._degraded_since >= DEGRADED_FOR_S - 1e-9:
            kind = STRATEGIES[int(self._rng.choice(len(STRATEGIES), p=STRATEGY_SHARES))]
            self._correction = (kind, t)
            self._tilt_sign = self._tilt_direction(obs, error)
            self._contact_lost = truth.contact_fraction < CONTACT_CLEAR
            self.corrections.append((t, kind))

    def _chunk(self, actions: list[np.ndarray], force: float = 0.0, dx: float = 0.0) -> np.ndarray:
        """The plan: the given actions, then the same motion continued, H actions in all."""
        rest = [_action(dx=dx, force=force) for _ in range(self.horizon - len(actions))]
        return np.stack(actions + rest)[: self.horizon]


class ReseededExpert(ExpertPolicy):
    """The same sonographer with another hand: its style, hand noise and lapses drawn from
    another stream of the trial's seed, the trial (subject, placement, start, sensor noise) the
    same. Its SSIM with the ``expert``'s video of the trial is the metric's ceiling: how alike two
    scans of one subject by the demonstrator are (docs/evaluation.md)."""

    name = "expert-reseeded"
    hand = 1
