"""What the library's helper processes share: the policy's (``ultradp.policies.remote``) and the
episode writer's (``ultradp.data.episode``), both children of a paced scan's process."""

from __future__ import annotations

import ctypes
import os
import pickle
import signal


def inference_threads(sharing: int = 1) -> int:
    """Torch CPU threads for a process that shares the cores it may run on with ``sharing`` − 1
    other busy processes: its share of them, at least one. A team of OpenMP threads larger
    than its share spins at every barrier against the other processes (docs/policy.md,
    "Threads")."""
    return max(1, len(os.sched_getaffinity(0)) // sharing)


def die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when its parent (``parent_pid``) dies, SIGKILLed included;
    exit at once if it died already (while this process was starting)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if os.getppid() != parent_pid:
        os._exit(0)


def name_process(name: str) -> None:
    """Linux: the process's name as ``ps``, ``top`` and ``/proc/<pid>/comm`` show it (≤ 15 bytes)."""
    try:
        ctypes.CDLL("libc.so.6").prctl(15, name.encode()[:15])  # PR_SET_NAME
    except OSError:
        pass


def portable_error(error: BaseException) -> Exception:
    """``error`` if it is a built-in exception that survives pickling, else a RuntimeError that
    says what it was (unpickling a library's own classes could import it, torch say, in the caller)."""
    if type(error).__module__ == "builtins":
        try:
            return pickle.loads(pickle.dumps(error))
        except Exception:
            pass
    return RuntimeError(f"{type(error).__name__}: {error}")
