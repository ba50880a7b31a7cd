"""The policy checkpoint (``ultradp.policy/1``): the one module that builds, saves, loads and
amends it, and writes its model card (docs/policy.md).

A checkpoint is one torch file holding a plain document (tensors, numbers, text; loaded with
``weights_only``): ``format``; ``config``, the recipe it was trained with
(:class:`~ultradp.models.recipe.TrainConfig`); ``state_dict``, the EMA weights in fp16 without
the frozen ultrasound trunk (the landmark network's, named by ``landmark_artery_sha256``);
``normalization``, the training store's statistics; ``metadata``, the training run (history,
episode split, wrist trunk hash, closed-loop validation along training, ``ultradp tune``
records); and, once calibrated or tuned, ``guidance_gain`` and ``inference`` (the settings the
policy runs with). Every write replaces the file whole (:func:`write_checkpoint`); every change
after the export goes through :func:`amend_policy_checkpoint`, which rewrites the model card
beside it (``<name>.md``). Loading needs the network's code and the landmark network, never the
training stack.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import torch

from ultradp.data.sequences import AffineNormalizer
from ultradp.data.training import make_normalizers
from ultradp.documents import file_sha256
from ultradp.models.checkpoints import POLICY_FORMAT, read_checkpoint, write_checkpoint
from ultradp.models.landmark import SHIPPED_WEIGHTS, LandmarkNet, artery_detector_sha256, load_checkpoint
from ultradp.models.policy_net import PolicyNet
from ultradp.models.recipe import TrainConfig


class CheckpointError(ValueError):
    """A policy checkpoint that is missing, corrupt, or made for something else."""


PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds ultradp/


def landmark_path(config: TrainConfig) -> Path:
    """The landmark network a recipe reads: its own file (a relative path is the project root's,
    so a shipped policy finds its network from any working directory), else the shipped one."""
    return PROJECT_ROOT / config.landmark_weights if config.landmark_weights else SHIPPED_WEIGHTS


def build_net(config: TrainConfig, landmark: LandmarkNet | None = None) -> PolicyNet:
    """The recipe's network with the landmark trunk (``landmark``, else the recipe's landmark
    network) loaded into its ultrasound encoder."""
    net = PolicyNet(config.net)
    if config.net.use_us:
        landmark = landmark or load_checkpoint(landmark_path(config))[0]
        if landmark.config.width != config.net.us_width:
            raise ValueError(f"net.us_width = {config.net.us_width}, the landmark network's is {landmark.config.width}")
        net.encoder.us_trunk.load_state_dict(landmark.trunk.state_dict())
    return net


def export_policy(net: PolicyNet, config: TrainConfig, stats: dict, path: Path, metadata: dict) -> Path:
    """The deployable checkpoint: fp16 weights (without the frozen ultrasound trunk, which is
    the landmark network's and is loaded from it), recipe, the normalisation it was trained
    with (``stats``: :attr:`DemonstrationDataset.statistics`), landmark hash."""
    frozen = config.net.use_us and config.net.freeze_us
    state = {
        k: v.detach().to(torch.float16) if v.is_floating_point() else v
        for k, v in net.state_dict().items()
        if not (frozen and k.startswith("encoder.us_trunk."))
    }
    document = {
        "format": POLICY_FORMAT,
        "config": config.model_dump(mode="json"),
        "state_dict": state,
        "normalization": {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()},
        "landmark_artery_sha256": artery_detector_sha256(load_checkpoint(landmark_path(config))[0]),
        "metadata": metadata,
    }
    return write_checkpoint(path, document)


def read_policy_checkpoint(path: Path) -> dict:
    """The document of the policy checkpoint at ``path`` (a :class:`CheckpointError` that names the
    file when it is missing, unreadable or of another format)."""
    return read_checkpoint(Path(path), POLICY_FORMAT, "policy", CheckpointError)


def amend_policy_checkpoint(path: Path, change: Callable[[dict], None]) -> dict:
    """Apply ``change`` to the checkpoint's document, write it back whole and rewrite its model
    card; the amended document."""
    document = read_policy_checkpoint(path)
    change(document)
    write_checkpoint(path, document)
    write_policy_card(path)
    return document


def load_policy_checkpoint(path: str | Path) -> tuple[PolicyNet, dict, dict[str, AffineNormalizer], LandmarkNet]:
    """The network (fp32, eval), the checkpoint document, the normalisers and the landmark
    network it reads; every mismatch is a :class:`CheckpointError` that says what."""
    path = Path(path)
    document = read_policy_checkpoint(path)
    config = TrainConfig.from_dict(document["config"], source=f"the recipe in {path.name}")
    landmark_file = landmark_path(config)
    landmark, _ = load_checkpoint(landmark_file)
    if config.net.use_us:  # its frozen trunk, and guidance's artery heads, are the landmark network's
        expected = document.get("landmark_artery_sha256")
        if expected is None:
            raise CheckpointError(
                f"{path} does not name the landmark trunk it was trained on (landmark_artery_sha256); retrain it"
            )
        if artery_detector_sha256(landmark) != expected:
            raise CheckpointError(f"{path} was trained on another landmark trunk than the one in {landmark_file}")
    net = build_net(config, landmark)
    state = {k: v.float() if v.is_floating_point() else v for k, v in document["state_dict"].items()}
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError as error:  # tensor shapes of another configuration
        first = str(error).split("\n\t")[1] if "\n\t" in str(error) else str(error)
        raise CheckpointError(f"{path} does not fit its recipe '{config.name}': {first.strip()}") from None
    missing = [k for k in missing if not (config.net.freeze_us and k.startswith("encoder.us_trunk."))]
    if missing or unexpected:
        raise CheckpointError(
            f"{path} does not fit its recipe '{config.name}': missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    try:
        normalizers = make_normalizers(document["normalization"])
    except KeyError as error:  # a checkpoint from before actions were standardised (decision 26)
        raise CheckpointError(f"{path} lacks the normalisation statistic {error}; retrain it") from None
    return net.eval(), document, normalizers, landmark


def weights_sha256(document: dict) -> str:
    """The sha256 of a policy checkpoint's weights (its ``state_dict``, as stored): unchanged by
    the inference settings, the tuning records or the model card written into the same file."""
    digest = hashlib.sha256()
    for key, value in sorted(document["state_dict"].items()):
        digest.update(key.encode())
        digest.update(value.contiguous().numpy().tobytes())
    return digest.hexdigest()


def settings_origin(document: dict) -> dict[str, str]:
    """Per stored inference setting: ``tuned`` when the latest ``ultradp tune`` record for it was
    made with these very weights (``weights_sha256``), else ``inherited`` (taken over from
    another checkpoint, or tuned on other weights)."""
    own = weights_sha256(document)
    latest = {r["setting"]: r for r in document["metadata"].get("tuning", [])}
    return {
        setting: "tuned" if latest.get(setting, {}).get("weights_sha256") == own else "inherited"
        for setting in document.get("inference", {})
    }


def inherit_inference(document: dict, source: Path) -> dict:
    """Give a checkpoint document the inference settings of the shipped checkpoint ``source``,
    with where they came from (``metadata.inference_from``: its name, file hash and tuning
    record); the settings count as inherited (``settings_origin``)."""
    theirs = read_policy_checkpoint(source)
    document["inference"] = dict(theirs.get("inference", {}))
    document["metadata"]["inference_from"] = {
        "checkpoint": source.name,
        "sha256": file_sha256(source),
        "tuning": theirs["metadata"].get("tuning", []),
    }
    return document


def _guidance_lines(document: dict) -> list[str]:
    """The model card's guidance calibration."""
    m = document["metadata"]
    lines = [
        "## Guidance calibration",
        f"- Realised fraction of a requested lateral shift: {m.get('guidance_realized_fraction', float('nan')):.3f}; "
        f"guidance_gain {document.get('guidance_gain', 1.0):.3f} (see `ultradp.policies.learned`).",
        "",
    ]
    return lines


def best_along_training(rows: list[dict]) -> dict:
    """The checkpoint to ship from the validation along training: the highest success rate, ties
    broken by the mean clear-and-centred fraction (as ``ultradp tune`` breaks them), then by the
    later epoch."""
    return max(rows, key=lambda r: (r["success_rate"], r["clear_and_centred"] or 0.0, r["epoch"]))


def _along_training_lines(metadata: dict) -> list[str]:
    """The model card's closed-loop validation of the run's snapshots, the shipped one marked."""
    rows = metadata.get("along_training")
    if not rows:
        return []
    first, shipped = rows[0], metadata["history"][-1]["epoch"]
    return [
        "## Validation along training (closed loop)",
        f"- {len(first['subjects'])} subjects ({first['subjects'][0]} …), {first['start']} start, each checkpoint "
        f"run as `{first['policy'].split(':', 1)[1] if ':' in first['policy'] else 'its own settings'}`.",
        f"- Shipped: epoch {shipped}; the rule (`ultradp ship --checkpoint best`) takes the highest success, then the "
        "highest mean clear-and-centred fraction, then the later epoch.",
        "",
        "| epoch | step | validation loss | trials | success (95 % CI) | clear & centred | stop-offset SD (mm) "
        "| outcomes |",
        "|---|---|---|---|---|---|---|---|",
        *[
            f"| {r['epoch']}{' ← shipped' if r['epoch'] == shipped else ''} | {r['step']:,} | {r['val_loss']:.4f} | "
            f"{_closed_loop_cells(r)} |"
            for r in rows
        ],
        "",
    ]


def _closed_loop_cells(r: dict) -> str:
    """A validation row's closed-loop cells: trials, success (95 % CI), clear & centred, stop SD, outcomes."""
    centred = f"{r['clear_and_centred']:.3f}" if r["clear_and_centred"] is not None else "–"
    spread = f"{r['stop_offset_sd_mm']:.1f}" if r["stop_offset_sd_mm"] is not None else "–"
    outcomes = ", ".join(f"{k} {v}" for k, v in sorted(r["outcomes"].items()))
    ci = f"{r['ci95'][0]:.0%}–{r['ci95'][1]:.0%}"
    return f"{r['n_trials']} | {r['success_rate']:.0%} ({ci}) | {centred} | {spread} | {outcomes}"


def _data_scaling_lines(metadata: dict) -> list[str]:
    """The model card's data-scaling rows: the same protocol on runs of more data (``ultradp
    data-scaling``), at (nearly) equal gradient steps."""
    rows = metadata.get("data_scaling")
    if not rows:
        return []
    return [
        "## Data scaling (closed loop, validation)",
        f"- The same {len(rows[0]['subjects'])} validation subjects and protocol as above, each checkpoint run as "
        f"`{rows[0]['policy'].partition(':')[2]}`; scans: the demonstrations generated, of which the judge "
        "passed the episodes trained on (training and held-out).",
        "",
        "| recipe | dataset | scans (passed) | epoch | step | trials | success (95 % CI) | clear & centred "
        "| stop-offset SD (mm) | outcomes |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *[
            f"| {r['recipe']} | `{r['dataset']}` | {r.get('scans') or '–'} ({r['episodes']}) | {r['epoch']} | "
            f"{r['step']:,} | {_closed_loop_cells(r)} |"
            for r in rows
        ],
        "",
    ]


def _tuning_lines(document: dict) -> list[str]:
    """The model card's account of ``ultradp tune`` (closed loop on the validation population)
    and of the settings it did not choose for these weights."""
    m = document["metadata"]
    own = weights_sha256(document)
    tuning = [r for r in m.get("tuning", []) if r.get("weights_sha256") == own]
    lines = ["## Validation (closed loop): inference settings", ""]
    inherited = {k: document["inference"][k] for k, v in settings_origin(document).items() if v != "tuned"}
    if inherited:
        source = m.get("inference_from")
        where = f"`{source['checkpoint']}` (sha256 {source['sha256'][:12]}…)" if source else "other weights"
        lines += [
            f"- **Not chosen for these weights**: {', '.join(f'`{k}` = {v}' for k, v in inherited.items())}, "
            f"taken over from {where}.",
            "",
        ]
    if not tuning:
        return lines + ["- Not tuned for these weights: every other setting is the default.", ""]
    for record in tuning:
        setting = record["setting"]
        lines += [
            f"### `{setting}` = {record['chosen']} (`ultradp tune`)",
            f"- {record['subjects']} subjects of the `{record['set']}` population × {record['trials']} trial(s), "
            f"paired seeds from {record['seed']}; the settings chosen above it in place.",
            "",
            f"| {setting} | trials | success | clear & centred | outcomes |",
            "|---|---|---|---|---|",
            *[
                f"| {c['value']} | {c['trials']} | {c['success_rate']:.1%} | {c['clear_and_centred']:.4f} | "
                + ", ".join(f"{k} {v}" for k, v in sorted(c["outcomes"].items()))
                + " |"
                for c in record["candidates"]
            ],
            "",
        ]
    return lines


CURVE_ROWS = 20  # about this many epochs of a long run in the card's table


def _run_lines(history: list[dict], run_history: list[dict] | None) -> list[str]:
    """The training curve; for a snapshot, the whole run's, the snapshot's epoch marked. A long
    run shows every k-th epoch, with the first, the last, the shipped one and the one of the
    lowest validation loss."""
    if not history:
        return []
    shipped, rows = history[-1]["epoch"], run_history or history
    stride = -(-len(rows) // CURVE_ROWS)
    lowest = min(rows, key=lambda h: h.get("val_loss", float("inf")))["epoch"]
    shown = [h for h in rows if h["epoch"] % stride == 0 or h["epoch"] in (1, rows[-1]["epoch"], shipped, lowest)]
    notes = [f"- A snapshot of the run at epoch {shipped} of {rows[-1]['epoch']} (marked)."] if run_history else []
    if stride > 1:
        notes.append(f"- Every {stride}th of {len(rows)} epochs, with the lowest validation loss (epoch {lowest}).")
    return [
        *notes,
        *([""] if notes else []),
        "| epoch | step | train loss | validation loss | wall (min) |",
        "|---|---|---|---|---|",
        *[
            f"| {h['epoch']}{' ← shipped' if run_history and h['epoch'] == shipped else ''} | {h.get('step', 0):,} | "
            f"{h['train_loss']:.4f} | {h.get('val_loss', float('nan')):.4f} | {h['wall_s'] / 60:.1f} |"
            for h in shown
        ],
        "",
    ]


def write_policy_card(checkpoint: Path) -> Path:
    """``<checkpoint>.md``: the recipe, data, training curve, wall time and guidance calibration."""
    document = read_policy_checkpoint(checkpoint)
    c, m = document["config"], document["metadata"]
    net = c["net"]
    history = m.get("history", [])
    inputs = [name for name in ("us", "rgbd", "pose", "wrench") if net[f"use_{name}"]]
    landmark = c.get("landmark_weights") or SHIPPED_WEIGHTS.relative_to(PROJECT_ROOT).as_posix()
    readers = "its guidance and stop read" if net["kind"] == "diffusion" else "its stop reads"
    lines = [
        f"# {c['name']} — model card",
        "",
        f"{'UltraDP: a diffusion policy' if net['kind'] == 'diffusion' else 'BC: behaviour cloning'} over "
        f"{', '.join(inputs)} (`ultradp.models.policy_net`, `ultradp.policies.learned`). Simulated data only.",
        "",
        "## Recipe",
        f"- `ultradp train --config {c['name']}` (configs/{c['name']}.json); the full recipe is stored in "
        "the checkpoint.",
        f"- n_obs {net['n_obs']}, horizon {net['horizon']}, n_exec {net['n_exec']}; ultrasound trunk: the landmark "
        f"network's (`{landmark}`, also the detector {readers}; frozen: {net['freeze_us']}); "
        f"wrist RGB-D at {net['rgbd_px']} px, trunk width {net['rgbd_width']}; "
        + (
            f"U-Net down_dims {net['down_dims']}, kernel {net['kernel']}, predicting the "
            f"{'clean chunk' if net.get('prediction') == 'sample' else 'noise'}; DDPM {net['train_steps']} steps "
            f"(squared cosine), DDIM {net['inference_steps']} steps at inference."
            if net["kind"] == "diffusion"
            else f"an MLP (hidden width {net['bc_hidden']}) regressing the chunk, mean-squared error."
        ),
        f"- {c['epochs']} epochs planned (stop after {c['max_minutes']} min), batch {c['batch_size']}, AdamW lr "
        f"{c['lr']}, warm-up {c['warmup_steps']}, EMA power {c['ema_power']}, augmentation {c['augment']}, approach "
        f"samples drawn {c.get('approach_weight', 1.0)}× as often, seed {c['seed']}.",
        "",
        "## Data",
        f"- `{c['dataset']}`: {len(m.get('train_episodes', []))} training episodes ({m.get('train_rows')} samples), "
        f"{len(m.get('validation_episodes', []))} validation episodes (held out by episode).",
        "",
        "## Training",
        f"- Trained {m.get('trained_at')} at commit `{m.get('commit')}`, torch {m.get('torch')}, "
        f"{m.get('threads')} CPU threads, world size {m.get('world_size')}; {m.get('parameters', 0):,} parameters.",
        "",
        *_run_lines(history, m.get("run_history")),
        *([f"- Stopped {m['stopped']}.", ""] if m.get("stopped") else []),
        *_along_training_lines(m),
        *_data_scaling_lines(m),
        *(_guidance_lines(document) if net["kind"] == "diffusion" else []),
        *_tuning_lines(document),
    ]
    path = checkpoint.with_suffix(".md")
    path.write_text("\n".join(lines))
    return path
