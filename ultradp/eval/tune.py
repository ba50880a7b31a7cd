"""``ultradp tune``: choose one setting of a learned policy or of the visual-servoing baseline
on the validation population.

Each candidate value runs as the policy spec ``<policy>:<setting>=<value>`` through the
evaluation harness on the same paired trials (:mod:`ultradp.eval.harness`), the other settings
at their current shipped values (so settings are tuned one after another, each with the
earlier choices in place); the value with the highest success rate wins, ties broken by the
mean clear-and-centred fraction, then by the smaller value. The choice and every candidate's
figures are written where the policy keeps its settings — a learned policy's checkpoint
(``inference.<setting>``, the record appended to ``metadata.tuning``, reported in order by its
model card), the baseline's ``vs.json`` (``parameters.<setting>``, the record appended to
``tuning``) — so every method's tuning budget is on record. Only validation subjects may be
used: the sets are fixed here (``validation``, the paper recipe's; ``validation-wide``, the wide
recipe's, docs/policy.md), so test subjects can never choose a setting.

    ultradp tune --policy ultradp --setting kappa --values 0 0.25 0.5 1.0 --count 8
    ultradp tune --policy ultradp --setting stop_frames --values 2 4 8 --count 20
    ultradp tune --policy vs --setting servo_gain --values 0.25 0.5 1.0 1.5 --count 8
    ultradp tune --policy ultradp-wide --subjects validation-wide --setting kappa --values 0.5 1.0 --count 60
"""

from __future__ import annotations

import json
from pathlib import Path

from ultradp.documents import file_sha256
from ultradp.eval.harness import evaluate
from ultradp.policies import visual_servo
from ultradp.policies.checkpoint import amend_policy_checkpoint, weights_sha256
from ultradp.policies.registry import LEARNED, checkpoint_path, parse_spec
from ultradp.policies.settings import InferenceConfig, VSConfig
from ultradp.sim.population import subject_set

TUNING_SETS = ("validation", "validation-wide")
STOP_SETTINGS = {"stop_probability": float, "stop_offset_m": float, "stop_frames": int, "min_scan_s": float}
TUNABLE = {  # per kind of policy: setting → type; both stop on the bifurcation (BifurcationStopConfig)
    "learned": {
        "kappa": float,
        **STOP_SETTINGS,
        "stop_motion_m": float,
        "stop_patience": int,
        "inference_steps": int,
        "n_exec": int,
    },
    "vs": {"servo_gain": float, **STOP_SETTINGS, "speed_m_s": float, "force_n": float, "settle_s": float},
}


def choose(figures: dict[float, dict]) -> float:
    """The best value: highest success rate, then highest mean clear-and-centred fraction, then smallest."""
    return max(figures, key=lambda v: (figures[v]["success_rate"], figures[v]["clear_and_centred"], -v))


def tune_setting(
    policy: str,
    setting: str,
    values: list[float],
    count: int,
    trials: int,
    seed: int,
    out: Path | None = None,
    workers: int = 2,
    progress=None,
    ray: str | None = None,
    subjects: str = "validation",
) -> dict:
    """Evaluate every value on the first ``count`` subjects of the validation set ``subjects``
    (one of TUNING_SETS), store the winner with the policy; returns the tuning record. The
    trials go to ``out`` (default ``runs/tune-<policy>-<setting>-<set>-<settings file hash>``: a
    file changed by an earlier choice resumes nothing of a run made before it)."""
    if subjects not in TUNING_SETS:
        raise ValueError(
            f"--subjects {subjects!r}: a setting is chosen on a validation population only, one of: "
            + ", ".join(TUNING_SETS)
        )
    name, overrides = parse_spec(policy)
    if (name not in LEARNED and name != "vs") or overrides:
        raise ValueError(f"--policy must name a learned policy or vs, without settings, got {policy!r}")
    kind, settings = ("vs", VSConfig) if name == "vs" else ("learned", InferenceConfig)
    if setting not in TUNABLE[kind]:
        raise ValueError(f"--setting {setting!r} cannot be tuned for {name}; one of: {', '.join(TUNABLE[kind])}")
    if not values:
        raise ValueError("--values needs at least one value")
    values = [TUNABLE[kind][setting](v) for v in values]
    for v in values:  # every candidate is a valid setting before any trial runs
        settings.from_dict({setting: v}, source=f"--values of {setting}")
    stored = visual_servo.PARAMETERS_PATH if kind == "vs" else checkpoint_path(name)
    if out is None:
        digest = file_sha256(stored)[:10]
        out = Path("runs") / f"tune-{name}-{setting}-{subjects}-{digest}"
    chosen_on = subject_set(subjects)[:count]
    specs = {v: f"{name}:{setting}={v}" for v in values}
    summary = evaluate(list(specs.values()), chosen_on, trials, seed, out, workers, progress, ray=ray)
    figures = {v: summary["policies"][spec] for v, spec in specs.items()}
    best = choose(figures)
    record = {
        "setting": setting,
        "set": subjects,
        "subjects": len(chosen_on),
        "trials": trials,
        "seed": seed,
        "chosen": best,
        "candidates": [
            {
                "value": v,
                "success_rate": f["success_rate"],
                "clear_and_centred": f["clear_and_centred"],
                "trials": f["n_trials"],
                "outcomes": f["outcomes"],
            }
            for v, f in sorted(figures.items())
        ],
    }
    if kind == "vs":
        document = visual_servo.read_parameters(stored)
        document["parameters"][setting] = best
        document["tuning"].append(record)  # in the order chosen
        stored.write_text(json.dumps(document, indent=2) + "\n")
    else:

        def store(document: dict) -> None:
            record["weights_sha256"] = weights_sha256(document)  # the weights it was chosen for
            document["inference"] = {**document.get("inference", {}), setting: best}
            document["metadata"]["tuning"] = [*document["metadata"].get("tuning", []), record]  # in the order chosen

        amend_policy_checkpoint(stored, store)
    (out / f"tuning-{setting}.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
