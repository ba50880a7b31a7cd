"""Evaluation: the judge of a scan (and, later, metrics and the harness)."""
