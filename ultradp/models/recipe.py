"""A policy's training recipe (:class:`TrainConfig`): the network and how it was trained.

Every policy checkpoint stores the recipe it was trained with, so the recipe lives below both
the trainer (``ultradp.train.policy``, which runs it) and the checkpoint
(``ultradp.models.policy_checkpoint``, which rebuilds the network from it); the shipped recipes
are ``ultradp/train/configs/<name>.json``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from ultradp.documents import StrictModel, bounded
from ultradp.models.policy_net import PolicyNetConfig


class TrainConfig(StrictModel):
    """A training recipe."""

    name: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]*$")]
    net: PolicyNetConfig = PolicyNetConfig()
    dataset: str = "data/paper/replay.zarr"
    landmark_weights: str | None = None  # None: the shipped landmark network; relative: to the project root
    epochs: Annotated[int, bounded(1, 10000, "epochs", "passes over the training rows")] = 20
    max_minutes: Annotated[float, bounded(0.1, 10000.0, "min", "stop and export after this wall time")] = 170.0
    batch_size: Annotated[int, bounded(1, 4096, "samples", "batch size per process")] = 64
    lr: Annotated[float, bounded(1e-7, 1.0, "", "peak learning rate")] = 5e-4
    weight_decay: Annotated[float, bounded(0.0, 1.0, "", "AdamW weight decay")] = 1e-6
    warmup_steps: Annotated[int, bounded(0, 100000, "steps", "linear warm-up")] = 500
    ema_power: Annotated[float, bounded(0.0, 1.0, "", "EMA warm-up power")] = 0.75
    ema_max: Annotated[float, bounded(0.0, 1.0, "", "EMA decay ceiling")] = 0.9999
    validation_fraction: Annotated[float, bounded(0.0, 0.5, "", "episodes held out for the validation loss")] = 0.1
    validation_batches: Annotated[int, bounded(1, 10000, "batches", "validation batches per epoch")] = 20
    augment: bool = True
    approach_weight: Annotated[float, bounded(1.0, 100.0, "", "draws of an approach sample per contact one")] = 1.0
    # What the loss learns from (docs/policy.md); the defaults are what the checkpoints made before
    # these fields were trained with, the shipped recipes set the current choices.
    force_label: Literal["measured", "commanded"] = "measured"  # the action's F_z
    demonstrations: Literal["passed", "all"] = "all"  # every episode, or those the judge passed
    lapse_mask_s: Annotated[float, bounded(0.0, 5.0, "s", "no loss on actions this long after a logged lapse")] = 0.0
    rgbd_trunk: str | None = None  # with net.freeze_rgbd; None: the shipped wrist trunk (weights/wrist.pt)
    rgbd_crops: Annotated[int, bounded(0, 16, "crops", "random wrist crops cached per frame (frozen trunk)")] = 4
    snapshot_epochs: list[Annotated[int, Field(ge=1)]] = []  # also export the EMA weights after these epochs
    workers: Annotated[int, bounded(0, 64, "processes", "loader workers")] = 2
    seed: Annotated[int, Field(ge=0)] = 0
