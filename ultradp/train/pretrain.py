"""``ultradp pretrain``: train the landmark network on labelled frames; ``--evaluate`` measures it.

Training frames come from subjects of the training population (indices from 0; the 21 named
training subjects are its first 21), validation frames from the validation population (the
only frames a recipe may be chosen on), evaluation frames from the unseen population, so no
evaluated subject was seen. The schedule is fixed in :class:`PretrainConfig` (no checkpoint is
chosen on evaluation frames): AdamW, linear warm-up then cosine decay, random horizontal flips
(the column mirrored) and gain/contrast jitter. Loss: binary cross-entropy on presence plus a
Huber loss (δ = 1 px) on the column of frames that show the CCA, in pixels / 8.

Metrics (:func:`evaluate`): presence accuracy at probability 0.5, ROC AUC of the presence
probability, and the mean absolute column error (px at the frame's width) over frames that show
the CCA, whatever the presence head says.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import subprocess
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from pydantic import Field
from scipy.stats import rankdata
from torch import Tensor, nn

import ultradp
from ultradp.documents import StrictModel, bounded
from ultradp.models.landmark import (
    LandmarkConfig,
    LandmarkNet,
    frames_tensor,
    load_checkpoint,
    save_checkpoint,
    stored_precision,
)
from ultradp.robot_description import TOOL
from ultradp.train.landmark_frames import FrameSet, generate_frames, open_frames

FRAMES_DIR = Path("data/landmark")


class FrameSetConfig(StrictModel):
    population: str
    first: Annotated[int, Field(ge=0)] = 0
    subjects: Annotated[int, bounded(1, 10000, "subjects", "how many subjects")]
    per_subject: Annotated[int, bounded(1, 10000, "frames", "frames per subject")]
    seed: Annotated[int, Field(ge=0)]

    def frame_set(self, size_px: int) -> FrameSet:
        return FrameSet(self.population, self.first, self.subjects, self.per_subject, self.seed, size_px)


class PretrainConfig(StrictModel):
    """The whole recipe of the shipped landmark network."""

    net: LandmarkConfig = LandmarkConfig()
    train_frames: FrameSetConfig = FrameSetConfig(population="train", subjects=100, per_subject=60, seed=1)
    validation_frames: FrameSetConfig = FrameSetConfig(population="validation", subjects=20, per_subject=50, seed=3)
    eval_frames: FrameSetConfig = FrameSetConfig(population="unseen", subjects=40, per_subject=50, seed=2)
    epochs: Annotated[int, bounded(1, 1000, "epochs", "passes over the training frames")] = 24
    batch_size: Annotated[int, bounded(1, 4096, "frames", "batch size")] = 64
    lr: Annotated[float, bounded(1e-6, 1.0, "", "peak learning rate")] = 2e-3
    weight_decay: Annotated[float, bounded(0.0, 1.0, "", "AdamW weight decay")] = 1e-4
    warmup_steps: Annotated[int, bounded(0, 100000, "steps", "linear warm-up")] = 100
    column_weight: Annotated[float, bounded(0.0, 100.0, "", "weight of the column loss (px / 8)")] = 1.0
    seed: Annotated[int, Field(ge=0)] = 0


def frames_path(frame_set: FrameSet) -> Path:
    key = json.dumps(frame_set.__dict__, sort_keys=True)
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


def train(config: PretrainConfig, workers: int = 2, log=print) -> tuple[LandmarkNet, dict]:
    """Train the landmark network; returns it with the run's record (data, losses, wall time)."""
    torch.manual_seed(config.seed)
    size = config.net.image_width_px
    t0 = time.perf_counter()
    data = load_frames(config.train_frames, size, workers)
    frames_s = time.perf_counter() - t0
    images = frames_tensor(data["image"])
    present = torch.from_numpy(data["present"])
    columns = torch.from_numpy(np.nan_to_num(data["column"], nan=0.0))
    net = LandmarkNet(config.net)
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = len(images) // config.batch_size
    total = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda s: _lr_factor(s, config.warmup_steps, total))
    generator = torch.Generator().manual_seed(config.seed)
    bce, huber = nn.BCEWithLogitsLoss(), nn.HuberLoss(delta=1.0, reduction="sum")
    history = []
    t1 = time.perf_counter()
    net.train()
    for epoch in range(config.epochs):
        order = torch.randperm(len(images), generator=generator)
        losses = []
        for k in range(steps_per_epoch):
            batch = order[k * config.batch_size : (k + 1) * config.batch_size]
            x, col = _augment(images[batch], columns[batch], generator)
            logit, fraction = net(x)
            target = present[batch]
            loss = bce(logit, target.float())
            if target.any():
                pixels = fraction[target] * (size - 1)
                loss = loss + config.column_weight * huber(pixels, col[target]) / 8.0 / target.sum()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            scheduler.step()
            losses.append(loss.item())
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "wall_s": time.perf_counter() - t1})
        log(json.dumps(history[-1]))
    net.eval()
    record = {
        "train_frames": len(images),
        "train_present_fraction": float(present.float().mean()),
        "frame_generation_s": frames_s,
        "train_wall_s": time.perf_counter() - t1,
        "history": history,
    }
    return net, record


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (the Mann–Whitney statistic, ties counted half)."""
    labels = labels.astype(bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


@torch.inference_mode()
def predict(net: LandmarkNet, images: np.ndarray, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Presence probabilities and columns (px) of uint8 frames."""
    probabilities, columns = [], []
    for k in range(0, len(images), batch):
        logit, fraction = net(frames_tensor(images[k : k + batch]))
        probabilities.append(torch.sigmoid(logit).numpy())
        columns.append(fraction.numpy() * (images.shape[-1] - 1))
    return np.concatenate(probabilities), np.concatenate(columns)


def evaluate(net: LandmarkNet, data: dict[str, np.ndarray]) -> dict:
    """The metrics of the module docstring, overall and per kind of frame."""
    probability, column = predict(net, data["image"])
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
    return metrics


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).parent)  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=Path(__file__).parent).stdout.strip()  # fmt: skip
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def pretrain(config: PretrainConfig, weights: Path, workers: int = 2, overwrite: bool = False, log=print) -> dict:
    """Train, save the checkpoint (fp16) and its model card, evaluate on unseen frames."""
    if weights.exists() and not overwrite:
        raise FileExistsError(f"{weights} already exists; pass --overwrite to replace it")
    net, record = train(config, workers, log)
    net.load_state_dict(stored_precision(net.state_dict()))  # measure the network as it ships
    size = config.net.image_width_px
    record["validation_metrics"] = evaluate(net, load_frames(config.validation_frames, size, workers))
    log(json.dumps({"validation": record["validation_metrics"]}))
    metrics = evaluate(net, load_frames(config.eval_frames, size, workers))
    metadata = {
        "config": config.model_dump(),
        "commit": git_commit(),
        "ultradp": ultradp.__version__,
        "torch": str(torch.__version__),
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parameters": sum(p.numel() for p in net.parameters()),
        **record,
        "unseen_metrics": metrics,
    }
    save_checkpoint(net, weights, metadata)
    write_model_card(weights, metadata)
    return metrics


def evaluate_checkpoint(weights: Path, config: PretrainConfig | None = None, workers: int = 2) -> dict:
    """Metrics of a checkpoint on the unseen frames of its own recipe (or of ``config``)."""
    net, metadata = load_checkpoint(weights)
    config = config or PretrainConfig.from_dict(metadata["config"])
    return evaluate(net, load_frames(config.eval_frames, net.config.image_width_px, workers))


def write_model_card(weights: Path, m: dict) -> Path:
    """``<weights>.md``: what the network is, what it was trained on, how, and how well it does."""
    c, e = m["config"], m["unseen_metrics"]
    tf, ef = c["train_frames"], c["eval_frames"]
    lines = [
        "# Landmark network — model card",
        "",
        "Detects the common carotid artery (CCA) in a transverse B-mode frame and regresses the image column of "
        "its centre (`ultradp.models.landmark`). Used by UltraDP's guidance, by the evaluation's landmark distance "
        "to centre, and as the initial weights of UltraDP's ultrasound encoder. Simulated frames only: it has never "
        "seen a real ultrasound image.",
        "",
        "## Network",
        f"- ResNet-18 topology, base width {c['net']['width']} (ResNet-18 proper: 64), GroupNorm; presence and "
        f"column heads on the flattened 1×1-reduced feature map; {m['parameters']:,} parameters, stored in fp16.",
        f"- Input: {c['net']['image_height_px']}×{c['net']['image_width_px']} uint8 frames scaled to [0, 1].",
        "",
        "## Data (the simulator's ground truth; `ultradp.train.landmark_frames`)",
        f"- Training: {m['train_frames']} frames, {tf['subjects']} subjects of the `{tf['population']}` population "
        f"× {tf['per_subject']} (seed {tf['seed']}); CCA visible in {m['train_present_fraction']:.1%}.",
        f"- Evaluation: {e['frames']} frames, {e['subjects']} subjects of the `{ef['population']}` population "
        f"× {ef['per_subject']} (seed {ef['seed']}), never trained on; CCA visible in {e['present_fraction']:.1%}.",
        f"- Validation (the recipe is chosen here only): {m['validation_metrics']['frames']} frames of the "
        f"`{c['validation_frames']['population']}` population; presence accuracy "
        f"{m['validation_metrics']['presence_accuracy']:.2%}, column MAE {m['validation_metrics']['x_mae_px']:.2f} px.",
        "- Mix: 55 % on the artery, 30 % beside it (IJV, thyroid, trachea, muscle), 15 % poor contact (lifted, "
        "light touch, rolled).",
        "",
        "## Training",
        f"- {c['epochs']} epochs, batch {c['batch_size']}, AdamW lr {c['lr']} (warm-up {c['warmup_steps']} steps, "
        f"cosine), weight decay {c['weight_decay']}, flips and gain jitter, seed {c['seed']}.",
        f"- Wall time {m['train_wall_s'] / 60:.1f} min on {m['threads']} CPU threads (torch {m['torch']}), frame "
        f"generation {m['frame_generation_s'] / 60:.1f} min; trained {m['trained_at']} at commit `{m['commit']}`.",
        "- Training loss by epoch: " + ", ".join(f"{h['loss']:.3f}" for h in m["history"]) + ".",
        "- Reproduce: `ultradp pretrain --weights ultradp/models/weights/landmark.pt --overwrite`.",
        "",
        "## Metrics on unseen subjects (`ultradp pretrain --evaluate`)",
        "",
        "| metric | value | goal |",
        "|---|---|---|",
        f"| presence accuracy | {e['presence_accuracy']:.2%} | ≥ 97 % |",
        f"| ROC AUC | {e['roc_auc']:.4f} | |",
        f"| column MAE | {e['x_mae_px']:.2f} px ({e['x_mae_mm']:.2f} mm) | ≤ 3 px |",
        f"| column error p95 | {e['x_p95_px']:.2f} px | |",
        f"| accuracy on / beside / poor-contact frames | {e['accuracy_on']:.2%} / {e['accuracy_beside']:.2%} / "
        f"{e['accuracy_poor']:.2%} | |",
        "",
        "## Limits",
        '- "Present" has sharp edges by definition: the CCA centre inside the image, at most 10 mm past the '
        "bifurcation, its element coupling ≥ 0.5. The errors seen on validation frames sit at those edges: one "
        "branch alone above the bifurcation region (an ICA looks like a small CCA) called present, a CCA centred "
        "just inside or outside the image's edge, an artery under partly coupled elements.",
        "- Simulated anatomy and speckle only; no real probe, no pathology (plaque, stenosis).",
        "",
    ]
    path = weights.with_suffix(".md")
    path.write_text("\n".join(lines))
    return path
