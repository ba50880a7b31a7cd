"""A policy in a process of its own, for scans paced to the wall clock.

In a paced scan the policy thinks while the 1 kHz loop runs (``ultradp.scan``). In one process
the two threads share the interpreter lock: the loop gives it up at every step's sleep and
every MuJoCo call, the policy at every torch operation, and each waits for the other at every
hand-over. Measured on two cores: UltraDP's 57 ms query took 300–530 ms beside the loop, so
every chunk came 2–6 Δt late. :class:`RemotePolicy` keeps the policy in a process of its own
with one torch thread; the loop's thread only waits on a pipe. It is a :class:`Policy` like any
other: the observations it has not sent yet go with each query (the process keeps the latest
``HISTORY_LENGTH``), and the answer comes back with the policy's ``last_diagnostics``.
Everything that comes back is plain (numbers, arrays, dicts, built-in exceptions), so the
caller never imports torch by unpickling it (decision 29: torch after MuJoCo's first EGL render crashes).

Demonstrators (``bind``) need the trial's ground truth, which lives in the loop's process: they
are refused here (:class:`ValueError`) and run in the loop's process.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
from collections import deque
from collections.abc import Sequence
from typing import Any

from ultradp.policies.base import HISTORY_LENGTH, Policy, PolicyOutput, demonstrator
from ultradp.processes import die_with_parent, inference_threads, name_process, portable_error
from ultradp.sim.env import Observation


class RemotePolicy(Policy):
    """The registry's policy of ``spec`` in a process of its own, with ``threads`` torch threads
    (default: its share of the cores beside the busy process that runs the 1 kHz loop)."""

    def __init__(self, spec: str, threads: int | None = None):
        threads = threads or inference_threads(2)
        context = mp.get_context("spawn")
        self._conn, theirs = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(theirs, spec, threads, os.getpid()), name=f"policy {spec}", daemon=True
        )
        self._process.start()
        theirs.close()
        info = self._receive()
        self.name, self.mode, self._config = info["name"], info["mode"], info["config"]
        self.checkpoint_hash, self.inherited_settings = info["checkpoint_hash"], tuple(info["inherited_settings"])
        self.n_exec = info["n_exec"]
        self.last_diagnostics: dict[str, Any] = {}
        self._sent_t = -math.inf  # time of the latest observation sent (s)

    def reset(self, seed: int | None) -> None:
        self._call("reset", seed)
        self._sent_t, self.last_diagnostics = -math.inf, {}

    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        """The next chunk for ``history`` (the observations not yet sent go with the query)."""
        new = [obs for obs in history if obs.t > self._sent_t]
        self._sent_t = max(self._sent_t, history[-1].t)
        output, self.last_diagnostics = self._call("act", new)
        return output

    def recorded_config(self) -> dict[str, Any] | None:
        return self._config

    def diagnostics(self) -> dict[str, Any] | None:
        return self._call("diagnostics", None)

    def close(self) -> None:
        if self._process.is_alive():
            self._conn.send(("close", None))
            self._process.join(5)
        if self._process.is_alive():
            self._process.kill()

    def _call(self, method: str, argument: Any) -> Any:
        self._conn.send((method, argument))
        return self._receive()

    def _receive(self) -> Any:
        try:
            kind, value = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the policy process exited ({self._process.exitcode})") from None
        if kind == "error":
            raise value
        return value


def _serve(conn: Any, spec: str, threads: int, parent_pid: int) -> None:
    """The policy process: make the policy, then answer ``reset``/``act``/``diagnostics``."""
    die_with_parent(parent_pid)
    name_process("ultradp-policy")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its caller ends it
    import torch

    from ultradp.policies.registry import make_policy

    try:
        policy = make_policy(spec)
        if demonstrator(policy) is not None:
            raise ValueError(f"{spec!r} is a demonstrator: it needs the trial's ground truth, in the scan's process")
    except Exception as error:
        conn.send(("error", portable_error(error)))
        return
    torch.set_num_threads(threads)  # after the policy is made: a learned policy sets its own default
    conn.send(
        (
            "ok",
            {
                "name": policy.name,
                "mode": policy.mode,
                "checkpoint_hash": policy.checkpoint_hash,
                "inherited_settings": list(policy.inherited_settings),
                "n_exec": policy.n_exec,
                "config": policy.recorded_config(),
            },
        )
    )
    history: deque[Observation] = deque(maxlen=HISTORY_LENGTH)
    while True:
        try:
            method, argument = conn.recv()
        except EOFError:
            return
        if method == "close":
            return
        try:
            if method == "reset":
                history.clear()
                answer = policy.reset(argument)
            elif method == "act":
                history.extend(argument)
                answer = (policy.act(list(history)), dict(policy.last_diagnostics))
            else:
                answer = policy.diagnostics()
            conn.send(("ok", answer))
        except Exception as error:  # the caller raises it: a policy fault, as in its own process
            conn.send(("error", portable_error(error)))
