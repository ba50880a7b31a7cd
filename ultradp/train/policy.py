"""``ultradp train``: UltraDP, its ablations and BC, trained on the demonstration store.

One named recipe per variant (``ultradp/train/configs/<name>.json``, a :class:`TrainConfig`).
The run folder holds ``state.pt`` (everything needed to resume: weights, EMA, optimiser,
learning-rate schedule, epoch, random states; a resumed run may change only ``epochs`` and
``max_minutes``, and its cosine schedule follows the new length), ``policy.pt`` (the exported checkpoint: EMA
weights in fp16, the recipe, the store's normalisation, the landmark weights' hash),
``log.jsonl`` (one line per epoch) and TensorBoard logs under ``tb/``.

Training follows Diffusion Policy (docs/policy.md) where it can on 2 CPU cores: AdamW (betas 0.95,
0.999), linear warm-up then cosine decay, an EMA of the weights (power 0.75, at most 0.9999)
that is what gets validated and exported, episodes split into training and validation (by
episode, seeded), the paper's pose augmentation; ``approach_weight`` draws the samples of the in-air
approach that often (decision 52). The ultrasound trunk is the frozen landmark
trunk, so its feature maps are computed once per stored frame and cached beside the store
(``features/us-<weights hash>-<rows>.npy``). The wrist RGB-D trunk is trained at ``rgbd_px``, or
(``net.freeze_rgbd``, decision 59) is the pretrained one of ``rgbd_trunk`` kept frozen, its maps
cached for the centred crop and ``rgbd_crops`` random ones per frame (``features/rgbd-….npy``):
with every encoder cached an epoch costs the U-Net and the heads alone. ``snapshot_epochs``
export the EMA weights at those epochs too (``policy-e<epoch>.pt``), for the closed-loop
validation along training (``ultradp ship --along-training``).

Under ``torchrun`` (``WORLD_SIZE`` > 1) the same loop trains with DistributedDataParallel
(gloo on CPUs, NCCL on GPUs): each process takes its share of every epoch's batches and the
gradients are averaged, so every process holds the same weights.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from torch.utils.data import DataLoader, DistributedSampler

from ultradp.data.store import ReplayBuffer
from ultradp.data.training import (
    DemonstrationDataset,
    WeightedEpochSampler,
    masked_rgbd,
    passed_episodes,
    split_episodes,
)
from ultradp.documents import file_sha256
from ultradp.models.checkpoints import write_checkpoint
from ultradp.models.encoders import crop_side
from ultradp.models.landmark import artery_detector_sha256, frames_tensor, load_checkpoint
from ultradp.models.policy_net import PolicyNet, ddpm_scheduler
from ultradp.models.recipe import TrainConfig
from ultradp.models.wrist import WRIST_WEIGHTS, load_wrist_trunk
from ultradp.policies.checkpoint import (
    amend_policy_checkpoint,
    build_net,
    export_policy,
    inherit_inference,
    landmark_path,
    read_policy_checkpoint,
    write_policy_card,
)
from ultradp.policies.learned import calibrate_guidance
from ultradp.sim.population import subject_set
from ultradp.train.pretrain import provenance

CONFIGS_DIR = Path(__file__).parent / "configs"


def load_train_config(name_or_path: str) -> TrainConfig:
    """A shipped recipe by name (``ultradp``, ``bc``, ``ultradp-no-wrench`` …) or a JSON file."""
    path = Path(name_or_path)
    if not path.suffix:  # a name, even where a folder of that name exists here
        path = CONFIGS_DIR / f"{name_or_path}.json"
        if not path.is_file():
            names = ", ".join(sorted(p.stem for p in CONFIGS_DIR.glob("*.json")))
            raise KeyError(f"unknown training config {name_or_path!r}; shipped: {names}")
    return TrainConfig.from_file(path)


@torch.inference_mode()
def cache_us_features(store_path: Path, landmark_weights: Path, batch: int = 256) -> np.ndarray:
    """The frozen trunk's feature maps of every stored B-mode frame (fp16, memory-mapped),
    computed once and kept in ``<dataset>/features/``."""
    store = ReplayBuffer.open(store_path)
    net, _ = load_checkpoint(landmark_weights)
    digest = artery_detector_sha256(net)[:12]  # the trunk's: the bifurcation heads change no feature
    path = store_path.parent / "features" / f"us-{digest}-{store.n_rows}.npy"
    if path.is_file():
        return np.load(path, mmap_mode="r")
    cfg = net.config
    shape = (store.n_rows, net.trunk.out_channels, cfg.image_height_px // 32, cfg.image_width_px // 32)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial.npy")
    out = np.lib.format.open_memmap(partial, mode="w+", dtype=np.float16, shape=shape)
    us = store.array("us")
    for start in range(0, store.n_rows, batch):
        frames = frames_tensor(us[start : start + batch])
        out[start : start + len(frames)] = net.features(frames).numpy().astype(np.float16)
    out.flush()
    del out
    partial.rename(path)
    return np.load(path, mmap_mode="r")


CROP_SEED = 0xC209  # the cached random crops' corners: the same for every run on a store


@torch.inference_mode()
def cache_rgbd_features(
    store_path: Path, net: PolicyNet, crops: int, trunk_digest: str, batch: int = 256
) -> np.ndarray:
    """The frozen wrist trunk's maps of every stored frame, (rows, 1 + ``crops``, C, h, w) fp16:
    the centred crop first (what inference sees), then ``crops`` crops at seeded random corners;
    computed once and kept in ``<dataset>/features/``."""
    store = ReplayBuffer.open(store_path)
    encoder, c = net.encoder, net.config
    side_px = store.attrs["keys"]["rgb"]["shape"][0]
    name = f"rgbd-{trunk_digest[:12]}-{c.rgbd_px}px-crop{c.rgbd_crop:g}-x{crops}-{store.n_rows}.npy"
    path = store_path.parent / "features" / name
    if path.is_file():
        return np.load(path, mmap_mode="r")
    probe = encoder.rgbd_features(torch.zeros(1, 4, side_px, side_px))
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial.npy")
    out = np.lib.format.open_memmap(
        partial, mode="w+", dtype=np.float16, shape=(store.n_rows, 1 + crops, *probe.shape[1:])
    )
    room = side_px - crop_side(side_px, c.rgbd_crop)
    corners = np.random.default_rng(CROP_SEED).integers(0, room + 1, size=(store.n_rows, crops, 2))
    rgb, depth = store.array("rgb"), store.array("depth")
    for start in range(0, store.n_rows, batch):
        images = torch.from_numpy(masked_rgbd(rgb[start : start + batch], depth[start : start + batch]))
        out[start : start + len(images), 0] = encoder.rgbd_features(images).numpy()
        for k in range(crops):
            inputs = torch.cat(
                [encoder.rgbd_input(images[i : i + 1], tuple(corners[start + i, k])) for i in range(len(images))]
            )
            out[start : start + len(images), 1 + k] = encoder.rgbd_trunk(inputs).numpy()
    out.flush()
    del out
    partial.rename(path)
    return np.load(path, mmap_mode="r")


def load_rgbd_trunk(net: PolicyNet, config: TrainConfig) -> str:
    """Put the recipe's pretrained wrist trunk into ``net`` (``net.freeze_rgbd``); its sha256."""
    trunk, document = load_wrist_trunk(Path(config.rgbd_trunk) if config.rgbd_trunk else WRIST_WEIGHTS)
    if document["width"] != config.net.rgbd_width:
        raise ValueError(f"net.rgbd_width = {config.net.rgbd_width}, the wrist trunk's is {document['width']}")
    net.encoder.rgbd_trunk.load_state_dict(trunk.state_dict())
    return document["sha256"]


def _distributed() -> tuple[int, int]:
    """(rank, world size), starting the process group under ``torchrun``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _loader(
    data: DemonstrationDataset, config: TrainConfig, shuffle: bool, rank: int, world: int, seed: int
) -> DataLoader:
    if shuffle and config.approach_weight != 1.0:
        sampler = WeightedEpochSampler(np.where(data.approach, config.approach_weight, 1.0), rank, world, seed)
    else:
        sampler = DistributedSampler(data, world, rank, shuffle=shuffle, seed=seed) if world > 1 else None
    generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        data,
        batch_size=config.batch_size,
        shuffle=shuffle and sampler is None,
        sampler=sampler,
        num_workers=config.workers,
        generator=generator,
        drop_last=shuffle,
        persistent_workers=config.workers > 0,
    )


def train(config: TrainConfig, run_dir: Path, resume: bool = False, log=print, progress: bool = False) -> dict:
    """Train (or resume) the recipe into ``run_dir``; returns the epochs done, the history, the
    trained network (``net``, its last weights) and, on rank 0, the exported ``checkpoint``."""
    rank, world = _distributed()
    torch.manual_seed(config.seed + rank)
    store_path = Path(config.dataset)
    store = ReplayBuffer.open(store_path)
    features = None
    if config.net.use_us and config.net.freeze_us:
        features = cache_us_features(store_path, landmark_path(config)) if rank == 0 else None
        if world > 1:
            dist.barrier()
            features = features if features is not None else cache_us_features(store_path, landmark_path(config))
    net = build_net(config)
    rgbd_features, rgbd_digest = None, None
    if config.net.use_rgbd and config.net.freeze_rgbd:
        rgbd_digest = load_rgbd_trunk(net, config)
        if rank == 0:
            rgbd_features = cache_rgbd_features(store_path, net, config.rgbd_crops, rgbd_digest)
        if world > 1:
            dist.barrier()
            if rgbd_features is None:
                rgbd_features = cache_rgbd_features(store_path, net, config.rgbd_crops, rgbd_digest)
    train_eps, val_eps = split_episodes(store.n_episodes, config.validation_fraction, config.seed)
    if config.demonstrations == "passed":
        train_eps, val_eps = passed_episodes(store, train_eps), passed_episodes(store, val_eps)
        if not train_eps:
            raise ValueError(f"no demonstration in {store_path} passed the judge; train with demonstrations='all'")
    n = config.net
    shapes = {"us": (128, 128)} if n.use_us and not n.freeze_us else {}
    train_data = DemonstrationDataset(
        store_path,
        n.n_obs,
        n.horizon,
        train_eps,
        config.augment,
        shapes,
        features,
        config.lapse_mask_s,
        config.force_label,
        rgbd_features,
    )
    val_data = None
    if val_eps:
        val_data = DemonstrationDataset(
            store_path,
            n.n_obs,
            n.horizon,
            val_eps,
            False,
            shapes,
            features,
            config.lapse_mask_s,
            config.force_label,
            rgbd_features,
        )
    model = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    trainable = [p for p in net.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(trainable, lr=config.lr, betas=(0.95, 0.999), weight_decay=config.weight_decay)
    loader = _loader(train_data, config, True, rank, world, config.seed)
    total = config.epochs * len(loader)
    lr_schedule = get_cosine_schedule_with_warmup(optimiser, config.warmup_steps, total)
    ema = EMAModel(trainable, decay=config.ema_max, power=config.ema_power, use_ema_warmup=True)
    scheduler = ddpm_scheduler(n) if n.kind == "diffusion" else None
    generator = torch.Generator().manual_seed(config.seed * 1000 + rank)
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path, epoch, history, wall_before = run_dir / "state.pt", 0, [], 0.0
    if resume and state_path.is_file():
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        if _recipe(state["config"]) != _recipe(config.model_dump(mode="json")):
            raise ValueError(f"{state_path} was trained with another recipe; start a new run folder")
        net.load_state_dict(state["net"])
        optimiser.load_state_dict(state["optimiser"])
        lr_schedule.load_state_dict(state["lr_schedule"])
        ema.load_state_dict(state["ema"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        epoch, history, wall_before = state["epoch"], state["history"], state["wall_s"]
    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"))

    def export(path: Path) -> Path:
        """The EMA weights now, with the run so far, as a checkpoint at ``path``."""
        run = {
            "history": history,
            "train_episodes": train_eps,
            "validation_episodes": val_eps,
            "world_size": world,
            "rgbd_trunk_sha256": rgbd_digest,
        }
        return _export(net, ema, trainable, config, train_data, val_data, path, run)

    t0 = time.perf_counter()
    step = epoch * len(loader)
    while epoch < config.epochs and wall_before + time.perf_counter() - t0 < config.max_minutes * 60:
        if hasattr(loader.sampler, "set_epoch"):  # a distributed or weighted draw
            loader.sampler.set_epoch(epoch)
        net.train()
        losses = []
        bar = None
        if progress and rank == 0:
            from tqdm import tqdm

            bar = tqdm(total=len(loader), desc=f"epoch {epoch + 1}/{config.epochs}", leave=False)
        for batch in loader:
            loss = model(batch, scheduler, generator)  # through DDP's forward where distributed
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            lr_schedule.step()
            ema.step(trainable)
            losses.append(loss.item())
            step += 1
            if writer and step % 20 == 0:
                writer.add_scalar("loss/train", losses[-1], step)
                writer.add_scalar("lr", lr_schedule.get_last_lr()[0], step)
            if bar:
                bar.update()
        if bar:
            bar.close()
        epoch += 1
        record = {
            "epoch": epoch,
            "step": step,
            "train_loss": float(np.mean(losses)),
            "wall_s": wall_before + time.perf_counter() - t0,
        }
        if rank == 0:
            if val_data is not None:
                record["val_loss"] = validation_loss(net, ema, trainable, val_data, config, scheduler)
                writer.add_scalar("loss/val", record["val_loss"], step)
            history.append(record)
            log(json.dumps(record))
            (run_dir / "log.jsonl").open("a").write(json.dumps(record) + "\n")
            torch.save(
                {
                    "config": config.model_dump(mode="json"),
                    "net": net.state_dict(),
                    "optimiser": optimiser.state_dict(),
                    "lr_schedule": lr_schedule.state_dict(),
                    "ema": ema.state_dict(),
                    "generator": generator.get_state(),
                    "torch_rng": torch.get_rng_state(),
                    "epoch": epoch,
                    "history": history,
                    "wall_s": record["wall_s"],
                },
                state_path.with_suffix(".tmp"),
            )
            state_path.with_suffix(".tmp").rename(state_path)
            if epoch in config.snapshot_epochs and epoch < config.epochs:
                export(run_dir / f"policy-e{epoch:03d}.pt")
    result = {"epochs": epoch, "history": history, "net": net}
    if rank == 0:
        export(run_dir / "policy.pt")
        writer.close()
        result["checkpoint"] = str(run_dir / "policy.pt")
    if world > 1:
        dist.barrier()
    return result


def _export(
    net: PolicyNet,
    ema: EMAModel,
    trainable,
    config: TrainConfig,
    train_data: DemonstrationDataset,
    val_data: DemonstrationDataset | None,
    path: Path,
    run: dict,
) -> Path:
    """The EMA weights as a calibrated checkpoint with its model card (``run``: the history so
    far, the episode split, the world size, the wrist trunk's hash)."""
    with ema_weights(ema, trainable):
        metadata = {**provenance(net), "train_rows": len(train_data), **run}
        export_policy(net, config, train_data.statistics, path, metadata)
    if config.net.kind == "diffusion":  # the calibration amends the checkpoint and writes its card
        calibration = val_data if val_data is not None else train_data
        picks = np.linspace(0, len(calibration) - 1, min(8, len(calibration))).astype(int)
        calibrate_guidance(path, [calibration[int(i)] for i in picks])
    else:
        write_policy_card(path)
    return path


def along_training(run_dir: Path, evaluation: Path, settings: str | None = None) -> list[dict]:
    """The closed-loop figures of a run's checkpoints (``policy-e<epoch>.pt`` and ``policy.pt``)
    in an evaluation folder (``ultradp eval --policy runs/…/policy-e025.pt …``), by epoch; a
    trial counts for a checkpoint when it names the checkpoint's sha256 (and, with ``settings``,
    when its spec's settings are those: ``kappa=1.0,stop_frames=4``)."""
    from ultradp.eval.harness import summarise

    trials = [json.loads(line) for line in (evaluation / "trials.jsonl").read_text().splitlines() if line]
    rows = []
    for checkpoint in sorted(run_dir.glob("policy*.pt")):
        digest = file_sha256(checkpoint)
        mine = [
            t
            for t in trials
            if t.get("checkpoint_sha256") == digest and (settings is None or t["policy"].partition(":")[2] == settings)
        ]
        if not mine:
            continue
        figures = next(iter(summarise(mine)["policies"].values()))
        last = read_policy_checkpoint(checkpoint)["metadata"]["history"][-1]
        rows.append(
            {
                "checkpoint": checkpoint.name,
                "epoch": last["epoch"],
                "step": last["step"],
                "val_loss": last.get("val_loss"),
                "policy": mine[0]["policy"],
                "subjects": sorted({t["subject"] for t in mine}),
                "start": mine[0].get("start", "blind"),
                **{
                    k: figures[k]
                    for k in ("n_trials", "success_rate", "ci95", "outcomes", "clear_and_centred", "stop_offset_sd_mm")
                },
            }
        )
    if not rows:
        raise ValueError(f"no trial in {evaluation} ran a checkpoint of {run_dir}")
    return sorted(rows, key=lambda r: r["epoch"])


def ship_checkpoint(
    run_checkpoint: Path, weights_dir: Path, inference_from: Path | None = None, evaluation: Path | None = None
) -> Path:
    """Copy a run's exported checkpoint to ``weights_dir/<recipe name>.pt`` with its model card;
    a snapshot (``policy-e025.pt``) takes the whole run's history along (``metadata.run_history``).
    ``inference_from``: a shipped checkpoint whose validated inference settings (and their
    tuning record) it takes over — an ablation runs as the model it ablates, nothing else changed.
    ``evaluation``: a folder of closed-loop trials of the run's checkpoints, kept as the
    validation along training (:func:`along_training`)."""
    document = read_policy_checkpoint(run_checkpoint)
    last = run_checkpoint.with_name("policy.pt")
    if run_checkpoint.name != last.name and last.is_file():  # a snapshot: the card shows the whole run beside it
        document["metadata"]["run_history"] = read_policy_checkpoint(last)["metadata"]["history"]
    if evaluation is not None:
        document["metadata"]["along_training"] = along_training(run_checkpoint.parent, evaluation)
    if inference_from is not None:
        inherit_inference(document, inference_from)
    target = write_checkpoint(weights_dir / f"{document['config']['name']}.pt", document)
    write_policy_card(target)
    return target


def _scans_generated(store: Path) -> int | None:
    """How many demonstrations the dataset's generator ran (its ``dataset.json``), passed or not;
    None where the dataset is not on this machine."""
    manifest = store.parent / "dataset.json"
    if not manifest.is_file():
        return None
    generated = json.loads(manifest.read_text())
    return generated["scans_per_subject"] * len(subject_set(generated["set"]))


def record_data_scaling(shipped: Path, run_dir: Path, evaluation: Path, settings: str) -> list[dict]:
    """Put into the shipped checkpoint's card (``metadata.data_scaling``) the validation of
    another recipe's run (more data, the same protocol: its checkpoints' trials in ``evaluation``
    run with ``settings``), beside the shipped run's own validation along training at those
    settings; the rows, the shipped run's first."""
    document = read_policy_checkpoint(shipped)
    own = [r for r in document["metadata"].get("along_training", []) if r["policy"].partition(":")[2] == settings]
    if not own:
        raise ValueError(f"{shipped.name} has no validation along training run as {settings!r}")
    other = along_training(run_dir, evaluation, settings)
    recipe = read_policy_checkpoint(next(run_dir.glob("policy*.pt")))

    def described(rows: list[dict], document: dict) -> list[dict]:
        m = document["metadata"]
        data = {
            "recipe": document["config"]["name"],
            "dataset": document["config"]["dataset"],
            "episodes": len(m.get("train_episodes", [])) + len(m.get("validation_episodes", [])),
            "scans": _scans_generated(Path(document["config"]["dataset"])),
        }
        return [{**data, **r} for r in rows]

    rows = described(own, document) + described(other, recipe)
    amend_policy_checkpoint(shipped, lambda d: d["metadata"].__setitem__("data_scaling", rows))
    return rows


RUN_LENGTH_FIELDS = ("epochs", "max_minutes")  # a resumed run may be extended; the cosine schedule follows


def _recipe(config: dict) -> dict:
    """A config without its run-length fields: what must match for a run to be resumed."""
    return {k: v for k, v in config.items() if k not in RUN_LENGTH_FIELDS}


class ema_weights:
    """Context: the EMA weights in place of the trained ones, restored on exit."""

    def __init__(self, ema: EMAModel, parameters: list[torch.nn.Parameter]):
        self.ema, self.parameters = ema, parameters

    def __enter__(self):
        self.ema.store(self.parameters)
        self.ema.copy_to(self.parameters)

    def __exit__(self, *exc):
        self.ema.restore(self.parameters)


@torch.no_grad()
def validation_loss(
    net: PolicyNet, ema: EMAModel, trainable, data: DemonstrationDataset, config: TrainConfig, scheduler
) -> float:
    """The EMA network's loss on held-out episodes (fixed noise and batches, so epochs compare)."""
    loader = DataLoader(
        data, batch_size=config.batch_size, shuffle=True, num_workers=0, generator=torch.Generator().manual_seed(12345)
    )
    generator = torch.Generator().manual_seed(54321)
    net.eval()
    losses = []
    with ema_weights(ema, trainable):
        for k, batch in enumerate(loader):
            if k >= config.validation_batches:
                break
            losses.append(net(batch, scheduler, generator).item())
    net.train()
    return float(np.mean(losses))
