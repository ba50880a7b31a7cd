"""Writing a benchmark's figures: JSON beside the printed table; an earlier version checked out
beside this one, for the benchmarks that measure both in the same run."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import ultradp


def print_table(results: dict) -> None:
    """The figures as a two-column table."""
    width = max(len(k) for k in results) + 2
    print(f"{'figure':<{width}}value")
    for key, value in results.items():
        print(f"{key:<{width}}{value}")


def write_results(path: Path, results: dict) -> None:
    """Write ``results`` as indented JSON at ``path`` (folders made) and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {path}")


def report(path: Path, results: dict) -> dict:
    """``results`` with the provenance every benchmark records (version, Python, UTC time),
    printed as a table and written as JSON at ``path``."""
    results = {
        **results,
        "ultradp": ultradp.__version__,
        "python": platform.python_version(),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print_table(results)
    write_results(path, results)
    return results


ROOT = Path(__file__).resolve().parent.parent


def current_revision() -> str:
    """This checkout's commit, abbreviated."""
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()


@contextmanager
def baseline_worktree(revision: str) -> Iterator[Path]:
    """A git worktree of ``revision`` (detached, in a temporary folder), removed afterwards."""
    with tempfile.TemporaryDirectory() as folder:
        tree = Path(folder) / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), revision], cwd=ROOT, check=True)
        try:
            yield tree
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False)


def tree_environment(tree: Path) -> dict:
    """The environment for a process that imports ``ultradp`` from ``tree``: each version's own
    process defaults, so not those this script's ``import ultradp`` has set (``LP_NUM_THREADS``;
    ``NUMBA_CACHE_DIR``, keyed by this version's sources)."""
    ours = ("LP_NUM_THREADS", "NUMBA_CACHE_DIR", "ULTRADP_NUMBA_CACHE_DIR")
    inherited = {k: v for k, v in os.environ.items() if k not in ours}
    return {**inherited, "PYTHONPATH": str(tree), "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
