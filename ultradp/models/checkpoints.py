"""Reading and writing the project's checkpoint files: one place that turns a missing, corrupt
or foreign file into an error that names it, and one that replaces a file only whole."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

POLICY_FORMAT = "ultradp.policy/1"  # a policy checkpoint (ultradp.policies.checkpoint)


def read_checkpoint(path: Path, expected_format: str, kind: str, error: type[Exception] = ValueError) -> dict[str, Any]:
    """The document of a ``kind`` checkpoint (tensors on the CPU, no code run from the file);
    ``error`` (with the path in its message) when it is missing, unreadable or another format."""
    if not path.is_file():
        raise (FileNotFoundError if error is ValueError else error)(f"no {kind} checkpoint at {path}")
    try:
        document = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors for a corrupt or foreign file
        raise error(f"{path} is not a readable {kind} checkpoint ({type(exc).__name__})") from None
    if not isinstance(document, dict) or document.get("format") != expected_format:
        raise error(f"{path} is not a {kind} checkpoint (format {expected_format!r})")
    return document


def write_checkpoint(path: Path, document: dict[str, Any]) -> Path:
    """Write ``document`` to ``path`` through a temporary file beside it: a reader (or a crash)
    sees the old file or the new one, never half of either."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    torch.save(document, partial)
    os.replace(partial, path)
    return path
