"""Jobs for tests/test_pools.py, importable by the spawned workers (tests/ is on their path)."""

import os
from pathlib import Path


def die_once(job: tuple[str, int]) -> int:
    """Job 2's worker dies (no exception: its process is gone) the first time, where ``marker``
    is not yet there; every job gives ten times its value."""
    marker, value = job
    if value == 2 and not Path(marker).exists():
        Path(marker).touch()
        os._exit(1)
    return 10 * value


def die(job: int) -> int:
    os._exit(1)
