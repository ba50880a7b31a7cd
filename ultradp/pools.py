"""Where a batch of independent jobs runs: the trials of ``ultradp eval`` and ``ultradp tune``
and the scans of ``ultradp dataset generate``.

By default in spawned processes on this machine (spawned, so that no OpenGL context or thread
is forked; each dies with the process that started it). With ``ray`` (``--ray auto`` or a
cluster's ``host:port``), as tasks on a running Ray cluster, one CPU each: the jobs, their
seeds and their results are the same, so records, resume and determinism do not depend on
where a job ran (docs/evaluation.md, "On a Ray cluster").
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import socket
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from ultradp.processes import die_with_parent

log = logging.getLogger(__name__)
POOL_RESTARTS = 2  # how often a pool whose worker died is started again for the jobs left

RAY_CONNECT_TIMEOUT_S = 5.0
# What every Ray worker needs beyond the installed package: headless rendering (docs/simulation.md).
RAY_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM")


class RayUnavailable(ValueError):
    """``--ray`` names no cluster this process can use (raised before any job runs)."""


class RayPool:
    """A process pool's ``submit``/``map`` over the Ray cluster at ``address``: every job a task
    of one CPU, its future a :class:`concurrent.futures.Future`. On leaving, the jobs still
    queued or running are cancelled and this process disconnects (unless it had joined a cluster
    before, e.g. a notebook's ``ray.init()``: then that connection is used and kept)."""

    def __init__(self, address: str) -> None:
        ray = _ray_module(address)
        self._joined_before = ray.is_initialized()
        self._ray = ray if self._joined_before else connect_ray(address)
        self._tasks: dict[Callable, object] = {}
        self._refs: list = []

    def submit(self, fn: Callable, *args) -> Future:
        if fn not in self._tasks:  # one remote function per job function: exported to the cluster once
            self._tasks[fn] = self._ray.remote(num_cpus=1)(fn)
        task = self._tasks[fn]
        ref = task.remote(*args)
        self._refs.append(ref)
        return ref.future()

    def map(self, fn: Callable, items: Iterable) -> Iterator:
        futures = [self.submit(fn, item) for item in items]
        return (future.result() for future in futures)

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, *exc) -> None:
        _, pending = self._ray.wait(self._refs, num_returns=len(self._refs), timeout=0)
        for ref in pending:
            self._ray.cancel(ref, force=True)
        if not self._joined_before:
            self._ray.shutdown()


def _ray_module(address: str):
    try:
        import ray
    except ImportError:
        raise RayUnavailable(f"--ray {address}: Ray is not installed (pip install 'ultradp[ray]')") from None
    return ray


def connect_ray(address: str):
    """Connect this process to the Ray cluster at ``address`` (``auto``: the one this machine
    runs; else ``host:port`` of its head, optionally ``ray://host:port``); returns the ``ray``
    module. Raises :class:`RayUnavailable` naming the address when Ray is not installed or
    nothing answers there."""
    ray = _ray_module(address)
    if address != "auto":
        host, _, port = address.removeprefix("ray://").rpartition(":")
        if not host or not port.isdigit():
            raise RayUnavailable(f"--ray {address!r}: expected auto or host:port of a Ray cluster's head")
        try:
            socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
        except OSError as error:
            raise RayUnavailable(f"--ray {address}: no Ray cluster answers there ({error})") from None
    env = {name: os.environ[name] for name in RAY_ENV if name in os.environ}
    try:
        ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False, logging_level="WARNING")
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise RayUnavailable(f"--ray {address}: could not join the Ray cluster ({error})") from None
    return ray


def job_pool(workers: int, ray: str | None = None) -> ProcessPoolExecutor | RayPool:
    """``workers`` spawned processes that die with this one, or (``ray``) the Ray cluster there."""
    if ray:
        return RayPool(ray)
    context = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(workers, mp_context=context, initializer=die_with_parent, initargs=(os.getpid(),))


def finished(
    fn: Callable, phases: list[list], workers: int, ray: str | None = None, restarts: int = POOL_RESTARTS
) -> Iterator[tuple[object, Future]]:
    """Each job with its done future as it finishes, one phase after another (every job of a
    phase ends before the next phase's begin), in one :func:`job_pool`. A local worker that dies
    (a crash in native code: its process is gone, no exception of the job's) breaks the pool and
    every job then in flight: the pool is started again for the phase's jobs not yet done, at
    most ``restarts`` times in all, each logged. The jobs are seeded, so a job run again gives
    what it would have given. Beyond that, ``BrokenProcessPool``."""
    deaths = 0
    pool = job_pool(workers, ray).__enter__()
    try:
        for jobs in phases:
            left = list(range(len(jobs)))
            while left:
                futures = {pool.submit(fn, jobs[i]): i for i in left}
                left = []
                for future in as_completed(futures):
                    if isinstance(future.exception(), BrokenProcessPool):
                        left.append(futures[future])
                    else:
                        yield jobs[futures[future]], future
                if left:
                    deaths += 1
                    if deaths > restarts:
                        raise BrokenProcessPool(f"workers died {deaths} times; {len(left)} job(s) left undone")
                    log.warning("a worker died (restart %d of %d): %d job(s) run again", deaths, restarts, len(left))
                    pool.__exit__(None, None, None)
                    pool = job_pool(workers, ray).__enter__()
                    left.sort()
    finally:
        pool.__exit__(None, None, None)
