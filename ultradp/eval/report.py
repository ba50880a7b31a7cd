"""The results report of ``ultradp reproduce``: ``docs/results.json``, ``docs/results.md`` and
its figures (``docs/images/results-*.png``). Three kinds of text are written by people and
included as they stand: what changed after the run (``docs/results-since.md``, under the run's lines
while it names the run's commit),
the sections measured apart from the run (``MEASURED_APART``) and the discussion, after reading
the figures (``docs/results-discussion.md``). ``ultradp reproduce --report-only`` writes the report
again from ``results.json`` after an edit to any of them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ultradp.data.episode import Episode  # noqa: E402
from ultradp.eval.harness import CEILING, REFERENCE, network_columns  # noqa: E402


def run_state_folder(docs: Path, start: str) -> Path:
    """Where a run from this start (docs/control.md, "The start") keeps its small state."""
    return docs / ("results-run" if start == "placed" else f"results-run-{start}")


# The paper's Tables I–III (Chen et al.; a real robot, 2 female + 2 male unseen volunteers × 5 trials),
# set beside ours. Table I: open loop; the transverse tracking error of the predicted pose (m in the paper, mm here),
# the predicted force (N) and torque (N·m), mean and max, and the predicted force's rate (N/s).
PAPER_TABLE_I = {
    "unseen": {"position_error_mm": 13.5, "position_error_max_mm": 22.1, "predicted_fz_mean_n": 2.503,
               "predicted_fz_max_n": 3.699, "predicted_torque_mean_nm": 0.259, "predicted_torque_max_nm": 0.526,
               "force_rate_n_per_s": 0.159},
    "known": {"position_error_mm": 10.4, "position_error_max_mm": 17.8, "predicted_fz_mean_n": 1.889,
              "predicted_fz_max_n": 3.728, "predicted_torque_mean_nm": 0.262, "predicted_torque_max_nm": 0.533,
              "force_rate_n_per_s": 0.154},
}  # fmt: skip
# Table II: successes of 20, the detector's landmark distance (px), SSIM with the expert's video, the
# blinded expert score (0–10, people's ratings: beside our proxy, not the same measure), mean dF_z/dt.
PAPER_TABLE_II = {
    "ultradp": {"successes": 19, "landmark_distance_px": 5.71, "ssim": 0.7683, "expert_score": 7.11,
                "force_rate_n_per_s": 0.187},
    "vs": {"successes": 17, "landmark_distance_px": 6.52, "ssim": 0.7124, "expert_score": 6.76,
           "force_rate_n_per_s": 0.329},
    "bc": {"successes": 6, "landmark_distance_px": 25.44, "ssim": 0.6219, "expert_score": 6.14,
           "force_rate_n_per_s": 0.189},
}  # fmt: skip
# Table III: successes of 20 (without pose and wrench: did not converge in training, not tested).
PAPER_TABLE_III = {"ultradp": 19, "ultradp-no-wrench": 0, "ultradp-no-pose": 8, "ultradp-no-wrench-pose": None}

TABLE_ORDER = [
    "ultradp",
    "vs",
    "bc",
    "ultradp-no-wrench",
    "ultradp-no-pose",
    "ultradp-no-wrench-pose",
    "ultradp-no-guidance",
    REFERENCE,
    CEILING,
]


def _f(value, digits: int = 2, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value * scale:.{digits}f}"


def _rounded(value):
    """Floats to three significant digits, inside dicts too (for the goals table)."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return float(f"{value:.3g}") if isinstance(value, float) and math.isfinite(value) else value


def heading_anchor(heading: str) -> str:
    """The anchor a Markdown renderer (GitHub's rule) gives a heading: lower case, every character
    but letters, digits, spaces, hyphens and underscores dropped, spaces as hyphens."""
    return "".join(c for c in heading.lower() if c.isalnum() or c in " -_").replace(" ", "-")


def _ordered(policies: dict) -> list[str]:
    return sorted(policies, key=lambda p: TABLE_ORDER.index(p) if p in TABLE_ORDER else len(TABLE_ORDER))


def closed_loop_table(policies: dict, names: list[str] | None = None, paper: dict | None = None) -> list[str]:
    """One row per policy: success with its interval, then every metric of docs/evaluation.md;
    under it, the paper's row where ``paper`` (successes of 20 and what else it reports) has one.
    SSIM (blur σ 2 px) is with the expert's video at the same places along the artery; the
    ``expert-reseeded`` row, the demonstrator with another hand, is its ceiling."""
    lines = [
        "| policy | success | 95 % CI | n | landmark dist. px (mm), network | … ground truth px | SSIM (ceiling: "
        "expert-reseeded) | proxy score | force rate N/s | mean F_z N | max F_z N | max F_z in successes N | time s "
        "| failure types |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names or _ordered(policies):
        if name not in policies:
            continue
        p = policies[name]
        failures = ", ".join(f"{k} {v}" for k, v in sorted(p["failure_types"].items())) or "none"
        lines.append(
            f"| {name} | {_f(p['success_rate'], 0, 100)} % | {_f(p['ci95'][0], 0, 100)}–{_f(p['ci95'][1], 0, 100)} % "
            f"| {p['n_trials']} | {_f(p['landmark_distance_px'], 1)} ({_f(p['landmark_distance_mm'], 2)}) "
            f"| {_f(p['landmark_distance_gt_px'], 1)} | {_f(p['ssim'], 3)} | {_f(p['expert_score_proxy'], 2)} "
            f"| {_f(p['force_rate_n_per_s'], 3)} | {_f(p['mean_fz_n'])} | {_f(p['max_force_n'])} "
            f"| {_f(p['max_force_success_n'])} | {_f(p['duration_s'], 1)} | {failures} |"
        )
        if paper and name in paper:
            lines.append(_paper_row(name, paper[name]))
    return lines


def policies_run_table(policies_run: dict) -> list[str]:
    """Every policy the run's records name: the checkpoint sha256 they ran (VS and the scripted
    policies carry their whole model in their settings), the inference settings, which of them
    were chosen on validation for those weights and where, and the protocols."""
    lines = [
        "| policy | checkpoint sha256 | settings | chosen on validation for these weights | protocols |",
        "|---|---|---|---|---|",
    ]
    for name, row in policies_run.items():
        hashes = ", ".join(f"`{h[:12]}…`" if h else "–" for h in row["checkpoint_sha256"])
        settings = " / ".join(
            ", ".join(f"{k}={_rounded(v)}" for k, v in each.items() if v is not None) if each else "–"
            for each in row["settings"]
        )
        inherited = set(row["inherited_settings"])
        if row["tuned_on"]:
            chosen = "; ".join(
                f"{t['setting']} on `{t['set']}` ({t['subjects']} subjects × {t['trials']})" for t in row["tuned_on"]
            )
        elif not row["ships_now"]:
            chosen = "not what ships now"
        else:
            chosen = "none"
        if inherited:
            chosen += f"; taken over from other weights: {', '.join(sorted(inherited))}"
        lines.append(f"| {name} | {hashes} | {settings} | {chosen} | {', '.join(row['protocols'])} |")
    return lines


def _paper_row(name: str, figures: dict | int | None) -> str:
    """The paper's figures for ``name`` (its Table II's dict, or Table III's successes of 20)."""
    if not isinstance(figures, dict):
        figures = {"successes": figures}
    wins = figures.get("successes")
    success = "not tested (did not converge)" if wins is None else f"{100 * wins / 20:.0f} % ({wins}/20)"
    score = figures.get("expert_score")
    return (
        f"| *paper: {name}* | {success} | – | 20 | {_f(figures.get('landmark_distance_px'), 2)} | – "
        f"| {_f(figures.get('ssim'), 3)} | {'–' if score is None else f'{score} (people, 0–10)'} "
        f"| {_f(figures.get('force_rate_n_per_s'), 3)} | – | – | – | – | – |"
    )


def open_loop_table(study: dict) -> list[str]:
    lines = [
        "| subjects | episodes | chunks | position error mean / end / max mm | rotation error ° "
        "| predicted F_z mean / max N | F_z error N | predicted torque mean / max N·m | predicted / recorded force "
        "rate N/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in study.items():
        if not s.get("chunks"):
            lines.append(f"| {name} | {s.get('episodes', 0)} | 0 | – | – | – | – | – | – |")
        else:
            lines.append(
                f"| {name} | {s['episodes']} | {s['chunks']} | {_f(s['position_error_mm'])} / "
                f"{_f(s['position_error_end_mm'])} / {_f(s['position_error_max_mm'])} | {_f(s['rotation_error_deg'])} "
                f"| {_f(s['predicted_fz_mean_n'])} / {_f(s['predicted_fz_max_n'])} | {_f(s['force_error_n'])} "
                f"| {_f(s['predicted_torque_mean_nm'], 3)} / {_f(s['predicted_torque_max_nm'], 3)} "
                f"| {_f(s['force_rate_n_per_s'])} / {_f(s['recorded_force_rate_n_per_s'])} |"
            )
        if (p := PAPER_TABLE_I.get(name)) is not None:
            lines.append(
                f"| *paper: {name}* | – | – | {_f(p['position_error_mm'], 1)} / – / "
                f"{_f(p['position_error_max_mm'], 1)} (transverse) | – "
                f"| {_f(p['predicted_fz_mean_n'], 3)} / {_f(p['predicted_fz_max_n'], 3)} | – "
                f"| {_f(p['predicted_torque_mean_nm'], 3)} / {_f(p['predicted_torque_max_nm'], 3)} "
                f"| {_f(p['force_rate_n_per_s'], 3)} / – |"
            )
    return lines


def paired_table(paired: dict, against: str = "ultradp") -> list[str]:
    lines = [
        "| pair | pairs | only first succeeds | only second succeeds | McNemar p | Δ proxy score (p) "
        "| Δ landmark distance px (p) |",
        "|---|---|---|---|---|---|---|",
    ]
    for pair, p in sorted(paired.items()):
        if against not in pair.split(" vs "):
            continue
        proxy, landmark = p["expert_score_proxy"], p["landmark_distance_px"]
        lines.append(
            f"| {pair} | {p['pairs']} | {p['only_first_succeeds']} | {p['only_second_succeeds']} "
            f"| {_f(p['mcnemar_p'], 3)} | {_f(proxy['mean_difference'])} ({_f(proxy['wilcoxon_p'], 3)}) "
            f"| {_f(landmark['mean_difference'], 1)} ({_f(landmark['wilcoxon_p'], 3)}) |"
        )
    return lines


# ---------------------------------------------------------------------- figures
def _kept_episodes(out: Path) -> dict[str, Episode]:
    kept = {}
    for path in sorted((out / "paper" / "episodes").glob("*.zarr")):
        episode = Episode(path)
        kept[episode.attrs["policy"]["name"]] = episode
    return {name: kept[name] for name in _ordered(kept)}


def figure_force_traces(episodes: dict[str, Episode], path: Path) -> Path:
    fig, axes = plt.subplots(len(episodes), 1, figsize=(8, 1.6 * len(episodes) + 0.6), sharex=True, squeeze=False)
    for ax, (name, e) in zip(axes[:, 0], episodes.items(), strict=True):
        t = e["trace/t"]
        ax.plot(t, e["trace/wrench_measured"][:, 2], lw=0.8, label="measured F_z")
        ax.plot(t, e["trace/force_desired_n"], lw=0.8, ls="--", label="desired F_z")
        ax.set_ylabel("N")
        ax.set_title(f"{name} — {e.attrs['subject']['id']}, seed {e.attrs['seed']}", fontsize=9)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_landmark_distance(episodes: dict[str, Episode], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for name, e in episodes.items():
        us = e["obs/us"]
        centre = (us.shape[-1] - 1) / 2
        line = ax.plot(e["obs/t"], np.abs(network_columns(us) - centre), lw=0.9, label=f"{name} (network)")[0]
        ax.plot(e["obs/t"], np.abs(e["gt/cca_column"] - centre), lw=0.6, ls=":", color=line.get_color())
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|artery column − centre| (px)")
    ax.set_title("Landmark distance to the image centre (solid: network, dotted: ground truth)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_success_by_cohort(results: dict, path: Path) -> Path:
    groups = {
        **{k: results["protocols"][k] for k in ("paper", "large") if k in results["protocols"]},
        **{c.removeprefix("shifted-"): s for c, s in results["shifted_by_cohort"].items()},
    }
    names = _ordered({n for g in groups.values() for n in g if not n.startswith("ultradp-")})
    fig, ax = plt.subplots(figsize=(9, 3.4))
    width = 0.8 / max(len(names), 1)
    for k, name in enumerate(names):
        rates = [g.get(name, {}).get("success_rate", np.nan) for g in groups.values()]
        ci = [g.get(name, {}).get("ci95", (np.nan, np.nan)) for g in groups.values()]
        err = np.array([[r - lo, hi - r] for r, (lo, hi) in zip(rates, ci, strict=True)]).T
        ax.bar(np.arange(len(groups)) + k * width, rates, width, yerr=err, capsize=2, label=name)
    ax.set_xticks(np.arange(len(groups)) + width * (len(names) - 1) / 2, list(groups))
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95 % CI)")
    ax.legend(fontsize=8, ncol=len(names))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_failure_types(results: dict, path: Path) -> Path:
    protocols = [p for p in ("paper", "large", "shifted") if p in results["protocols"]]
    fig, axes = plt.subplots(1, len(protocols), figsize=(5 * len(protocols), 3.6), sharey=True, squeeze=False)
    axes = axes[0]
    for ax, protocol in zip(axes, protocols, strict=True):
        policies = results["protocols"][protocol]
        names = _ordered(policies)
        kinds = sorted({k for p in policies.values() for k in p["outcomes"]}, key=lambda k: (k != "success", k))
        bottom = np.zeros(len(names))
        for kind in kinds:
            share = np.array([policies[n]["outcomes"].get(kind, 0) / policies[n]["n_trials"] for n in names])
            ax.bar(names, share, bottom=bottom, label=kind)
            bottom += share
        ax.set_title(f"{protocol} protocol", fontsize=9)
        ax.tick_params(axis="x", rotation=45, labelsize=7)
    axes[0].set_ylabel("share of trials")
    axes[-1].legend(fontsize=7, bbox_to_anchor=(1.0, 1.0), loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------- the report
# Sections measured apart from `ultradp reproduce`, each kept with its records in docs/<folder>/:
# about.md, written by hand (its `## ` heading, the commands that measured it, what it shows) and,
# for a set of sensitivity maps, the figure and tables that `ultradp sensitivity --out docs/<folder>`
# wrote. The report carries them as they stand, so `--report-only` keeps them.
MEASURED_APART = ("sensitivity", "sensitivity-wide", "combined")


def measured_apart_sections(docs: Path) -> list[str]:
    """The sections of ``MEASURED_APART`` kept under ``docs``, in that order; a folder without its
    ``about.md`` is left out, and an ``about.md`` that does not begin with its heading is refused."""
    lines = []
    for name in MEASURED_APART:
        about = docs / name / "about.md"
        if not about.is_file():
            continue
        text = about.read_text().strip()
        if not text.startswith("## "):
            raise ValueError(f"{about}: a section measured apart begins with its '## ' heading")
        lines += [text, ""]
        maps = docs / name / "sensitivity.md"
        if maps.is_file():
            figure = f"![success against each subject field]({name}/sensitivity.png)"
            lines += [figure, "", maps.read_text().strip(), ""]
    return lines


def write_report(results: dict, out: Path, docs: Path) -> Path:
    measured_apart = measured_apart_sections(docs)  # refused before anything is written
    images = docs / "images"
    images.mkdir(parents=True, exist_ok=True)
    kept = _kept_episodes(out)
    figures = {}
    for title, draw, name in (
        ("force traces", figure_force_traces, "results-force-traces.png"),
        ("landmark distance", figure_landmark_distance, "results-landmark-distance.png"),
    ):
        if kept:
            figures[title] = draw(kept, images / name)
        elif (images / name).is_file():  # drawn by the run; its episodes are not in --out (--report-only)
            figures[title] = images / name
    if results["protocols"]:
        figures["success by cohort"] = figure_success_by_cohort(results, images / "results-success-by-cohort.png")
        figures["failure types"] = figure_failure_types(results, images / "results-failure-types.png")
    (docs / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    r, hours = results, results["wall_time_s"] / 3600
    plan = "the reduced plan (--quick)" if r["mode"] == "quick" else "the full plan"
    lines = [
        "# Results: the paper's tables, reproduced in simulation",
        "",
        f"Generated by `{r['command']}` at commit `{r['commit']}`, {r['utc']}, wall time {hours:.2f} h "
        f"(expected {r['expected_wall_time_s'] / 3600:.2f} h), on {plan}: {json.dumps(r['plan'])}. The same "
        "figures are in `docs/results.json`; the metrics are defined in `docs/evaluation.md`.",
        "",
    ]
    if len({c for part in r.get("part_commits", {}).values() for c in part}) > 1:
        ran = "; ".join(f"{part} at {', '.join(f'`{c[:12]}`' for c in cs)}" for part, cs in r["part_commits"].items())
        saved = run_state_folder(Path("docs"), r.get("start", "blind")).as_posix()
        lines += [f"The run was resumed across commits (`{saved}/`): {ran}.", ""]
    if r["mode"] == "quick":
        lines += ["**This is the reduced plan: too few trials to report; it checks the pipeline end to end.**", ""]
    if r["not_shipped"]:
        lines += [f"Not shipped yet, so not run: {', '.join(r['not_shipped'])}.", ""]
    if r.get("pending"):
        lines += [
            f"**Incomplete run**: {', '.join(r['pending'])} not run yet (the run resumes where it stopped); "
            f"done: {', '.join(r['parts_done'])}.",
            "",
        ]
    # written by people: what changed after the run, which of its figures that dates; it names the
    # run's commit, so that a later run is not dated by it
    since = docs / "results-since.md"
    if since.is_file() and r["commit"][:12] in since.read_text():
        lines += [since.read_text().strip(), ""]
    lines += ["## The policies run", ""]
    if r.get("policies_run"):
        lines += policies_run_table(r["policies_run"])
    else:
        lines.append("(not in this run's results: made before they named each policy's checkpoint and settings)")
    lines.append("")
    lines += ["## Goals", "", "| goal | target | measured | met | figure |", "|---|---|---|---|---|"]
    goal_rows = len(lines)  # each row links its table's heading, once every heading is written
    lines += [""] * len(r["goals"])
    table_i = open_loop_table(r["open_loop"]) if r["open_loop"] else ["(pending)"]
    lines += ["", "## Table I: open loop (UltraDP on held-out demonstrations)", "", *table_i]
    lines += [""]
    paper = r["protocols"].get("paper", {})
    sections = [
        ("## Table II: the paper protocol (4 unseen subjects × trials), UltraDP against VS and BC", "paper",
         ["ultradp", "vs", "bc", REFERENCE, CEILING], PAPER_TABLE_II),
        ("## Table III: ablations, on the same trials", "paper",
         ["ultradp", "ultradp-no-wrench", "ultradp-no-pose", "ultradp-no-wrench-pose", "ultradp-no-guidance"],
         PAPER_TABLE_III),
        ("## The large protocol (unseen population)", "large", None, None),
        ("## The shifted cohort (its six populations together)", "shifted", None, None),
    ]  # fmt: skip
    for title, protocol, names, paper_rows in sections:
        table = (
            closed_loop_table(r["protocols"][protocol], names, paper_rows)
            if protocol in r["protocols"]
            else ["(pending)"]
        )
        lines += [title, "", *table, ""]
    if r["shifted_by_cohort"]:
        shifted = _ordered(r["protocols"]["shifted"])
        lines += [
            "Success by shifted population (bmi, neck, bifurcation, angle: one subject field moved; combined: "
            "several at once, near the edges of what the subject document accepts):",
            "",
            "| population | " + " | ".join(shifted) + " |",
            "|---|" + "---|" * len(shifted),
        ]
        for cohort, policies in r["shifted_by_cohort"].items():
            cells = [
                f"{_f(policies[n]['success_rate'], 0, 100)} % of {policies[n]['n_trials']}" if n in policies else "–"
                for n in shifted
            ]
            lines.append(f"| {cohort} | " + " | ".join(cells) + " |")
    lines += ["", "## Paired comparisons (same subjects, placements and seeds)", ""]
    for protocol, paired in r["paired"].items():
        lines += [f"{protocol}:", "", *paired_table(paired), ""]
    lines += ["## Figures", ""]
    for title, path in figures.items():
        lines += [f"![{title}](images/{path.name})", ""]
    lines += measured_apart
    ours, reported = paper.get("ultradp", {}), r["paper_reported"]
    large = r["protocols"].get("large", {}).get("ultradp", {})
    lines += [
        "## The paper's numbers beside ours",
        "",
        "| figure | paper | here |",
        "|---|---|---|",
        f"| UltraDP success on unseen subjects | {_f(reported['ultradp_success_rate_unseen'], 0, 100)} % "
        f"(paper protocol, {reported['paper_protocol_trials']} trials) "
        f"| {_f(ours.get('success_rate'), 0, 100)} % of {ours.get('n_trials', 0)} (paper protocol); "
        f"{_f(large.get('success_rate'), 0, 100)} % of {large.get('n_trials', 0)} (large) |",
        f"| training data | {reported['training_scans']} scans, {reported['training_sample_pairs']:,} sample "
        f"pairs, {reported['training_volunteers']} volunteers | 210 scans of 21 simulated subjects |",
        "",
        "The paper's Tables I–III stand in the tables above (*paper:* rows): its figures are of a real robot "
        "and volunteers, its expert score people's blinded ratings (ours an automatic proxy), its tracking "
        "error transverse only.",
        "",
    ]
    headings = [line[3:] for line in lines if line.startswith("## ")]
    for i, (name, g) in enumerate(r["goals"].items()):
        met = {True: "yes", False: "**no**", None: "not measured"}[g["met"]]
        heading = next(h for h in headings if h.startswith(g["figure"]))
        link = f"[{g['figure']}](#{heading_anchor(heading)})"
        lines[goal_rows + i] = f"| {name} | {g['target']} | {json.dumps(_rounded(g['measured']))} | {met} | {link} |"
    discussion = docs / "results-discussion.md"
    lines += ["## Discussion", "", discussion.read_text().strip() if discussion.is_file() else "(not written yet)", ""]
    path = docs / "results.md"
    path.write_text("\n".join(lines))
    return path
