"""``ultradp pretrain``: train the landmark network on labelled frames; ``--evaluate`` measures it.

Training frames come from subjects of the training population (indices from 0; the 21 named
training subjects are its first 21), validation frames from the validation population (the
only frames a recipe may be chosen on), evaluation frames from the unseen population, so no
evaluated subject was seen. The schedule is fixed in :class:`PretrainConfig` (no checkpoint is
chosen on evaluation frames).

One run has two stages:

1. **The artery detector** (:func:`train`): the trunk and the artery heads, end to end. AdamW,
   linear warm-up then cosine decay, random horizontal flips (the column mirrored) and
   gain/contrast jitter. Loss: binary cross-entropy on presence plus a Huber loss (δ = 1 px)
   on the column of frames that show the CCA, in pixels / 8. ``artery_detector_from`` takes
   this stage from an existing checkpoint instead, bit for bit, so the policies trained on
   its trunk stay valid. After every epoch the stage's whole state (weights, optimiser,
   schedule, random state, history) is written beside the checkpoint-to-be; an interrupted
   run resumed from it (``ultradp pretrain --resume``, the same recipe only) ends bit for bit
   where an uninterrupted one would.
2. **The bifurcation heads** (:func:`train_bifurcation`) on the frozen trunk: its feature maps
   of the scan-mix frames and of frames near the bifurcation (both sides, ±25 mm) are
   computed once, for ``augment_copies`` copies of each frame (the first as it is, the others
   flipped and jittered as in stage 1). Loss: binary cross-entropy on "in view" plus a Huber
   loss (δ = 1 mm) on the offset clipped to ±15 mm, in mm / 5, over frames that show the
   artery or the bifurcation (where the image can tell).

Metrics (:func:`evaluate`): presence accuracy at probability 0.5, ROC AUC of the presence
probability, and the mean absolute column error (px at the frame's width) over frames that show
the CCA, whatever the presence head says; bifurcation accuracy at probability 0.5 (and its
balanced form, the mean of the two classes' recalls), and the offset's mean absolute error (mm,
against the clipped truth) over frames that show the artery or the bifurcation. Each on the
scan-mix frames and, prefixed ``near_``, on the frames near the bifurcation.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import subprocess
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field
from scipy.stats import rankdata
from torch import Tensor, nn

import ultradp
from ultradp.documents import StrictModel, bounded, file_sha256
from ultradp.models.checkpoints import read_checkpoint, write_checkpoint
from ultradp.models.landmark import (
    BIFURCATION_WINDOW_M,
    SHIPPED_WEIGHTS,
    LandmarkConfig,
    LandmarkNet,
    artery_detector_sha256,
    frames_tensor,
    load_artery_detector,
    load_checkpoint,
    save_checkpoint,
    stored_precision,
)
from ultradp.robot_description import TOOL
from ultradp.sim.subject import band_edges, band_of
from ultradp.train.landmark_frames import (
    FrameMix,
    FrameSet,
    frame_set_key,
    frame_subjects,
    generate_frames,
    open_frames,
)

FRAMES_DIR = Path("data/landmark")
RECIPES_DIR = Path(__file__).parent / "configs" / "pretrain"  # the shipped recipes other than the default


MIXES = {"scan": FrameMix(), "bifurcation": FrameMix(on=0.0, beside=0.0, poor=0.0, near=1.0)}


class FrameSetConfig(StrictModel):
    population: str
    first: Annotated[int, Field(ge=0)] = 0
    subjects: Annotated[int, bounded(1, 10000, "subjects", "how many subjects")]
    per_subject: Annotated[int, bounded(1, 10000, "frames", "frames per subject")]
    seed: Annotated[int, Field(ge=0)]
    mix: Literal["scan", "bifurcation"] = "scan"  # what a scan shows, or only frames near the bifurcation

    def frame_set(self, size_px: int) -> FrameSet:
        return FrameSet(
            self.population, self.first, self.subjects, self.per_subject, self.seed, size_px, MIXES[self.mix]
        )


class PretrainConfig(StrictModel):
    """The whole recipe of the shipped landmark network."""

    net: LandmarkConfig = LandmarkConfig()
    train_frames: FrameSetConfig = FrameSetConfig(population="train", subjects=100, per_subject=60, seed=1)
    # Stage 1 trains on these beside train_frames: e.g. frames near the bifurcation, where "the CCA
    # is present" has its edges (a CCA 10 mm past the bifurcation, an ICA alone above it).
    extra_train_frames: list[FrameSetConfig] = []
    validation_frames: FrameSetConfig = FrameSetConfig(population="validation", subjects=20, per_subject=50, seed=3)
    eval_frames: FrameSetConfig = FrameSetConfig(population="unseen", subjects=40, per_subject=50, seed=2)
    epochs: Annotated[int, bounded(1, 1000, "epochs", "passes over the training frames")] = 24
    batch_size: Annotated[int, bounded(1, 4096, "frames", "batch size")] = 64
    lr: Annotated[float, bounded(1e-6, 1.0, "", "peak learning rate")] = 2e-3
    weight_decay: Annotated[float, bounded(0.0, 1.0, "", "AdamW weight decay")] = 1e-4
    warmup_steps: Annotated[int, bounded(0, 100000, "steps", "linear warm-up")] = 100
    column_weight: Annotated[float, bounded(0.0, 100.0, "", "weight of the column loss (px / 8)")] = 1.0
    seed: Annotated[int, Field(ge=0)] = 0
    # Stage 2: the bifurcation heads on the frozen trunk.
    artery_detector_from: str | None = None  # a landmark checkpoint whose trunk and artery heads stage 1 takes
    bifurcation_frames: FrameSetConfig = FrameSetConfig(
        population="train", subjects=100, per_subject=30, seed=4, mix="bifurcation"
    )
    validation_bifurcation_frames: FrameSetConfig = FrameSetConfig(
        population="validation", subjects=20, per_subject=25, seed=5, mix="bifurcation"
    )
    eval_bifurcation_frames: FrameSetConfig = FrameSetConfig(
        population="unseen", subjects=40, per_subject=25, seed=6, mix="bifurcation"
    )
    # Measured band by band (never trained or chosen on): the whole accepted range of each
    # field of BAND_FIELDS, from the stratified population.
    band_frames: FrameSetConfig = FrameSetConfig(population="stratified", subjects=240, per_subject=10, seed=7)
    bifurcation_epochs: Annotated[int, bounded(1, 1000, "epochs", "passes over the cached feature maps")] = 60
    bifurcation_lr: Annotated[float, bounded(1e-6, 1.0, "", "peak learning rate of the bifurcation heads")] = 1e-3
    offset_weight: Annotated[float, bounded(0.0, 100.0, "", "weight of the offset loss (mm / 5)")] = 1.0
    augment_copies: Annotated[int, bounded(1, 16, "copies", "feature maps cached per frame (1: no augmentation)")] = 3


def frames_path(frame_set: FrameSet) -> Path:
    key = json.dumps(frame_set_key(frame_set), sort_keys=True)
    return FRAMES_DIR / f"{frame_set.population}-{hashlib.sha1(key.encode()).hexdigest()[:10]}.zarr"


def load_frames(config: FrameSetConfig, size_px: int, workers: int) -> dict[str, np.ndarray]:
    """The frame set from its cache under ``data/landmark/``, generated first if absent or incomplete."""
    frame_set = config.frame_set(size_px)
    path = frames_path(frame_set)
    try:
        return open_frames(path)
    except (FileNotFoundError, ValueError, KeyError):
        generate_frames(frame_set, path, workers, overwrite=True)
        return open_frames(path)


def _augment(frames: Tensor, columns: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Random horizontal flips (column mirrored) and gain/contrast jitter, per frame."""
    b, width = frames.shape[0], frames.shape[-1]
    flip = torch.rand(b, generator=generator) < 0.5
    frames = torch.where(flip[:, None, None, None], frames.flip(-1), frames)
    columns = torch.where(flip, (width - 1) - columns, columns)
    gain = torch.empty(b, 1, 1, 1).uniform_(0.75, 1.3, generator=generator)
    gamma = torch.empty(b, 1, 1, 1).uniform_(0.8, 1.25, generator=generator)
    return (frames.clamp_min(0.0) ** gamma * gain).clamp(0.0, 1.0), columns


def _lr_factor(step: int, warmup: int, total: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))


def _fit(
    parameters,
    batch_loss,
    n_samples: int,
    epochs: int,
    lr: float,
    config: PretrainConfig,
    generator: torch.Generator,
    log,
    stage: str | None = None,
    resumed: dict | None = None,
    after_epoch=None,
) -> list[dict]:
    """AdamW with linear warm-up and cosine decay over ``epochs`` of shuffled batches of sample
    indices, each batch's loss from ``batch_loss``; one JSON line logged per epoch (under
    ``stage``, if given), the history returned. ``after_epoch(state)`` receives, after each
    epoch, what continues the run (optimiser, schedule, random state, history); ``resumed`` is
    such a state, from which the run goes on exactly as if it had not stopped."""
    optimiser = torch.optim.AdamW(parameters, lr=lr, weight_decay=config.weight_decay)
    steps_per_epoch = n_samples // config.batch_size
    total = steps_per_epoch * epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda s: _lr_factor(s, config.warmup_steps, total))
    history: list[dict] = []
    if resumed is not None:
        optimiser.load_state_dict(resumed["optimiser"])
        scheduler.load_state_dict(resumed["scheduler"])
        generator.set_state(resumed["generator"])
        history = list(resumed["history"])
    t0 = time.perf_counter() - (history[-1]["wall_s"] if history else 0.0)
    for epoch in range(len(history), epochs):
        order = torch.randperm(n_samples, generator=generator)
        losses = []
        for k in range(steps_per_epoch):
            loss = batch_loss(order[k * config.batch_size : (k + 1) * config.batch_size])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            scheduler.step()
            losses.append(loss.item())
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "wall_s": time.perf_counter() - t0})
        if after_epoch is not None:
            after_epoch(
                {
                    "optimiser": optimiser.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "generator": generator.get_state(),
                    "history": history,
                }
            )
        log(json.dumps({stage: history[-1]} if stage else history[-1]))
    return history


STAGE1_STATE_FORMAT = "ultradp.landmark-stage1-state/1"


def stage1_state_path(weights: Path) -> Path:
    """Where a run writing ``weights`` keeps its first stage's state between epochs."""
    return weights.with_name(weights.stem + ".stage1-state.pt")


def train(
    config: PretrainConfig, workers: int = 2, log=print, state_path: Path | None = None
) -> tuple[LandmarkNet, dict]:
    """Train the landmark network (stage 1); returns it with the run's record (data, losses,
    wall time). With ``state_path`` the stage's state is written there after every epoch
    (atomically), and a state already there, of the same recipe, is continued from."""
    torch.manual_seed(config.seed)
    size = config.net.image_width_px
    t0 = time.perf_counter()
    sets = [load_frames(frames, size, workers) for frames in [config.train_frames, *config.extra_train_frames]]
    data = {key: np.concatenate([frames[key] for frames in sets]) for key in ("image", "present", "column")}
    frames_s = time.perf_counter() - t0
    images = frames_tensor(data["image"])
    present = torch.from_numpy(data["present"])
    columns = torch.from_numpy(np.nan_to_num(data["column"], nan=0.0))
    net = LandmarkNet(config.net)
    generator = torch.Generator().manual_seed(config.seed)
    bce, huber = nn.BCEWithLogitsLoss(), nn.HuberLoss(delta=1.0, reduction="sum")

    def batch_loss(batch: Tensor) -> Tensor:
        x, col = _augment(images[batch], columns[batch], generator)
        logit, fraction = net(x)
        target = present[batch]
        loss = bce(logit, target.float())
        if target.any():
            pixels = fraction[target] * (size - 1)
            loss = loss + config.column_weight * huber(pixels, col[target]) / 8.0 / target.sum()
        return loss

    resumed = _read_stage1_state(state_path, config) if state_path is not None and state_path.exists() else None
    if resumed is not None:
        net.load_state_dict(resumed["net"])
        log(json.dumps({"resumed": {"from": str(state_path), "epochs_done": len(resumed["history"])}}))

    def keep(state: dict) -> None:
        write_checkpoint(
            state_path,
            {"format": STAGE1_STATE_FORMAT, "recipe": config.model_dump(), "net": net.state_dict(), **state},
        )

    net.train()
    history = _fit(
        net.parameters(),
        batch_loss,
        len(images),
        config.epochs,
        config.lr,
        config,
        generator,
        log,
        resumed=resumed,
        after_epoch=keep if state_path is not None else None,
    )
    net.eval()
    record = {
        "train_frames": len(images),
        "train_present_fraction": float(present.float().mean()),
        "frame_generation_s": frames_s,
        "train_wall_s": history[-1]["wall_s"] if history else 0.0,  # across a resume, the epochs' own time
        "history": history,
        **({"resumed_after_epoch": len(resumed["history"])} if resumed is not None else {}),
    }
    return net, record


def _read_stage1_state(path: Path, config: PretrainConfig) -> dict:
    """A first stage's saved state, refused if it is unreadable, something else or another recipe's."""
    state = read_checkpoint(path, STAGE1_STATE_FORMAT, "landmark stage-1 state")
    recipe, stored = config.model_dump(), state["recipe"]
    if stored != recipe:
        changed = sorted(k for k in recipe.keys() | stored.keys() if stored.get(k) != recipe.get(k))
        raise ValueError(
            f"{path} was written by another recipe (it differs in {', '.join(changed)}); delete it to start again"
        )
    return state


def bifurcation_targets(data: dict[str, np.ndarray]) -> tuple[Tensor, Tensor, Tensor]:
    """(in view, offset clipped to the window (m), whether the image can tell the offset: it
    shows the artery or the bifurcation) of a frame set."""
    in_view = torch.from_numpy(data["bifurcation"])
    offset = torch.from_numpy(np.clip(data["offset"], -BIFURCATION_WINDOW_M, BIFURCATION_WINDOW_M).astype(np.float32))
    return in_view, offset, torch.from_numpy(data["present"]) | in_view


@torch.inference_mode()
def _cached_features(
    net: LandmarkNet, images: Tensor, copies: int, generator: torch.Generator, batch: int = 256
) -> Tensor:
    """The frozen trunk's feature maps (copies × N, C, h, w) of the frames: the first copy as
    they are, the others flipped and jittered (``_augment``)."""
    out = []
    for copy in range(copies):
        for k in range(0, len(images), batch):
            x = images[k : k + batch]
            if copy:
                x, _ = _augment(x, torch.zeros(len(x)), generator)
            out.append(net.features(x))
    return torch.cat(out)


def train_bifurcation(net: LandmarkNet, config: PretrainConfig, workers: int = 2, log=print) -> dict:
    """Stage 2: fit the bifurcation heads on the frozen trunk (module docstring); returns the
    stage's record."""
    torch.manual_seed(config.seed + 1)
    size = config.net.image_width_px
    t0 = time.perf_counter()
    sets = [load_frames(c, size, workers) for c in (config.train_frames, config.bifurcation_frames)]
    data = {k: np.concatenate([d[k] for d in sets]) for k in ("image", "present", "bifurcation", "offset")}
    frames_s = time.perf_counter() - t0
    generator = torch.Generator().manual_seed(config.seed + 1)
    net.eval()
    t1 = time.perf_counter()
    features = _cached_features(net, frames_tensor(data["image"]), config.augment_copies, generator)
    cache_s = time.perf_counter() - t1
    in_view, offset, tells = (t.repeat(config.augment_copies) for t in bifurcation_targets(data))
    for p in net.parameters():
        p.requires_grad_(False)
    heads = net.bifurcation_heads
    for p in heads.parameters():
        p.requires_grad_(True)
    bce, huber = nn.BCEWithLogitsLoss(), nn.HuberLoss(delta=1.0, reduction="sum")

    def batch_loss(batch: Tensor) -> Tensor:
        logit, predicted = net.read_bifurcation(features[batch])
        loss = bce(logit, in_view[batch].float())
        told = tells[batch]
        if told.any():
            error_mm = (predicted[told] - offset[batch][told]) * 1000
            loss = loss + config.offset_weight * huber(error_mm, torch.zeros_like(error_mm)) / 5.0 / told.sum()
        return loss

    t2 = time.perf_counter()
    heads.train()
    history = _fit(
        heads.parameters(),
        batch_loss,
        len(features),
        config.bifurcation_epochs,
        config.bifurcation_lr,
        config,
        generator,
        log,
        stage="bifurcation",
    )
    net.eval()
    for p in net.parameters():
        p.requires_grad_(True)
    return {
        "frames": len(data["image"]),
        "bifurcation_fraction": float(data["bifurcation"].mean()),
        "frame_generation_s": frames_s,
        "feature_cache_s": cache_s,
        "train_wall_s": time.perf_counter() - t2,
        "history": history,
    }


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (the Mann–Whitney statistic, ties counted half)."""
    labels = labels.astype(bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


@torch.inference_mode()
def predict(net: LandmarkNet, images: np.ndarray, batch: int = 256) -> dict[str, np.ndarray]:
    """Per uint8 frame: presence probability, column (px), bifurcation probability, offset (m)."""
    out = {k: [] for k in ("probability", "column", "bifurcation_probability", "offset")}
    for k in range(0, len(images), batch):
        features = net.features(frames_tensor(images[k : k + batch]))
        logit, fraction = net.read_heads(features)
        bifurcation_logit, offset = net.read_bifurcation(features)
        out["probability"].append(torch.sigmoid(logit).numpy())
        out["column"].append(fraction.numpy() * (images.shape[-1] - 1))
        out["bifurcation_probability"].append(torch.sigmoid(bifurcation_logit).numpy())
        out["offset"].append(offset.numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def evaluate_bifurcation(predicted: dict[str, np.ndarray], data: dict[str, np.ndarray]) -> dict:
    """The bifurcation heads' metrics (module docstring) of one frame set."""
    in_view, offset, tells = (t.numpy() for t in bifurcation_targets(data))
    called = predicted["bifurcation_probability"] >= 0.5
    recalls = [
        np.mean(called[in_view] == 1) if in_view.any() else np.nan,
        np.mean(called[~in_view] == 0) if (~in_view).any() else np.nan,
    ]
    error_mm = np.abs(predicted["offset"] - offset)[tells] * 1000
    return {
        "bifurcation_fraction": float(in_view.mean()),
        "bifurcation_accuracy": float(np.mean(called == in_view)),
        "bifurcation_balanced_accuracy": float(np.nanmean(recalls)),
        "bifurcation_roc_auc": roc_auc(predicted["bifurcation_probability"], in_view),
        "bifurcation_offset_mae_mm": float(error_mm.mean()) if len(error_mm) else float("nan"),
    }


def evaluate(net: LandmarkNet, data: dict[str, np.ndarray], near: dict[str, np.ndarray] | None = None) -> dict:
    """The metrics of the module docstring, overall and per kind of frame; with ``near`` (frames
    near the bifurcation), its bifurcation metrics too, prefixed ``near_``."""
    predicted = predict(net, data["image"])
    probability, column = predicted["probability"], predicted["column"]
    present = data["present"].astype(bool)
    error = np.abs(column - data["column"])[present]
    width = data["image"].shape[-1]
    metrics = {
        "frames": len(present),
        "subjects": len(np.unique(data["subject"])),
        "present_fraction": float(present.mean()),
        "presence_accuracy": float(np.mean((probability >= 0.5) == present)),
        "roc_auc": roc_auc(probability, present),
        "x_mae_px": float(error.mean()) if len(error) else float("nan"),
        "x_p95_px": float(np.percentile(error, 95)) if len(error) else float("nan"),
        "x_mae_mm": float(error.mean() * TOOL.face_length_m / width * 1000),
        "width_px": width,
    }
    for k, name in enumerate(("on", "beside", "poor")):
        chosen = data["kind"] == k
        metrics[f"accuracy_{name}"] = float(np.mean((probability[chosen] >= 0.5) == present[chosen]))
    metrics |= evaluate_bifurcation(predicted, data)
    if near is not None:
        metrics["near_frames"] = len(near["image"])
        metrics |= {f"near_{k}": v for k, v in evaluate_bifurcation(predict(net, near["image"]), near).items()}
    return metrics


BAND_FIELDS = ("cca_depth_m", "bmi")
BAND_PRESENCE_GOAL = 0.95  # presence accuracy in every band
BAND_COLUMN_GOAL_PX = 3.0  # and column MAE


def evaluate_bands(net: LandmarkNet, data: dict[str, np.ndarray], frames: FrameSetConfig) -> dict:
    """Presence accuracy and column MAE (px) per band of each field of :data:`BAND_FIELDS`
    (``ultradp.sim.subject.band_edges``), over ``data``, the frames of ``frames``; each band's
    goal (:data:`BAND_PRESENCE_GOAL`, :data:`BAND_COLUMN_GOAL_PX`) and whether every band holds it."""
    subjects = frame_subjects(frames.frame_set(net.config.image_width_px))
    predicted = predict(net, data["image"])
    present = data["present"].astype(bool)
    correct = (predicted["probability"] >= 0.5) == present
    error = np.abs(predicted["column"] - data["column"])
    bands: dict = {}
    for field in BAND_FIELDS:
        edges = band_edges(field)
        band = np.array([band_of(getattr(subjects[i], field), edges) for i in data["subject"]])
        bands[field] = []
        for b in range(len(edges) - 1):
            chosen = band == b
            shown = chosen & present
            accuracy = float(correct[chosen].mean()) if chosen.any() else float("nan")
            mae = float(error[shown].mean()) if shown.any() else float("nan")
            bands[field].append(
                {
                    "low": float(edges[b]),
                    "high": float(edges[b + 1]),
                    "subjects": len(np.unique(data["subject"][chosen])),
                    "frames": int(chosen.sum()),
                    "present_frames": int(shown.sum()),
                    "presence_accuracy": accuracy,
                    "x_mae_px": mae,
                    "held": bool(accuracy >= BAND_PRESENCE_GOAL and mae <= BAND_COLUMN_GOAL_PX),
                }
            )
    return {
        "population": frames.population,
        "fields": bands,
        "held": all(b["held"] for rows in bands.values() for b in rows),
    }


def bands_section(bands: dict, evaluate: str = "ultradp pretrain --evaluate") -> list[str]:
    """The model card's per-band table (``evaluate``: the command that measures it)."""
    lines = [
        f"## By band, on the `{bands['population']}` population (`{evaluate}`)",
        "",
        "The whole accepted range of artery depth (5 mm bands) and BMI (bands of 6), never trained on. "
        f"Goal in every band: presence accuracy ≥ {BAND_PRESENCE_GOAL:.0%}, column MAE ≤ {BAND_COLUMN_GOAL_PX:g} px.",
        "",
        "| field | band | subjects | frames (CCA shown) | presence accuracy | column MAE | goal |",
        "|---|---|---|---|---|---|---|",
    ]
    for field, rows in bands["fields"].items():
        for b in rows:
            lines.append(
                f"| {field} | {b['low']:.4g}–{b['high']:.4g} | {b['subjects']} | {b['frames']} "
                f"({b['present_frames']}) | {b['presence_accuracy']:.2%} | {b['x_mae_px']:.2f} px | "
                f"{'held' if b['held'] else '**missed**'} |"
            )
    return [*lines, ""]


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def provenance(net: torch.nn.Module) -> dict:
    """What made a trained network, for its checkpoint's metadata: the commit, the versions of
    ultradp, torch and Python, the threads, the time, the parameter count."""
    return {
        "commit": git_commit(),
        "ultradp": ultradp.__version__,
        "torch": str(torch.__version__),
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parameters": sum(p.numel() for p in net.parameters()),
    }


def pretrain(
    config: PretrainConfig,
    weights: Path,
    workers: int = 2,
    overwrite: bool = False,
    log=print,
    resume: bool = False,
) -> dict:
    """Both stages, the checkpoint (fp16) and its model card, the evaluation on unseen frames.

    The first stage keeps its state beside ``weights`` (:func:`stage1_state_path`) after every
    epoch until the checkpoint is written; ``resume`` continues an interrupted run from it (the
    same recipe only), ``overwrite`` starts again."""
    if weights.exists() and not overwrite:
        raise FileExistsError(f"{weights} already exists; pass --overwrite to replace it")
    state_path = stage1_state_path(weights)
    if state_path.exists() and not resume:
        if not overwrite:
            raise FileExistsError(
                f"{state_path} holds an interrupted run; pass --resume to continue it or --overwrite to start again"
            )
        state_path.unlink()
    if config.artery_detector_from:
        source = Path(config.artery_detector_from)
        net, source_metadata = load_artery_detector(source)
        if net.config != config.net:
            raise ValueError(
                f"artery_detector_from: {source} has the network {net.config.model_dump()}, the recipe "
                f"{config.net.model_dump()}"
            )
        record = {
            key: source_metadata[key]
            for key in ("train_frames", "train_present_fraction", "frame_generation_s", "train_wall_s", "history")
        }
        record["artery_detector"] = {
            "from": str(source),
            "file_sha256": file_sha256(source),
            **{key: source_metadata.get(key) for key in ("commit", "trained_at", "config")},
        }
    else:
        net, record = train(config, workers, log, state_path)
    net.load_state_dict(stored_precision(net.state_dict()))
    record["bifurcation"] = train_bifurcation(net, config, workers, log)
    net.load_state_dict(stored_precision(net.state_dict()))  # measure the network as it ships
    record["artery_detector_sha256"] = artery_detector_sha256(net)
    size = config.net.image_width_px
    record["validation_metrics"] = evaluate(
        net,
        load_frames(config.validation_frames, size, workers),
        load_frames(config.validation_bifurcation_frames, size, workers),
    )
    log(json.dumps({"validation": record["validation_metrics"]}))
    metrics = evaluate(
        net, load_frames(config.eval_frames, size, workers), load_frames(config.eval_bifurcation_frames, size, workers)
    )
    bands = evaluate_bands(net, load_frames(config.band_frames, size, workers), config.band_frames)
    metadata = {
        "config": config.model_dump(),
        **provenance(net),
        **record,
        "unseen_metrics": metrics,
        "unseen_bands": bands,
    }
    save_checkpoint(net, weights, metadata)
    write_model_card(weights, metadata)
    state_path.unlink(missing_ok=True)
    return metrics


def evaluate_checkpoint(
    weights: Path, config: PretrainConfig | None = None, workers: int = 2, write_card: bool = False
) -> dict:
    """Metrics of a checkpoint on the unseen frames of its own recipe (or of ``config``), and
    per band (``bands``); ``write_card``: its model card rewritten with these band figures (the
    checkpoint itself is left as it is)."""
    net, metadata = load_checkpoint(weights)
    config = config or PretrainConfig.from_dict(metadata["config"])
    size = net.config.image_width_px
    metrics = evaluate(
        net, load_frames(config.eval_frames, size, workers), load_frames(config.eval_bifurcation_frames, size, workers)
    )
    bands = evaluate_bands(net, load_frames(config.band_frames, size, workers), config.band_frames)
    if write_card:
        write_model_card(weights, {**metadata, "unseen_bands": bands})
    return {**metrics, "bands": bands}


def _recipe_option(config: dict) -> str:
    """``--config`` naming the shipped recipe file (``configs/pretrain/``) that ``config`` is, as
    trained from scratch (whatever artery detector it kept); nothing for the default recipe."""

    def scratch(c: dict) -> dict:
        given = {k: v for k, v in c.items() if k in PretrainConfig.model_fields and v is not None}
        return PretrainConfig.from_dict(given).model_dump() | {"artery_detector_from": None}

    if scratch(config) == scratch({}):
        return ""
    for path in sorted(RECIPES_DIR.glob("*.json")):
        if scratch(PretrainConfig.from_file(path).model_dump()) == scratch(config):
            return f" --config ultradp/train/configs/pretrain/{path.name}"
    return " --config FILE (a file holding the recipe under Data and Training)"


def write_model_card(weights: Path, m: dict) -> Path:
    """``<weights>.md``: what the network is, what it was trained on, how, and how well it does."""
    c, e, v, b = m["config"], m["unseen_metrics"], m["validation_metrics"], m["bifurcation"]
    tf, ef, bf = c["train_frames"], c["eval_frames"], c["bifurcation_frames"]
    kept = m.get("artery_detector")
    stage1 = (
        f"- Stage 1, the trunk and the artery heads: taken bit for bit from {kept['from']} (sha256 "
        f"{kept['file_sha256'][:12]}…, trained {kept['trained_at']} at commit `{kept['commit']}`), so the policies "
        "trained on that trunk stay valid. Its training:"
        if kept
        else "- Stage 1, the trunk and the artery heads, end to end:"
    )
    s1 = kept["config"] if kept else c
    shipped = f"ultradp/models/weights/{weights.name}"
    evaluate = "ultradp pretrain --evaluate" + ("" if weights.name == SHIPPED_WEIGHTS.name else f" --weights {shipped}")
    recipe = _recipe_option(c)
    lines = [
        "# Landmark network — model card",
        "",
        "Detects the common carotid artery (CCA) in a transverse B-mode frame and regresses the image column of "
        "its centre; says whether the frame shows the carotid bifurcation (two separate arterial lumens) and "
        "regresses the image plane's signed distance to it along the CCA (`ultradp.models.landmark`). Used by "
        "UltraDP's guidance and stop, BC's stop, the evaluation's landmark distance to centre, and as UltraDP's "
        "frozen ultrasound encoder. Simulated frames only: it has never seen a real ultrasound image.",
        "",
        "## Network",
        f"- ResNet-18 topology, base width {c['net']['width']} (ResNet-18 proper: 64), GroupNorm; two pairs of heads "
        "on the flattened 1×1-reduced feature map: artery (presence, column) and bifurcation (in view, offset "
        f"within ±15 mm); {m['parameters']:,} parameters, stored in fp16.",
        f"- Input: {c['net']['image_height_px']}×{c['net']['image_width_px']} uint8 frames scaled to [0, 1].",
        f"- Artery detector sha256 (trunk and artery heads, what a policy reads): `{m['artery_detector_sha256']}`.",
        "",
        "## Data (the simulator's ground truth; `ultradp.train.landmark_frames`)",
        f"- Training: {m['train_frames']} frames, {tf['subjects']} subjects of the `{tf['population']}` population "
        f"× {tf['per_subject']} (seed {tf['seed']})"
        + "".join(
            f", and {x['subjects']} × {x['per_subject']} of `{x['population']}` (seed {x['seed']}"
            + (", near the bifurcation)" if x["mix"] == "bifurcation" else ")")
            for x in c.get("extra_train_frames", [])
        )
        + f"; CCA visible in {m['train_present_fraction']:.1%}.",
        f"- The bifurcation heads' extra frames: {bf['subjects']} subjects of `{bf['population']}` × "
        f"{bf['per_subject']} (seed {bf['seed']}) within ±25 mm of the bifurcation along the CCA, both sides; over "
        f"these and the training frames, the bifurcation in view in {b['bifurcation_fraction']:.1%}.",
        f"- Evaluation: {e['frames']} frames, {e['subjects']} subjects of the `{ef['population']}` population "
        f"× {ef['per_subject']} (seed {ef['seed']}), never trained on; CCA visible in {e['present_fraction']:.1%}; "
        f"and {e['near_frames']} frames of the same population near the bifurcation (seed "
        f"{c['eval_bifurcation_frames']['seed']}), the bifurcation in view in {e['near_bifurcation_fraction']:.1%}.",
        f"- Validation (the recipe is chosen here only): {v['frames']} frames of the "
        f"`{c['validation_frames']['population']}` population; presence accuracy {v['presence_accuracy']:.2%}, "
        f"column MAE {v['x_mae_px']:.2f} px; near the bifurcation ({v['near_frames']} frames) bifurcation accuracy "
        f"{v['near_bifurcation_accuracy']:.2%}, offset MAE {v['near_bifurcation_offset_mae_mm']:.2f} mm.",
        "- Mix: 55 % on the artery, 30 % beside it (IJV, thyroid, trachea, muscle), 15 % poor contact (lifted, "
        "light touch, rolled).",
        "",
        "## Training",
        stage1,
        f"  {s1['epochs']} epochs, batch {s1['batch_size']}, AdamW lr {s1['lr']} (warm-up {s1['warmup_steps']} "
        f"steps, cosine), weight decay {s1['weight_decay']}, flips and gain jitter, seed {s1['seed']}; "
        f"{m['train_wall_s'] / 60:.1f} min. Loss by epoch: "
        + ", ".join(f"{h['loss']:.3f}" for h in m["history"])
        + ".",
        f"- Stage 2, the bifurcation heads on the frozen trunk: feature maps of {b['frames']} frames × "
        f"{c['augment_copies']} copies (the first as it is, the others flipped and jittered) cached in "
        f"{b['feature_cache_s'] / 60:.1f} min; {c['bifurcation_epochs']} epochs, AdamW lr {c['bifurcation_lr']}, "
        f"{b['train_wall_s'] / 60:.1f} min. Loss by epoch: "
        + ", ".join(f"{h['loss']:.3f}" for h in b["history"][:: max(1, len(b["history"]) // 12)])
        + f" … {b['history'][-1]['loss']:.3f}.",
        f"- {m['threads']} CPU threads (torch {m['torch']}); trained {m['trained_at']} at commit `{m['commit']}`.",
        f"- Reproduce, both stages: `ultradp pretrain{recipe} --weights {shipped} --overwrite`"
        + (
            "; stage 2 alone, on the artery detector kept here: `ultradp pretrain --artery-detector-from FILE "
            f"--weights {shipped} --overwrite`, FILE being {kept['from']}."
            if kept
            else "."
        ),
        "",
        f"## Metrics on unseen subjects (`{evaluate}`)",
        "",
        "| metric | scan-mix frames | frames near the bifurcation | goal |",
        "|---|---|---|---|",
        f"| presence accuracy | {e['presence_accuracy']:.2%} | | ≥ 97 % |",
        f"| ROC AUC | {e['roc_auc']:.4f} | | |",
        f"| column MAE | {e['x_mae_px']:.2f} px ({e['x_mae_mm']:.2f} mm) | | ≤ 3 px |",
        f"| column error p95 | {e['x_p95_px']:.2f} px | | |",
        f"| accuracy on / beside / poor-contact frames | {e['accuracy_on']:.2%} / {e['accuracy_beside']:.2%} / "
        f"{e['accuracy_poor']:.2%} | | |",
        f"| bifurcation accuracy | {e['bifurcation_accuracy']:.2%} | {e['near_bifurcation_accuracy']:.2%} | ≥ 97 % |",
        f"| bifurcation balanced accuracy | {e['bifurcation_balanced_accuracy']:.2%} | "
        f"{e['near_bifurcation_balanced_accuracy']:.2%} | |",
        f"| bifurcation ROC AUC | {e['bifurcation_roc_auc']:.4f} | {e['near_bifurcation_roc_auc']:.4f} | |",
        f"| offset MAE (clipped to ±15 mm) | {e['bifurcation_offset_mae_mm']:.2f} mm | "
        f"{e['near_bifurcation_offset_mae_mm']:.2f} mm | |",
        "",
        *(bands_section(m["unseen_bands"], evaluate) if "unseen_bands" in m else []),
        "## Limits",
        '- "Present" has sharp edges by definition: the CCA centre inside the image, at most 10 mm past the '
        "bifurcation, its element coupling ≥ 0.5. The errors seen on validation frames sit at those edges: one "
        "branch alone above the bifurcation region (an ICA looks like a small CCA) called present, a CCA centred "
        "just inside or outside the image's edge, an artery under partly coupled elements.",
        '- "Bifurcation in view" is two separate arterial lumens in the tissue map under coupled elements; the '
        "lumens part gradually, so frames within a few millimetres of the parting are the ambiguous ones. The "
        "offset is regressed from one frame: below the bulb the CCA looks alike at −15 mm and at −40 mm, so the "
        'head reads "well below" there, not a distance.',
        "- Simulated anatomy and speckle only; no real probe, no pathology (plaque, stenosis).",
        "",
    ]
    path = weights.with_suffix(".md")
    path.write_text("\n".join(lines))
    return path
