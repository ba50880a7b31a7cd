"""Descriptive statistics shared by the console's summaries (questionnaires, blinded ratings)."""

from __future__ import annotations

from collections.abc import Sequence


def describe(values: Sequence[float]) -> dict[str, float | int | None]:
    """Mean, spread (sample standard deviation; 0 for one value) and n; None where undefined."""
    n = len(values)
    mean = sum(values) / n if n else None
    sd = (sum((v - mean) ** 2 for v in values) / (n - 1)) ** 0.5 if n > 1 else (0.0 if n else None)
    return {"mean": mean, "sd": sd, "n": n}
