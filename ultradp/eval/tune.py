"""``ultradp tune``: choose one inference setting of a learned policy on the validation population.

Each candidate value runs as the policy spec ``<policy>:<setting>=<value>`` through the
evaluation harness on the same paired trials (:mod:`ultradp.eval.harness`), the other settings
at the checkpoint's current values (so settings are tuned one after another, each with the
earlier choices in place); the value with the highest success rate wins, ties broken by the
mean clear-and-centred fraction, then by the smaller value. The choice and every candidate's
figures are written into the policy's checkpoint (``inference.<setting>``, and the record
appended to ``metadata.tuning``), which its model card reports in order. Only validation subjects may be
used: the set is fixed here, so test subjects can never choose a setting.

    ultradp tune --policy ultradp --setting kappa --values 0 0.25 0.5 1.0 --count 8
    ultradp tune --policy ultradp --setting stop_motion_m --values 0.002 0.003 0.004 --count 8
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from ultradp.eval.harness import evaluate
from ultradp.policies.learned import InferenceConfig
from ultradp.policies.registry import LEARNED, checkpoint_path, parse_spec
from ultradp.sim.population import subject_set

TUNING_SET = "validation"
TUNABLE = {"kappa": float, "stop_motion_m": float, "stop_patience": int, "min_scan_s": float, "inference_steps": int,
           "n_exec": int}  # fmt: skip


def choose(figures: dict[float, dict]) -> float:
    """The best value: highest success rate, then highest mean clear-and-centred fraction, then smallest."""
    return max(figures, key=lambda v: (figures[v]["success_rate"], figures[v]["clear_and_centred"], -v))


def tune_setting(policy: str, setting: str, values: list[float], count: int, trials: int, seed: int,
                 out: Path | None = None, workers: int = 2, progress=None) -> dict:  # fmt: skip
    """Evaluate every value, store the winner in the checkpoint; returns the tuning record. The
    trials go to ``out`` (default ``runs/tune-<policy>-<setting>-<checkpoint hash>``: a
    checkpoint changed by an earlier choice resumes nothing of a run made before it)."""
    name, overrides = parse_spec(policy)
    if name not in LEARNED or overrides:
        raise ValueError(f"--policy must name a learned policy without settings, got {policy!r}")
    if setting not in TUNABLE:
        raise ValueError(f"--setting {setting!r} cannot be tuned; one of: {', '.join(TUNABLE)}")
    if not values:
        raise ValueError("--values needs at least one value")
    values = [TUNABLE[setting](v) for v in values]
    for v in values:  # every candidate is a valid setting before any trial runs
        InferenceConfig.from_dict({setting: v}, source=f"--values of {setting}")
    checkpoint = checkpoint_path(name)
    if out is None:
        digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()[:10]
        out = Path("runs") / f"tune-{name}-{setting}-{digest}"
    subjects = subject_set(TUNING_SET)[:count]
    specs = {v: f"{name}:{setting}={v}" for v in values}
    summary = evaluate(list(specs.values()), subjects, trials, seed, out, workers, progress)
    figures = {v: summary["policies"][spec] for v, spec in specs.items()}
    best = choose(figures)
    record = {
        "setting": setting, "set": TUNING_SET, "subjects": len(subjects), "trials": trials, "seed": seed,
        "chosen": best,
        "candidates": [{"value": v, "success_rate": f["success_rate"], "clear_and_centred": f["clear_and_centred"],
                        "trials": f["trials"], "outcomes": f["outcomes"]} for v, f in sorted(figures.items())],
    }  # fmt: skip
    document = torch.load(checkpoint, map_location="cpu", weights_only=True)
    document["inference"] = {**document.get("inference", {}), setting: best}
    document["metadata"]["tuning"] = [*document["metadata"].get("tuning", []), record]  # in the order chosen
    torch.save(document, checkpoint)
    from ultradp.train.policy import write_policy_card

    write_policy_card(checkpoint)
    (out / f"tuning-{setting}.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
