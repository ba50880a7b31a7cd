"""Writing a benchmark's figures: JSON beside the printed table."""

from __future__ import annotations

import json
from pathlib import Path


def write_results(path: Path, results: dict) -> None:
    """Write ``results`` as indented JSON at ``path`` (folders made) and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {path}")
