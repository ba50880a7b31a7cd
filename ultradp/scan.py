"""One scan, start to end: environment, policy and recorder (docs/control.md and §9).

In lockstep (evaluation, data generation, ``ultradp scan``) the simulated clock waits for the
policy: the loop asks it for a chunk once the last one's ``n_exec`` actions (0.1 s each) are
executed, with the latest observations. A paced run (the console, whose clock is the wall
clock) lets the policy think in its own thread while the robot moves, as a real robot must: it
is asked ``WallClockPacer.ask_ahead_steps`` Δt before the running chunk is spent, and its chunk
takes over when it is: the actions whose time has passed are skipped and the rest chained from
the pose measured then (decision 50); a chunk later than that leaves the stream dry, and the
watchdog holds (docs/control.md). The robot waits at its home pose for the first chunk before the clock starts.
Its recording is written by a process of its own (``writer_process``), away from the loop's
interpreter lock (decision 51).

While the environment holds (a refused chunk, a dry stream, a faulty reading) the policy is
asked every Δt; during a retract it is not asked at all. A policy that raises is a
``policy_output`` fault: nothing is executed, so the watchdog holds and then retracts.

Callers watch and steer a scan through :class:`ScanHooks` without changing its path: the
console paces the 1 kHz steps to the wall clock, delivers abort requests at the start of a step
and follows the scan's state; the CLI draws a progress bar.
"""

from __future__ import annotations

import time
from array import array
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ultradp.control.actions import OBSERVATION_DT_S
from ultradp.control.controller import ControlMode
from ultradp.data.episode import Episode, EpisodeWriter, WriterProcess
from ultradp.policies.base import HISTORY_LENGTH, Policy, PolicyOutput, constant_chunk, demonstrator
from ultradp.sim.env import EnvConfig, EnvState, Observation, ScanEnv
from ultradp.sim.scene import TIMESTEP_S
from ultradp.sim.subject import Subject
from ultradp.task import judge_episode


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


class WallClockPacer:
    """Paces a scan's 1 kHz steps to the wall clock and measures how late each starts.

    A step whose time has not come waits; one that starts late (its lag: sim time behind the
    wall clock) runs at once, so a loop that fell behind catches up. Past the safety envelope's
    ``max_lag_s`` the scan holds and the pacer re-anchors (:meth:`resync`): the periods it fell
    behind are skipped, never run late at the speed of a catch-up.

    ``ask_ahead_steps``: how many Δt before a chunk is needed the policy is asked. Brief §2 asks
    for a chunk within one Δt; on two cores, beside the simulator and the console's server,
    UltraDP's takes 80–300 ms (its 57 ms alone), so the console asks three Δt ahead (decision 30).
    """

    def __init__(self, ask_ahead_steps: int = 3):
        self.ask_ahead_steps = ask_ahead_steps  # the policy is asked this many Δt before it is needed
        self.start()

    def start(self) -> None:
        """A scan begins: its sim time 0 is now."""
        self._origin = time.perf_counter()
        self.lag_s = 0.0
        self.skipped_steps = 0  # control periods skipped by re-anchoring
        self.waited_s = 0.0  # wall time spent waiting for steps' times
        self.lags_s = array("d")  # every step's lag (s)

    def wait_until(self, sim_t: float) -> None:
        """Return when the wall clock has reached ``sim_t`` (s) of the scan."""
        ahead = self._origin + sim_t - time.perf_counter()
        if ahead > 0.0005:
            time.sleep(ahead)
            self.waited_s += ahead
        self.lag_s = max(time.perf_counter() - self._origin - sim_t, 0.0)
        self.lags_s.append(self.lag_s)

    def resync(self) -> None:
        """Re-anchor sim time to now: the lag is skipped (counted in ``skipped_steps``)."""
        self.skipped_steps += int(round(self.lag_s / TIMESTEP_S))
        self._origin += self.lag_s
        self.lag_s = 0.0

    @property
    def headroom(self) -> float:
        """How much faster than real time the loop could have run: wall time / busy time."""
        wall = time.perf_counter() - self._origin
        return wall / max(wall - self.waited_s, 1e-9)

    def lag_percentile_ms(self, q: float) -> float:
        """The ``q``-th percentile of the steps' lag so far (ms)."""
        return float(np.percentile(np.frombuffer(self.lags_s), q) * 1e3) if len(self.lags_s) else 0.0


def warm_up(subject: Subject, policy: Policy | None = None) -> None:
    """Take one control step of a throwaway trial following a chunk, so that the compiled
    numerics are loaded (≈0.1 s, once per process; seconds if they must be compiled) before a
    paced scan's clock starts rather than in its first step; with a ``policy`` (not a
    demonstrator, which needs a trial's ground truth), ask it once for a chunk of that trial's
    first observation too, so that its network is loaded and has run before its first scan."""
    warm_policy = policy is not None and demonstrator(policy) is None
    env = ScanEnv(subject, EnvConfig(render_camera=warm_policy, render_ultrasound=warm_policy))
    obs = env.reset(0)
    if warm_policy:
        policy.reset(0)
        policy.act([obs])
    env.submit(constant_chunk(env.config.horizon, np.zeros(3), 0.0))
    env.tick()
    env.scene.close()


def scan_config(policy: Policy, config: EnvConfig | None = None) -> EnvConfig:
    """The environment configuration a policy scans with: a demonstrator records in its own mode."""
    config = config or EnvConfig()
    return config.model_copy(update={"mode": policy.mode}) if policy.mode else config


def run_scan(
    subject: Subject,
    policy: Policy,
    config: EnvConfig,
    seed: int | None,
    episode_path: str | Path,
    hooks: ScanHooks | None = None,
    pacer: WallClockPacer | None = None,
    writer_process: WriterProcess | None = None,
) -> dict[str, Any]:
    """Run one scan and record it at ``episode_path`` (its files written by ``writer_process``,
    if given, as a paced loop's should be); returns the summary. With a ``pacer`` the
    scan runs paced to the wall clock, and the policy thinks while the robot moves (module
    docstring); without, in lockstep. A recording that failed (``_Recorder``) leaves
    ``summary["recording_error"]`` and, unless it failed after the verdict, no verdict."""
    hooks = hooks or ScanHooks()
    env = ScanEnv(subject, config)
    env.before_tick = _paced(env, pacer, hooks.before_tick) if pacer is not None else hooks.before_tick
    obs = env.reset(seed)
    policy.reset(seed)
    if (demonstrating := demonstrator(policy)) is not None:  # it receives the ground truth (docs/expert.md)
        demonstrating.bind(env.oracle)
    if hooks.on_start:
        hooks.on_start(env)
    metadata = {
        "subject": subject.model_dump(),
        "seed": seed,
        "placement": vars(env.scene.placement),
        "policy": {"name": policy.name, "config": policy.recorded_config()},
        "checkpoint": policy.checkpoint_hash,
        "config": config.model_dump(),
        "paced": pacer is not None,
    }
    writer = _Recorder(
        EpisodeWriter(episode_path, metadata, obs.us.shape, obs.rgbd.shape[:2], config.horizon, writer_process), env
    )
    writer.add_meshes(env.scene.body_meshes())
    history = deque([obs], maxlen=HISTORY_LENGTH)  # what the policy is shown: the latest observations
    observed = 1  # observations so far: the latest is the recording's (observed − 1)-th
    truth = env.truth
    fz_trace: list[np.ndarray] = []
    mode_trace: list[np.ndarray] = []
    true_trace: list[np.ndarray] = []
    n_events = 0
    thinker = _Thinker(policy, ahead=pacer.ask_ahead_steps if pacer is not None else None)
    if pacer is not None:  # the robot waits at its home pose for the first chunk, then the clock starts
        thinker.ask(env, history, 0)
        thinker.apply(env, writer)
        pacer.start()
    while not env.done:
        if thinker.idle and env.state in (EnvState.RUNNING, EnvState.HOLDING) and env.actions_left <= thinker.lead:
            thinker.ask(env, history, observed - 1)
        if thinker.answered and env.actions_left == 0:  # a chunk takes over when the last one is spent
            thinker.apply(env, writer)
        obs = env.step()
        writer.add_observation(history[-1], env.executed_action, truth)
        history.append(obs)
        observed += 1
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
    thinker.close()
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
        "true_peak_fz_n": round(env.peak_true_fz_n, 3),  # every 1 kHz step, not only the 100 Hz trace
        "workspace_excursion_m": round(env.workspace_excursion_m, 4),  # 0: the probe never left the box
        "safety_events": [e.as_dict() for e in env.events],
        "end_reason": env.end_reason,
        "stop_t_s": env.stop_time,
        "episode": str(episode_path),
    }
    diagnostics = policy.diagnostics() or {}
    if env.end_reason != "policy_stop":  # a paced answer "stop" that came after the scan ended otherwise
        diagnostics.pop("stop", None)
    if diagnostics:
        writer.set_metadata(policy_diagnostics=diagnostics)
    writer.close(env.end_reason, summary)
    env.scene.close()
    if writer.error is not None:  # the episode holds what its last flush wrote: not judged
        summary["recording_error"] = writer.error
        if summary["end_reason"] in ("completed", "policy_stop", "did_not_stop"):  # it failed at the very end
            summary["end_reason"] = "safety:recording"
        return summary
    verdict = judge_episode(Episode(episode_path))
    summary["verdict"] = {
        "success": verdict.success,
        "failure": verdict.failure,
        "clear_and_centred_fraction": round(verdict.clear_and_centred_fraction, 3),
        "stop_offset_m": round(verdict.stop_offset_m, 4),
    }
    writer.set_metadata(verdict=verdict.as_dict(), summary=summary)
    writer.flush()
    if writer.error is not None:
        summary["recording_error"] = writer.error
    return summary


class _Recorder:
    """The episode writer as the loop uses it: a write that fails (the disk full, the store
    gone) is a safety fault, never a crash of the loop with the probe on the skin. The robot
    retracts (``recording``), the scan goes on unrecorded to its rest, and the episode keeps
    what its last successful flush wrote."""

    def __init__(self, writer: EpisodeWriter, env: ScanEnv):
        self._writer, self._env = writer, env
        self.error: str | None = None  # why the recording stopped

    def __getattr__(self, name: str) -> Callable[..., Any]:
        method = getattr(self._writer, name)

        def guarded(*args: Any, **kwargs: Any) -> Any:
            if self.error is not None:
                return None
            try:
                return method(*args, **kwargs)
            except OSError as error:
                self.error = f"{error}" + (f" ({error.__cause__})" if error.__cause__ else "")
                self._env.retract("recording", reason=self.error)
                return None

        return guarded


def _paced(env: ScanEnv, pacer: WallClockPacer, before_tick: Callable[[float], None] | None) -> Callable:
    """The step hook of a paced scan: wait for the step's time; a lag past ``max_lag_s`` holds
    the scan (a retract goes on) and is skipped; then the caller's hook."""
    bound = env.config.safety.max_lag_s

    def tick(t: float) -> None:
        pacer.wait_until(t)
        if pacer.lag_s > bound:
            env.hold("lag", lag_s=round(pacer.lag_s, 4), max_lag_s=bound)
            pacer.resync()
        if before_tick is not None:
            before_tick(t)

    return tick


class _Thinker:
    """Asks the policy for chunks and hands them to the environment: at once, in lockstep; in a
    thread of its own while the robot moves, ``ahead`` observation steps before the running
    chunk is spent, when paced."""

    def __init__(self, policy: Policy, ahead: int | None):
        self.policy = policy
        self.lead = ahead or 0  # ask when this many actions of the chunk are left
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="policy") if ahead else None
        self._answer: Future | None = None  # in lockstep, one answered at once
        self._request: tuple[int, float] | None = None  # obs index, sim time

    @property
    def idle(self) -> bool:
        return self._request is None

    @property
    def answered(self) -> bool:
        return self._answer is not None and self._answer.done()

    def ask(self, env: ScanEnv, history: deque, obs_index: int) -> None:
        """Ask for a chunk from ``history``, whose latest observation is the ``obs_index``-th."""
        self._request, shown = (obs_index, env.time), list(history)
        if self._pool is None:
            self._answer = Future()
            self._answer.set_result(_think(self.policy, shown))
        else:
            self._answer = self._pool.submit(_think, self.policy, shown)

    def apply(self, env: ScanEnv, writer: _Recorder) -> None:
        """Submit the answer, the actions whose time has passed since the request skipped."""
        obs_index, asked_t = self._request
        outcome = self._answer.result()
        self._request, self._answer = None, None
        if isinstance(outcome, Exception):  # a policy fault is a safety event, never a crash of the loop
            env.monitor.report(env.time, "policy_output", "refuse", reason=f"{type(outcome).__name__}: {outcome}")
            return
        if outcome.done:
            env.finish("policy_stop")
            return
        # No chunk (a policy that refuses its own output) is submitted as a non-finite one: refused, held.
        actions = outcome.actions if outcome.actions is not None else np.full((env.config.horizon, 15), np.nan)
        accepted = env.submit(actions, int(round((env.time - asked_t) / OBSERVATION_DT_S)))
        writer.add_chunk(env.time, obs_index, actions, accepted)

    def close(self) -> None:
        """Wait for a question still out (the policy is not shared with the next scan mid-thought)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)


def _think(policy: Policy, history: list) -> PolicyOutput | Exception:
    try:
        return policy.act(history)
    except Exception as error:
        return error
