"""One scan, start to end: environment, policy and recorder in lockstep (brief §2 and §9).

The simulated clock waits for the policy: the loop asks it for a chunk, executes ``n_exec``
actions (0.1 s each), and asks again with the latest observations. While the environment
holds (a refused chunk, a dry stream, a faulty reading) the policy is asked every Δt; during
a retract it is not asked at all. A policy that raises is a ``policy_output`` fault: nothing
is executed, so the watchdog holds and then retracts.

Callers watch and steer a scan through :class:`ScanHooks` without changing its path: the
console paces the 1 kHz steps to the wall clock, delivers abort requests at the start of a step
and follows the scan's state; the CLI draws a progress bar.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ultradp.control.controller import ControlMode
from ultradp.data.episode import Episode, EpisodeWriter
from ultradp.eval.judge import judge_episode
from ultradp.policies.base import Policy
from ultradp.sim.env import EnvConfig, EnvState, Observation, ScanEnv
from ultradp.sim.subject import Subject


@dataclass
class ScanHooks:
    """Callbacks into one scan; each may be left out.

    ``on_start(env)`` runs once the trial is reset, before the first step; ``before_tick(t)`` at
    the start of every 1 kHz control step (sim time, s), before the step reads its abort flag
    (:meth:`ScanEnv.request_abort`); ``on_observation(env, obs)`` after every Δt = 0.1 s.
    """

    on_start: Callable[[ScanEnv], None] | None = None
    before_tick: Callable[[float], None] | None = None
    on_observation: Callable[[ScanEnv, Observation], None] | None = None


def scan_config(policy: Policy, config: EnvConfig | None = None) -> EnvConfig:
    """The environment configuration a policy scans with: a demonstrator records in its own mode."""
    config = config or EnvConfig()
    mode = getattr(policy, "mode", None)
    return config.model_copy(update={"mode": mode}) if mode else config


def run_scan(subject: Subject, policy: Policy, config: EnvConfig, seed: int | None, episode_path: str | Path,
             hooks: ScanHooks | None = None) -> dict[str, Any]:  # fmt: skip
    """Run one scan and record it at ``episode_path``; returns the summary."""
    hooks = hooks or ScanHooks()
    env = ScanEnv(subject, config)
    env.before_tick = hooks.before_tick
    obs = env.reset(seed)
    policy.reset(seed)
    if hasattr(policy, "bind"):  # a demonstrator: it receives the ground truth (docs/expert.md)
        policy.bind(env.oracle)
    if hooks.on_start:
        hooks.on_start(env)
    metadata = {
        "subject": subject.model_dump(),
        "seed": seed,
        "placement": vars(env.scene.placement),
        "policy": {"name": policy.name, "config": _config_of(policy)},
        "checkpoint": getattr(policy, "checkpoint_hash", None),
        "config": config.model_dump(),
    }
    writer = EpisodeWriter(episode_path, metadata, obs.us.shape, obs.rgbd.shape[:2], config.horizon)
    history = [obs]
    truth = env.truth
    fz_trace: list[np.ndarray] = []
    mode_trace: list[np.ndarray] = []
    true_trace: list[np.ndarray] = []
    n_events = 0
    while not env.done:
        if env.state in (EnvState.RUNNING, EnvState.HOLDING):
            _ask(env, policy, history, writer)
        steps = config.n_exec if env.state == EnvState.RUNNING else 1
        for _ in range(steps):
            obs = env.step()
            writer.add_observation(history[-1], env.executed_action, truth)
            history.append(obs)
            truth = env.truth
            traces = env.drain_traces()
            writer.add_traces(traces)
            fz_trace.append(traces["wrench_measured"][:, 2])
            mode_trace.append(traces["mode"])
            true_trace.append(traces["true_fz_n"])
            writer.add_events([e.as_dict() for e in env.events[n_events:]])
            n_events = len(env.events)
            if hooks.on_observation:
                hooks.on_observation(env, obs)
            if env.done or env.state != EnvState.RUNNING:
                break
    writer.add_observation(history[-1], np.full(15, np.nan), truth)
    fz, mode, true_fz = np.concatenate(fz_trace), np.concatenate(mode_trace), np.concatenate(true_trace)
    in_contact = mode == ControlMode.CONTACT
    summary = {
        "subject": subject.id,
        "policy": policy.name,
        "seed": seed,
        "duration_s": round(env.time, 3),
        "mean_fz_n": round(float(fz[in_contact].mean()), 3) if in_contact.any() else 0.0,
        "max_fz_n": round(float(fz.max()), 3),
        "true_max_fz_n": round(float(true_fz.max()), 3),
        "safety_events": [e.as_dict() for e in env.events],
        "end_reason": env.end_reason,
        "stop_t_s": env.stop_time,
        "episode": str(episode_path),
    }
    if hasattr(policy, "diagnostics"):
        writer.set_metadata(policy_diagnostics=policy.diagnostics())
    writer.close(env.end_reason, summary)
    env.scene.close()
    verdict = judge_episode(Episode(episode_path))
    summary["verdict"] = {"success": verdict.success, "failure": verdict.failure,
                          "clear_and_centred_fraction": round(verdict.clear_and_centred_fraction, 3),
                          "stop_offset_m": round(verdict.stop_offset_m, 4)}  # fmt: skip
    writer.set_metadata(verdict=verdict.as_dict(), summary=summary)
    writer.flush()
    return summary


def _ask(env: ScanEnv, policy: Policy, history: list, writer: EpisodeWriter) -> None:
    try:
        out = policy.act(history)
    except Exception as error:  # a policy fault is a safety event, never a crash of the loop
        env.monitor.report(env.time, "policy_output", "refuse", reason=f"{type(error).__name__}: {error}")
        return
    if out.done:
        env.finish("policy_stop")
        return
    # No chunk (a policy that refuses its own output) is submitted as a non-finite one: refused, held.
    actions = out.actions if out.actions is not None else np.full((env.config.horizon, 15), np.nan)
    accepted = env.submit(actions)
    writer.add_chunk(env.time, len(history) - 1, actions, accepted)


def _config_of(policy: Policy) -> Any:
    config = getattr(policy, "config", None)
    return config.model_dump() if hasattr(config, "model_dump") else None
