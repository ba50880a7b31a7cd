"""The open-loop study (paper Table I): recorded demonstrations fed to a policy, its chunks
compared with what the demonstrator did next.

At every ``n_exec``-th observation of a recorded episode the policy gets the recorded history
(exactly what it would have seen closed loop) and returns a chunk; its first ``n_exec``
actions are chained from the measured pose (docs/control.md: T_target,k = T_meas · A_0 ⋯ A_k) and
compared with the recorded poses that followed, and its wrench with the recorded wrench:

- ``position_error_mm`` / ``rotation_error_deg``: mean over executed steps of the distance
  between chained target and recorded pose (translation; geodesic angle of the rotation);
  ``position_error_end_mm``: the mean at each chunk's last executed step; ``…_max_mm``: the
  largest over the scan (docs/evaluation.md: mean over the chunk and at its end, mean/max over the scan);
- ``force_error_n``: mean |F_z predicted − F_z recorded|; ``torque_error_nm``: the mean norm
  of the torque difference;
- ``predicted_fz_mean_n`` / ``predicted_fz_max_n``, ``predicted_torque_mean_nm`` /
  ``predicted_torque_max_nm`` (norm): the wrench the executed actions request;
- ``force_rate_n_per_s`` (predicted) beside ``recorded_force_rate_n_per_s``: mean |ΔF_z|/Δt
  along the executed parts of the chunks, laid end to end;
- ``chunks``: how many chunks entered the figures (a refused chunk counts as ``refused``).

    ultradp open-loop --policy ultradp --episodes data/paper/episodes --count 10
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ultradp.data.episode import Episode
from ultradp.geometry import transform_from_pose9
from ultradp.policies.base import HISTORY_LENGTH, Policy
from ultradp.sim.env import Observation


def observations(episode: Episode) -> list[Observation]:
    """The recorded observations, as the policy received them."""
    t, us, rgbd = episode["obs/t"], episode["obs/us"], episode.rgbd
    pose, wrench = episode["obs/pose"], episode["obs/wrench"]
    return [Observation(float(t[i]), us[i], rgbd[i], pose[i], wrench[i]) for i in range(len(t))]


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def open_loop(policy: Policy, episode: Episode, n_exec: int) -> dict:
    """The figures of one episode (module docstring)."""
    obs = observations(episode)
    policy.reset(int(episode.attrs.get("seed") or 0))
    pos, rot, force, torque, fz_pred, fz_rec, torque_pred, end = [], [], [], [], [], [], [], []
    refused = 0
    for t in range(0, len(obs) - n_exec, n_exec):
        out = policy.act(obs[max(t + 1 - HISTORY_LENGTH, 0) : t + 1])
        if out.actions is None:
            refused += 1
            continue
        target = transform_from_pose9(obs[t].pose)
        for k in range(n_exec):
            target = target @ transform_from_pose9(out.actions[k, :9])
            recorded = transform_from_pose9(obs[t + k + 1].pose)
            pos.append(1000.0 * np.linalg.norm(target[:3, 3] - recorded[:3, 3]))
            rot.append(_rotation_deg(target[:3, :3], recorded[:3, :3]))
            force.append(abs(out.actions[k, 11] - obs[t + k].wrench[2]))
            torque.append(np.linalg.norm(out.actions[k, 12:15] - obs[t + k].wrench[3:6]))
            fz_pred.append(out.actions[k, 11])
            fz_rec.append(obs[t + k].wrench[2])
            torque_pred.append(np.linalg.norm(out.actions[k, 12:15]))
        end.append(pos[-1])
    if not pos:
        return {"chunks": 0, "refused": refused}
    dt_s = float(np.median(np.diff(episode["obs/t"])))  # the observation period (0.1 s)
    return {
        "chunks": len(pos) // n_exec,
        "refused": refused,
        "position_error_mm": float(np.mean(pos)),
        "position_error_end_mm": float(np.mean(end)),
        "position_error_max_mm": float(np.max(pos)),
        "rotation_error_deg": float(np.mean(rot)),
        "force_error_n": float(np.mean(force)),
        "torque_error_nm": float(np.mean(torque)),
        "predicted_fz_mean_n": float(np.mean(fz_pred)),
        "predicted_fz_max_n": float(np.max(fz_pred)),
        "predicted_torque_mean_nm": float(np.mean(torque_pred)),
        "predicted_torque_max_nm": float(np.max(torque_pred)),
        "force_rate_n_per_s": float(np.mean(np.abs(np.diff(fz_pred))) / dt_s),
        "recorded_force_rate_n_per_s": float(np.mean(np.abs(np.diff(fz_rec))) / dt_s),
    }


def open_loop_study(policy: Policy, episodes: Sequence[Path], n_exec: int) -> dict:
    """Every episode's figures and their means weighted by chunks (maxima: the largest)."""
    rows = [{"episode": str(path), **open_loop(policy, Episode(path), n_exec)} for path in episodes]
    scored = [r for r in rows if r["chunks"]]
    weights = np.array([r["chunks"] for r in scored], dtype=float)
    keys = [k for k in scored[0] if k not in ("episode", "chunks", "refused")] if scored else []
    mean = {
        k: float(
            np.max([r[k] for r in scored]) if "_max_" in k else np.average([r[k] for r in scored], weights=weights)
        )
        for k in keys
    }
    return {
        "episodes": len(rows),
        "chunks": int(weights.sum()),
        "refused": sum(r["refused"] for r in rows),
        **mean,
        "per_episode": rows,
    }
