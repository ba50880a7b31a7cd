"""Sensitivity maps: an evaluation's figures band by band of each subject field.

Each field of :data:`FIELDS` has its accepted range (the subject document's, docs/subject.md)
cut into :data:`BANDS_PER_FIELD` equal bands (artery depth: 5 mm; BMI: 6 kg/m²). A trial falls
in the band of its subject's value; per band and policy: the summary of
:func:`ultradp.eval.harness.summarise` (success with its 95 % Wilson interval, failure types,
the landmark network's detection rate ``landmark_found``) over the band's trials. Every trial
lies in exactly one band of each field, so the bands' trials and successes add up to the
overall figures. The goal checked (docs/evaluation.md, "Sensitivity"), for one judged policy
(``--judged``; default the product's, ``ultradp-wide``): no band where its success falls more
than :data:`DROP_POINTS` below its overall rate, and none where it trails the demonstrator by
more than :data:`BEHIND_EXPERT_POINTS`; a band with fewer than :data:`MIN_BAND_TRIALS` trials
is reported, not judged.

    ultradp eval --policy ultradp-wide --policy bc --policy vs --policy expert --subjects stratified --trials 1 \
        --out runs/eval-stratified
    ultradp sensitivity runs/eval-stratified --subjects stratified     # sensitivity.{json,md,png} there

Beside the subject's fields, one band of the trial's start: how far across the probe the
artery's centre lay from the image centre when the probe waited above the neck
(:data:`START_FIELD`, from the subject, the trial's seed and start, as the simulator places it;
bands of a quarter of the image's half-width, and a last one past its edge, where the artery is
out of the image). It says whether a failure began with the artery out of sight; it is a
property of the placement, not of the subject, and not judged.

Several runs map together when each policy's trials come from one of them:
``ultradp sensitivity runs/a runs/b:vs+bc --out maps`` takes every policy of ``runs/a`` and
VS's and BC's trials of ``runs/b`` (a folder that exists is taken whole; otherwise the first
colon ends the folder, and ``+`` separates the specs, which may hold colons and commas).
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ultradp.eval.harness import REFERENCE, record_start, subject_hash, summarise  # noqa: E402
from ultradp.policies.registry import PRODUCT_POLICY  # noqa: E402
from ultradp.robot_description import TOOL  # noqa: E402
from ultradp.sim.subject import Subject, band_edges, band_of  # noqa: E402

FIELDS = (
    "cca_depth_m",
    "bmi",
    "bifurcation_height_m",
    "artery_angle_rad",
    "lateral_offset_m",
    "neck_length_m",
    "neck_circumference_m",
    "tissue_stiffness_n_per_m",
    "breathing_amplitude_m",
)
BANDS_PER_FIELD = 4
START_FIELD = "start_artery_offset_m"  # |the artery's centre across the probe at the start| (m)
START_EDGES = tuple(TOOL.face_length_m / 2 * k for k in (0.0, 0.25, 0.5, 0.75, 1.0, 1.5))  # the last: out of the image
DROP_POINTS = 15.0  # the judged policy's success in a band at most this far below its overall rate
BEHIND_EXPERT_POINTS = 10.0  # and at most this far behind the demonstrator's in the band
MIN_BAND_TRIALS = 10
_UNJUDGED = {"drop_points": None, "lead_over_expert_points": None, "held": None}  # a band's verdict, none given


_START_OFFSETS: dict[tuple[str, int, str], float] = {}  # (subject_sha256, seed, start) → offset (m)


def start_offsets(trials: list[dict], subjects: dict[str, Subject]) -> dict[tuple[str, int, str], float]:
    """Each trial's :data:`START_FIELD` by (subject id, seed, start): the simulator's truth when
    the scene of its seed is reset (the probe at its home pose; docs/control.md, "The start")."""
    from ultradp.sim.env import EnvConfig, ScanEnv, StartPlacement

    offsets, envs = {}, {}
    for subject, seed, start in sorted({(t["subject"], t["seed"], record_start(t)) for t in trials}):
        key = (subject_hash(subjects[subject]), seed, start)
        if key not in _START_OFFSETS:
            if (subject, start) not in envs:
                config = EnvConfig(start=StartPlacement(mode=start), render_camera=False)
                envs[subject, start] = ScanEnv(subjects[subject], config)
            envs[subject, start].reset(seed)
            _START_OFFSETS[key] = abs(envs[subject, start].truth.cca_lateral_m)
        offsets[subject, seed, start] = _START_OFFSETS[key]
    for env in envs.values():
        env.scene.close()
    return offsets


def sensitivity(
    trials: list[dict],
    subjects: dict[str, Subject],
    judged: str = PRODUCT_POLICY,
    with_start: bool = False,
) -> dict:
    """Per field and band, each policy's summary over the trials of the band's subjects; the
    overall summary; the goal's verdict per band, for the policy ``judged`` (default the
    product's). ``subjects``: by id, every trial's subject, the document it was scanned on
    (``subject_sha256``: a KeyError names trials of another). ``with_start``: the band of the
    trials' start too (:func:`start_offsets`, which resets the simulator once a trial)."""
    missing = sorted({t["subject"] for t in trials} - set(subjects))
    if missing:
        raise KeyError(f"no subject document for {', '.join(missing[:5])} (pass the set the run evaluated)")
    hashes = {i: subject_hash(subjects[i]) for i in {t["subject"] for t in trials}}
    other = sorted({t["subject"] for t in trials if t.get("subject_sha256") != hashes[t["subject"]]})
    if other:
        raise KeyError(
            f"trials of {', '.join(other[:5])}{' …' if len(other) > 5 else ''} were scanned on another document "
            "of the subject (or name none): `ultradp eval` into the same folder runs them again"
        )
    overall = summarise(trials)["policies"]
    values = {field: [getattr(subjects[t["subject"]], field) for t in trials] for field in FIELDS}
    edges = {field: band_edges(field, BANDS_PER_FIELD) for field in FIELDS}
    if with_start:
        offsets = start_offsets(trials, subjects)
        values[START_FIELD] = [offsets[t["subject"], t["seed"], record_start(t)] for t in trials]
        edges[START_FIELD] = np.array(START_EDGES)
    fields = {}
    for field, field_values in values.items():
        bands = [[] for _ in range(len(edges[field]) - 1)]
        for t, value in zip(trials, field_values, strict=True):
            bands[band_of(value, edges[field])].append(t)
        fields[field] = {
            "edges": edges[field].tolist(),
            "bands": [
                {
                    "low": float(edges[field][i]),
                    "high": float(edges[field][i + 1]),
                    "policies": summarise(rows)["policies"] if rows else {},
                }
                for i, rows in enumerate(bands)
            ],
        }
        for band in fields[field]["bands"]:
            band["goal"] = _judge(band["policies"], overall, judged) if field in FIELDS else _UNJUDGED
    return {"policies": sorted(overall), "judged": judged, "overall": overall, "fields": fields, "goal": _goal(fields)}


def _judge(policies: dict, overall: dict, name: str) -> dict:
    """One band's verdict: policy ``name``'s drop from its overall rate and its lead over the
    demonstrator (points), and whether the band holds the goal (None: too few trials, or a
    policy missing)."""
    judged = policies.get(name)
    if judged is None or overall.get(name, {}).get("success_rate") is None or judged["n_judged"] < MIN_BAND_TRIALS:
        return _UNJUDGED
    drop = 100 * (overall[name]["success_rate"] - judged["success_rate"])
    expert = policies.get(REFERENCE, {}).get("success_rate")
    lead = 100 * (judged["success_rate"] - expert) if expert is not None else None
    held = drop <= DROP_POINTS and (lead is None or lead >= -BEHIND_EXPERT_POINTS)
    return {"drop_points": drop, "lead_over_expert_points": lead, "held": held}


def _shortfall(goal: dict) -> str:
    """Which of a missed band's two limits it crossed, in points."""
    parts = []
    if goal["drop_points"] > DROP_POINTS:
        parts.append(f"{goal['drop_points']:.1f} below overall")
    if goal["lead_over_expert_points"] is not None and goal["lead_over_expert_points"] < -BEHIND_EXPERT_POINTS:
        parts.append(f"{-goal['lead_over_expert_points']:.1f} behind the demonstrator")
    return "; ".join(parts)


def _goal(fields: dict) -> dict:
    verdicts = [(f, b) for f, data in fields.items() for b in data["bands"] if b["goal"]["held"] is not None]
    failing = [f"{f} {b['low']:.4g}–{b['high']:.4g}" for f, b in verdicts if not b["goal"]["held"]]
    return {"bands_judged": len(verdicts), "bands_failing": failing, "held": bool(verdicts) and not failing}


def _rate(summary: dict | None) -> str:
    """Successes of the judged trials (95 % interval), and the aborted ones if any."""
    if not summary or not summary["n_judged"]:
        return "–"
    lo, hi = summary["ci95"]
    wins = round(summary["success_rate"] * summary["n_judged"])
    aborted = summary["n_trials"] - summary["n_judged"]
    return f"{wins}/{summary['n_judged']} ({100 * lo:.0f}–{100 * hi:.0f})" + (f", {aborted} aborted" if aborted else "")


def markdown(result: dict) -> list[str]:
    """The maps as markdown tables: one per field, a row per band, a column per policy (successes
    of trials, 95 % interval), the judged policy's landmark detection rate and the goal's verdict."""
    judged_name = result["judged"]
    names = sorted(result["policies"], key=lambda n: (n != judged_name, n == REFERENCE, n))
    lines = [
        "| overall | " + " | ".join(f"{n}: {_rate(result['overall'][n])}" for n in names) + " |",
        "|---|" + "---|" * len(names),
        "",
    ]
    for field, data in result["fields"].items():
        lines += [
            f"**{field}**"
            + (
                " (the start, not judged; the last band: the artery's centre out of the image)"
                if field == START_FIELD
                else ""
            ),
            "",
            "| band | " + " | ".join(names) + f" | {judged_name} landmark found | goal ({judged_name}) |",
            "|---|" + "---|" * (len(names) + 2),
        ]
        for band in data["bands"]:
            judged = band["policies"].get(judged_name)
            found = judged.get("landmark_found") if judged else None
            held = band["goal"]["held"]
            verdict = "–" if held is None else ("held" if held else f"**missed** ({_shortfall(band['goal'])})")
            cells = [_rate(band["policies"].get(n)) for n in names]
            lines.append(
                f"| {band['low']:.4g}–{band['high']:.4g} | "
                + " | ".join(cells)
                + f" | {'–' if found is None else f'{found:.2f}'} | {verdict} |"
            )
        lines.append("")
    if len(set(result.get("sources", {}).values())) > 1:
        lines += ["Trials from: " + "; ".join(f"{n} `{result['sources'][n]}`" for n in names) + ".", ""]
    goal = result["goal"]
    lines.append(
        f"Goal over {goal['bands_judged']} bands: "
        + ("held." if goal["held"] else f"missed in {', '.join(goal['bands_failing']) or 'no judged band'}.")
    )
    return lines


def figure(result: dict, path: Path) -> None:
    """Success against each field (band centres; 95 % intervals), one panel per field."""
    columns = 3
    rows = -(-len(result["fields"]) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows), squeeze=False)
    for ax, (field, data) in zip(axes.flat, result["fields"].items(), strict=False):
        centres = [(b["low"] + b["high"]) / 2 for b in data["bands"]]
        for offset, name in enumerate(result["policies"]):
            points = [
                (c, b["policies"][name])
                for c, b in zip(centres, data["bands"], strict=True)
                if b["policies"].get(name, {}).get("success_rate") is not None
            ]
            if not points:
                continue
            spread = (offset - (len(result["policies"]) - 1) / 2) * 0.02 * (data["edges"][-1] - data["edges"][0])
            x = np.array([c for c, _ in points]) + spread
            y = np.array([s["success_rate"] for _, s in points])
            ci = np.array([s["ci95"] for _, s in points])
            ax.errorbar(x, 100 * y, yerr=100 * np.abs(ci.T - y), marker="o", capsize=2, label=name)
        for edge in data["edges"]:
            ax.axvline(edge, color="0.85", linewidth=0.8, zorder=0)
        ax.set_xlim(data["edges"][0], data["edges"][-1])  # the whole accepted range: empty bands show
        ax.set_title(field, fontsize=9)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success (%)", fontsize=8)
    for ax in list(axes.flat)[len(result["fields"]) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def read_runs(
    runs: list[tuple[Path, tuple[str, ...]]], policies: tuple[str, ...] = ()
) -> tuple[list[dict], dict[str, str]]:
    """The trials of several ``ultradp eval`` runs (each folder's ``trials.jsonl``): of a run that
    names policies, only theirs (a name with no trial there is refused), and of every run only
    ``policies`` where given. Each policy's trials come from one run, so a policy found in two is
    refused, naming both. Returns the trials and, per policy, the folder they came from."""
    trials, sources = [], {}
    for folder, names in runs:
        path = folder / "trials.jsonl"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no trials (run `ultradp eval --out {folder}` first)")
        records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        absent = sorted(set(names) - {t["policy"] for t in records})
        if absent:
            raise KeyError(f"no trials of {', '.join(absent)} in {path}")
        records = [
            t for t in records if (not names or t["policy"] in names) and (not policies or t["policy"] in policies)
        ]
        for policy in sorted({t["policy"] for t in records}):
            if policy in sources:
                raise KeyError(
                    f"trials of {policy} in both {sources[policy]} and {folder}: take them from one "
                    f"({folder}:<policy>+<policy> names which of a run's policies are mapped)"
                )
            sources[policy] = str(folder)
        trials += records
    return trials, sources


def write(
    runs: list[tuple[Path, tuple[str, ...]]],
    subjects: list[Subject],
    out: Path | None = None,
    beyond: frozenset[str] = frozenset(),
    judged: str = PRODUCT_POLICY,
    policies: tuple[str, ...] = (),
) -> dict:
    """The maps of the evaluations in ``runs`` (:func:`read_runs`: each folder with the policies
    taken from it, none for all) into ``out`` (default the only run's folder):
    ``sensitivity.json``, ``sensitivity.md`` and ``sensitivity.png``. ``beyond``: ids of the set's
    subjects past those asked for (``--count``), whose trials are left out and counted
    (``left_out_trials``); a trial of any other subject not in ``subjects`` is refused.
    ``policies``: only these policies' trials (default every policy read; a name with no trial
    is refused, and so is a map without trials of ``judged``)."""
    if out is None and len(runs) > 1:
        raise ValueError("the maps of several runs need a folder of their own (--out)")
    trials, sources = read_runs(runs, policies)
    absent = sorted(set(policies) - set(sources))
    if absent:
        raise KeyError(f"no trials of {', '.join(absent)} in {', '.join(str(folder) for folder, _ in runs)}")
    if judged not in {t["policy"] for t in trials}:
        raise KeyError(f"no trials of {judged}, the policy the goal is judged for (name another with --judged)")
    kept = [t for t in trials if t["subject"] not in beyond]
    result = sensitivity(kept, {s.id: s for s in subjects}, judged, with_start=True)
    result["left_out_trials"] = len(trials) - len(kept)
    result["sources"] = {name: sources[name] for name in result["policies"]}
    out = out or runs[0][0]
    out.mkdir(parents=True, exist_ok=True)
    (out / "sensitivity.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "sensitivity.md").write_text("\n".join(markdown(result)) + "\n")
    figure(result, out / "sensitivity.png")
    return result
