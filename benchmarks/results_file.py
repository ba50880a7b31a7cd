"""Writing a benchmark's figures: JSON beside the printed table."""

from __future__ import annotations

import json
import platform
import time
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
