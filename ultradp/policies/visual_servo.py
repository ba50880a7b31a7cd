"""The visual-servoing baseline (``vs``) the paper compares with, after Yan et al. (IROS 2024).

A finite-state scan driven by a model of the neck, plus image-space servoing, with the same
controller, the same start and the same landmark network as every policy:

- **align** (in the air): move by the model's target offset, from the start pose to above
  the artery's usual contact point (home probe frame, x cranial, y lateral);
- **approach**: request the contact force; the controller descends (docs/control.md) until F_z
  reaches ``contact_fraction`` of it; descending more than the model's ``z_offset_m`` plus
  ``z_margin_m`` without contact ends the scan (the model has lost the neck);
- **settle**, then **ascend** along the model's artery angle (in the home probe frame's x–y
  plane) at ``speed_m_s``, adding, when the landmark network finds the artery at column u, the
  lateral motion ``servo_gain · a·(u − u_c)`` per chunk (a the lateral pixel spacing: the Δy*
  of docs/control.md that centres it);
- **stop** when the landmark network's bifurcation heads see the bifurcation (the bifurcation
  stop of :mod:`ultradp.policies.stopping`, the learned policies' rule, with VS's own tuned
  ``stop_*`` and ``min_scan_s`` settings), or, where it never does, at the model's top of the neck:
  ``neck_length_m`` of ascent from the contact point (on a shorter neck, the jaw).

The model's parameters — artery angle, target offsets, neck length, z offset — are calibrated
on the training subjects' demonstrations and averaged (:func:`calibrate`, as the paper did),
then its gains and stop are tuned on the validation population with the same budget as UltraDP
(``ultradp tune --policy vs``); both records live in ``ultradp/models/weights/vs.json``.
It reads only its observations: pose, wrench and the ultrasound image.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ultradp.control.actions import OBSERVATION_DT_S
from ultradp.geometry import matrix_from_rot6d
from ultradp.models.landmark import Landmark, LandmarkDetector
from ultradp.policies.base import Policy, PolicyOutput, constant_chunk
from ultradp.policies.settings import VSConfig
from ultradp.policies.stopping import BifurcationStop
from ultradp.robot_description import TOOL
from ultradp.sim.env import Observation
from ultradp.task import CONTACT_CLEAR

PARAMETERS_PATH = Path(__file__).resolve().parents[1] / "models" / "weights" / "vs.json"
FORMAT = "ultradp.vs/1"
CALIBRATED = ("artery_angle_rad", "target_offset_x_m", "target_offset_y_m", "neck_length_m", "z_offset_m")
ALIGN_STEP_M = 0.003  # per Δt while aligning in the air


def _frame(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation (world) of a 9-D pose."""
    return np.asarray(pose[:3], float), matrix_from_rot6d(np.asarray(pose[3:9], float))


class VisualServoPolicy(Policy):
    """The FSM of the module docstring."""

    mode = "autonomous"

    def __init__(self, config: VSConfig = VSConfig(), name: str = "vs", landmark: LandmarkDetector | None = None):
        self.config = config
        self.name = name
        self.n_exec = config.n_exec
        self.detector = landmark or LandmarkDetector()
        self.width = self.detector.shape[1]
        self.spacing_m = TOOL.face_length_m / self.width
        self.reset(None)

    @classmethod
    def from_file(cls, path: Path = PARAMETERS_PATH, overrides: dict | None = None, name: str = "vs"):
        """The shipped (or given) parameters, with ``overrides`` (VSConfig fields) over them."""
        document = read_parameters(path)
        config = VSConfig.from_dict(
            {**document["parameters"], **(overrides or {})}, source=f"visual-servoing parameters of {path.name}"
        )
        return cls(config, name=name)

    def recorded_config(self) -> dict[str, Any]:
        return self.config.model_dump(mode="json")

    def settings(self) -> dict[str, Any]:
        """Its whole model and gains: what its parameters file gives, and the spec's overrides."""
        return self.config.model_dump(mode="json")

    def reset(self, seed: int | None) -> None:
        self.phase = "align"
        self.last_diagnostics: dict = {}  # the latest detection and, at the end, the stop (the console's view)
        self._home: tuple[np.ndarray, np.ndarray] | None = None
        self._contact: np.ndarray | None = None  # position at contact (world)
        self._since = 0.0
        self.bifurcation_stop = BifurcationStop.from_config(self.config)
        self._newest: Landmark | None = None  # the newest frame's detection

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        cfg, obs = self.config, history[-1]
        if not (np.all(np.isfinite(obs.pose)) and np.all(np.isfinite(obs.wrench))):
            return self._refuse("non-finite observation")
        position, R = _frame(obs.pose)
        if self._home is None:
            self._home = (position, R)
        home_p, home_R = self._home
        from_home = home_R.T @ (position - home_p)  # home probe frame
        if self.phase == "align":
            error = np.array([cfg.target_offset_x_m, cfg.target_offset_y_m]) - from_home[:2]
            if np.all(np.abs(error) <= 0.001):
                self.phase = "approach"
            else:
                step_world = home_R @ np.array([*np.clip(error, -ALIGN_STEP_M, ALIGN_STEP_M), 0.0])
                # The step spread over every action: whichever n_exec consecutive ones run (a paced
                # loop skips those whose time has passed; decision 50), they move by it, then it asks again.
                return PolicyOutput(constant_chunk(cfg.horizon, self._in_probe(R, step_world) / cfg.n_exec, 0.0))
        if self.phase == "approach":
            if obs.wrench[2] >= cfg.contact_fraction * cfg.force_n:
                self.phase, self._since, self._contact = "settle", obs.t, position
            elif from_home[2] > cfg.z_offset_m + cfg.z_margin_m:
                return self._stop("no skin")  # no skin where the model puts it
            return PolicyOutput(constant_chunk(cfg.horizon, np.zeros(3), cfg.force_n))
        landmark = self._read_frames(history)
        if self.phase == "settle":
            if obs.t - self._since >= cfg.settle_s:
                self.phase = "ascend"
            return PolicyOutput(constant_chunk(cfg.horizon, np.zeros(3), cfg.force_n))
        if self.bifurcation_stop.done:
            return self._stop("bifurcation")
        heading = home_R @ np.array([math.cos(cfg.artery_angle_rad), math.sin(cfg.artery_angle_rad), 0.0])
        if (position - self._contact) @ heading >= cfg.neck_length_m:
            return self._stop("neck length")  # never saw the bifurcation: up to the model's top of the neck
        step = self._in_probe(R, heading * cfg.speed_m_s * OBSERVATION_DT_S)
        chunk = constant_chunk(cfg.horizon, step, cfg.force_n)
        if landmark is not None and landmark.found:  # image-space servoing: centre the artery over the executed actions
            centring_m = self.spacing_m * (landmark.column - (self.width - 1) / 2)  # Δy* (docs/control.md)
            chunk[: cfg.n_exec, 1] += cfg.servo_gain * centring_m / cfg.n_exec
        return PolicyOutput(chunk) if np.all(np.isfinite(chunk)) else self._refuse("non-finite chunk")

    def _read_frames(self, history: Sequence[Observation]) -> Landmark | None:
        """From the first query in contact on (settle and ascent), detect on every frame of the
        history not read yet, each once (the approach's backlog included, as the learned policies
        read every frame they are shown), feeding the bifurcation stop; the newest frame's detection."""

        def heads(unread: list[Observation]) -> list[tuple[float, float]]:
            readings = self.detector.detect_batch(np.stack([o.us for o in unread]))
            self._newest = newest = readings[-1]
            self.last_diagnostics = {
                "landmark_found": newest.found,
                "landmark_column": newest.column if newest.found else None,
                "bifurcation_probability": newest.bifurcation_probability,
                "bifurcation_offset_m": newest.bifurcation_offset_m,
            }
            return [(r.bifurcation_probability, r.bifurcation_offset_m) for r in readings]

        self.bifurcation_stop.read(history, heads)
        return self._newest

    def _refuse(self, reason: str) -> PolicyOutput:
        """No chunk (the loop holds: never a command from a fault), ``reason`` in the diagnostics."""
        self.last_diagnostics = {**self.last_diagnostics, "refused": reason}
        return PolicyOutput(None)

    def _stop(self, reason: str) -> PolicyOutput:
        """The scan is over; ``reason`` (bifurcation, neck length, no skin) goes with the diagnostics."""
        self.last_diagnostics = {**self.last_diagnostics, "stop": reason}
        return PolicyOutput(None, done=True)

    @staticmethod
    def _in_probe(R: np.ndarray, world: np.ndarray) -> np.ndarray:
        """A world displacement as probe-frame x, y (z is the force controller's)."""
        local = R.T @ world
        return np.array([local[0], local[1], 0.0])


# ---------------------------------------------------------------------- calibration
def read_parameters(path: Path = PARAMETERS_PATH) -> dict:
    """The parameters document (``format``, ``parameters``, ``calibration``, ``tuning``)."""
    document = json.loads(Path(path).read_text())
    if document.get("format") != FORMAT:
        raise ValueError(f"{path} is not a visual-servoing parameters document ({FORMAT})")
    return document


def episode_model(episode) -> dict[str, float]:
    """The model parameters one demonstration shows, in the probe frame of its first pose:
    where it made contact, in which direction it ascended, and how far the neck's top (the
    subject's neck length) was from the image plane at contact, along the CCA."""
    pose = episode["obs/pose"]
    home_p, home_R = _frame(pose[0])
    touching = np.nonzero(episode["gt/contact_fraction"] >= CONTACT_CLEAR)[0]
    if not len(touching):
        raise ValueError(f"{episode.path} never reaches {CONTACT_CLEAR:.0%} contact")
    t = episode["obs/t"]
    stop = int(np.searchsorted(t, episode.attrs["summary"]["stop_t_s"] + 1e-9) - 1)
    contact = home_R.T @ (pose[touching[0], :3] - home_p)
    ascent = home_R.T @ (pose[stop, :3] - pose[touching[0], :3])
    plane_s_m = float(episode["gt/plane_s_m"][touching[0]])
    if not np.isfinite(plane_s_m):
        raise ValueError(f"{episode.path}: the image plane's position along the CCA at contact is not finite")
    return {
        "artery_angle_rad": math.atan2(ascent[1], ascent[0]),
        "target_offset_x_m": float(contact[0]),
        "target_offset_y_m": float(contact[1]),
        "neck_length_m": float(episode.attrs["subject"]["neck_length_m"] - plane_s_m),
        "z_offset_m": float(contact[2]),
    }


def calibrate(episodes: Iterable, training_ids: set[str]) -> dict:
    """The model averaged over demonstrations of training subjects (per subject first, then
    over subjects, so every subject weighs the same); any other subject's episode is an
    error. Returns the ``parameters`` and the ``calibration`` record (subjects, spread)."""
    per_subject: dict[str, list[dict[str, float]]] = {}
    for episode in episodes:
        subject = episode.attrs["subject"]["id"]
        if subject not in training_ids:
            raise ValueError(
                f"{episode.path} is of subject {subject!r}, not a training subject: the "
                f"visual-servoing model is calibrated on training subjects only"
            )
        if episode.attrs.get("end_reason") != "policy_stop":
            continue
        per_subject.setdefault(subject, []).append(episode_model(episode))
    if not per_subject:
        raise ValueError("no completed demonstration of a training subject to calibrate on")
    means = {s: {k: float(np.mean([m[k] for m in models])) for k in CALIBRATED} for s, models in per_subject.items()}
    parameters = {k: float(np.mean([m[k] for m in means.values()])) for k in CALIBRATED}
    return {
        "parameters": parameters,
        "calibration": {
            "subjects": sorted(per_subject),
            "episodes": sum(len(v) for v in per_subject.values()),
            "between_subject_std": {k: float(np.std([m[k] for m in means.values()])) for k in CALIBRATED},
        },
    }


def write_parameters(calibration: dict, path: Path = PARAMETERS_PATH) -> Path:
    """A fresh parameters document from a calibration (earlier tuning is dropped: it was
    chosen for another model)."""
    document = {
        "format": FORMAT,
        "parameters": calibration["parameters"],
        "calibration": calibration["calibration"],
        "tuning": [],
    }
    path.write_text(json.dumps(document, indent=2) + "\n")
    return path
