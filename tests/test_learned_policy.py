"""UltraDP and BC on a tiny synthetic dataset: training, checkpoints, guidance, ablations, DDP."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic import H, W, synthetic_store

from ultradp.documents import DocumentError
from ultradp.models.landmark import LandmarkConfig, LandmarkNet, save_checkpoint
from ultradp.models.policy_net import PolicyNet, PolicyNetConfig
from ultradp.models.recipe import TrainConfig
from ultradp.policies.checkpoint import CheckpointError, build_net
from ultradp.policies.learned import LearnedPolicy
from ultradp.sim.env import Observation
from ultradp.train.policy import load_train_config, train

TINY_NET = {
    "us_width": 8,
    "us_px": H,
    "rgbd_px": 32,
    "rgbd_width": 8,
    "image_dim": 16,
    "low_dim": 8,
    "down_dims": [16, 32],
    "step_embed_dim": 16,
    "horizon": 8,
    "n_exec": 4,
    "inference_steps": 4,
    "bc_hidden": 64,
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A synthetic store and a tiny landmark network of its image size."""
    root = tmp_path_factory.mktemp("tiny")
    store = synthetic_store(root / "data" / "replay.zarr", lengths=(24, 20, 22))
    torch.manual_seed(0)
    landmark = save_checkpoint(
        LandmarkNet(LandmarkConfig(width=8, image_height_px=H, image_width_px=W)), root / "landmark.pt", {}
    )
    return root, store, landmark


def recipe(tiny, name="tiny", **overrides) -> TrainConfig:
    root, store, landmark = tiny
    net = {**TINY_NET, **overrides.pop("net", {})}
    base = {
        "name": name,
        "net": net,
        "dataset": str(store),
        "landmark_weights": str(landmark),
        "epochs": 2,
        "batch_size": 16,
        "warmup_steps": 5,
        "lr": 1e-3,
        "workers": 0,
        "validation_fraction": 0.34,
    }
    return TrainConfig.from_dict({**base, **overrides})


def observation(t: float, rng: np.random.Generator) -> Observation:
    us = rng.integers(0, 255, (H, W)).astype(np.uint8)
    return Observation(
        t,
        us,
        rng.uniform(0, 1, (H, W, 4)).astype(np.float32),
        np.r_[0.5, 0.0, 0.3, 1, 0, 0, 0, -1, 0],
        np.r_[0, 0, 2.5, 0, 0, 0],
    )


def test_a_tiny_policy_overfits_a_tiny_dataset(tiny):
    """One fixed batch of 16 training samples (for the diffusion loss, fixed noise and diffusion
    steps too), 200 optimiser steps: the loss falls tenfold."""
    from ultradp.data.training import DemonstrationDataset
    from ultradp.models.policy_net import ddpm_scheduler
    from ultradp.train.policy import cache_us_features

    config = recipe(tiny)
    features = cache_us_features(tiny[1], tiny[2])
    data = DemonstrationDataset(tiny[1], 2, 8, us_features=features)
    batch = {k: torch.stack([data[i][k] for i in range(0, 64, 4)]) for k in data[0]}
    for kind, prediction in (("bc", "epsilon"), ("diffusion", "epsilon"), ("diffusion", "sample")):
        torch.manual_seed(0)
        net_config = config.net.model_copy(update={"kind": kind, "prediction": prediction})
        net = build_net(config.model_copy(update={"net": net_config}))
        optimiser = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=3e-3)
        scheduler, losses = ddpm_scheduler(net.config), []
        for _ in range(200):
            loss = net(batch, scheduler, torch.Generator().manual_seed(0))
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        first, last = np.mean(losses[:5]), np.mean(losses[-20:])
        assert last < first / 10, (kind, prediction, first, last)


def test_training_resumes_and_the_checkpoint_acts_identically_after_loading(tiny, tmp_path):
    config = recipe(tiny, epochs=2, approach_weight=3.0)  # the weighted draw: a resumed run draws the same
    first = train(config, tmp_path / "run", log=lambda line: None)
    assert len(first["history"]) == 2 and "val_loss" in first["history"][0]
    other = config.model_copy(update={"lr": 2e-3})
    with pytest.raises(ValueError, match="another recipe"):
        train(other, tmp_path / "run", resume=True, log=lambda line: None)
    (tmp_path / "extended").mkdir()
    (tmp_path / "extended" / "state.pt").write_bytes((tmp_path / "run" / "state.pt").read_bytes())
    extended = train(config.model_copy(update={"epochs": 3}), tmp_path / "extended", resume=True, log=lambda x: None)
    assert [h["epoch"] for h in extended["history"]] == [1, 2, 3]  # a resumed run may be extended
    assert extended["history"][:2] == first["history"]
    rng = np.random.default_rng(0)
    history = [observation(0.1 * k, rng) for k in range(3)]
    a = LearnedPolicy(first["checkpoint"], threads=None)
    b = LearnedPolicy(first["checkpoint"], threads=None)
    a.reset(7), b.reset(7)
    out_a, out_b = a.act(history), b.act(history)
    np.testing.assert_array_equal(out_a.actions, out_b.actions)
    assert out_a.actions.shape == (8, 15) and np.all(np.isfinite(out_a.actions))
    b.reset(8)
    assert not np.array_equal(b.act(history).actions, out_a.actions)  # the seed matters
    with torch.no_grad():
        next(b.net.denoiser.parameters()).fill_(float("nan"))  # a broken network
    refused = b.act(history)
    assert refused.actions is None and not refused.done  # never a NaN chunk: the loop holds
    assert b.last_diagnostics["refused"] == "non-finite chunk"


def test_shipping_an_ablation_takes_over_the_validated_inference_settings(tiny, tmp_path):
    from ultradp.policies.registry import checkpoint_path
    from ultradp.train.policy import ship_checkpoint

    run = train(recipe(tiny, epochs=1), tmp_path / "run", log=lambda line: None)["checkpoint"]
    shipped = torch.load(checkpoint_path("ultradp"), map_location="cpu", weights_only=True)
    (tmp_path / "weights").mkdir()
    target = ship_checkpoint(Path(run), tmp_path / "weights", inference_from=checkpoint_path("ultradp"))
    assert target.name == f"{recipe(tiny).name}.pt" and target.with_suffix(".md").is_file()
    policy = LearnedPolicy(target, threads=None)
    assert shipped["inference"] and all(getattr(policy.inference, k) == v for k, v in shipped["inference"].items())
    assert policy.inherited_settings == tuple(sorted(shipped["inference"]))  # flagged: chosen for other weights
    assert "taken over from `ultradp.pt`" in target.with_suffix(".md").read_text()


def test_bad_checkpoints_and_observations_are_named(tiny, tmp_path):
    config = recipe(tiny, epochs=1)
    checkpoint = train(config, tmp_path / "run", log=lambda line: None)["checkpoint"]
    (tmp_path / "corrupt.pt").write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="corrupt.pt is not a readable policy checkpoint"):
        LearnedPolicy(tmp_path / "corrupt.pt")
    with pytest.raises(CheckpointError, match="no policy checkpoint at"):
        LearnedPolicy(tmp_path / "missing.pt")
    document = torch.load(checkpoint, weights_only=True)
    document["config"]["net"]["image_dim"] = 24  # a checkpoint from another config
    torch.save(document, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="does not fit its recipe"):
        LearnedPolicy(tmp_path / "other.pt")
    policy = LearnedPolicy(checkpoint, threads=None)
    rng = np.random.default_rng(0)
    good = observation(0.0, rng)
    bad = Observation(0.0, np.zeros((64, 64), np.uint8), good.rgbd, good.pose, good.wrench)
    with pytest.raises(ValueError, match=r"field 'us' has shape \(64, 64\)"):
        policy.act([bad])
    with pytest.raises(DocumentError, match="kappa"):  # inference settings are validated, named
        LearnedPolicy(checkpoint, {"kappa": 5.0}, threads=None)
    with pytest.raises(DocumentError, match="kapa"):
        LearnedPolicy(checkpoint, {"kapa": 0.5}, threads=None)
    assert LearnedPolicy(checkpoint, {"kappa": 1.5}, threads=None).inference.kappa == 1.5


def test_act_reads_every_frame_shown_once_and_stops_on_the_detector(tiny, tmp_path):
    """A detector that calls every frame the bifurcation (probability threshold 0): no stop before
    2 s in contact, then ``done`` with no chunk; every frame of the history is read, once."""
    checkpoint = train(recipe(tiny, epochs=1), tmp_path / "run", log=lambda line: None)["checkpoint"]
    policy = LearnedPolicy(checkpoint, {"stop_probability": 0.0, "stop_frames": 3, "min_scan_s": 2.0}, threads=None)
    touching = np.r_[0, 0, 2.0, 0, 0, 0]
    history = [
        Observation(0.1 * k, np.zeros((H, W), np.uint8), np.zeros((H, W, 4), np.float32), np.zeros(9), touching)
        for k in range(40)
    ]
    policy.reset(0)
    out = policy.act(history[:16])
    assert out.actions is not None and not out.done and policy.bifurcation_stop.read_until == pytest.approx(1.5)
    assert policy.bifurcation_stop.run == 16  # all 16 frames read
    out = policy.act(history[4:20])  # 4 new frames: the run grows by 4, contact for 1.9 s
    assert not out.done and policy.bifurcation_stop.run == 20 and policy.diagnostics() is None
    out = policy.act(history[8:24])
    assert out.done and out.actions is None and policy.diagnostics() == {"stop": "bifurcation"}  # in its record
    advance = LearnedPolicy(
        checkpoint, {"stop_rule": "advance", "stop_probability": 0.0, "min_scan_s": 0.0}, threads=None
    )
    advance.reset(0)
    assert advance.act(history[:16]).actions is not None and advance.bifurcation_stop.read_until is None
    still = LearnedPolicy(  # every chunk counts as still: the earlier rule ends it at the first query
        checkpoint, {"stop_rule": "advance", "stop_motion_m": 0.05, "stop_patience": 1, "min_scan_s": 0.0}, threads=None
    )
    still.reset(0)
    assert still.act(history[:16]).done and still.diagnostics() == {"stop": "advance"}


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_guidance_adds_kappa_of_the_centring_motion(tiny, tmp_path, prediction):
    """Same noise with and without guidance, on observations other than those the checkpoint
    was calibrated on: the executed lateral motion grows by κ·Δy* (within ±20 %), the other
    components' means move by less than 0.1 σ, whichever the denoiser predicts."""
    config = recipe(tiny, epochs=10, validation_fraction=0.0, net={"prediction": prediction})
    checkpoint = train(config, tmp_path / "run", log=lambda line: None)["checkpoint"]
    policy = LearnedPolicy(checkpoint, {"kappa": 0.5}, threads=None)
    rng = np.random.default_rng(1)
    history = [observation(0.1 * k, rng) for k in range(2)]
    with torch.inference_mode():
        cond = policy.net.encoder(policy._batch(history))
    delta_y = 0.004  # Δy* (m): an artery 4 mm off centre, to the probe's +y
    kappa, n_exec = 0.5, policy.n_exec
    plain, guided = [], []
    for seed in range(64):
        for shift, out in ((0.0, plain), (policy.guidance_gain * kappa * delta_y / n_exec, guided)):
            policy.generator.manual_seed(seed)
            with torch.inference_mode():
                chunk = policy.denoise(cond, shift)[0].double().numpy()
            out.append(policy.normalizers["action"].unnormalize(chunk))
    plain, guided = np.array(plain), np.array(guided)
    added = (guided[:, :n_exec, 1].sum(axis=1) - plain[:, :n_exec, 1].sum(axis=1)).mean()
    assert added == pytest.approx(kappa * delta_y, rel=0.2)
    spread = plain.reshape(-1, 15).std(axis=0) + 1e-12
    moved = np.abs(guided.reshape(-1, 15).mean(axis=0) - plain.reshape(-1, 15).mean(axis=0)) / spread
    others = [d for d in range(15) if d != 1 and plain.reshape(-1, 15)[:, d].std() > 1e-6]
    assert moved[others].max() < 0.1, moved


def test_ablations_really_drop_their_inputs():
    torch.manual_seed(0)
    batch = {
        "us_features": torch.randn(2, 2, 64, 1, 1),
        "rgbd": torch.rand(2, 2, 4, H, W),
        "pose": torch.randn(2, 2, 9),
        "wrench": torch.randn(2, 2, 6),
    }
    for drop in ("wrench", "pose"):
        net = PolicyNet(PolicyNetConfig.from_dict({**TINY_NET, f"use_{drop}": False})).eval()
        assert not hasattr(net.encoder, f"{drop}_mlp")
        changed = {**batch, drop: batch[drop] + 5.0}
        torch.testing.assert_close(net.encoder(changed), net.encoder(batch))
    full = PolicyNet(PolicyNetConfig.from_dict(TINY_NET)).eval()
    assert not torch.allclose(full.encoder({**batch, "wrench": batch["wrench"] + 5.0}), full.encoder(batch))


@pytest.mark.parametrize(
    "name, dropped",
    [
        ("ultradp-no-wrench", {"use_wrench": False}),
        ("ultradp-no-pose", {"use_pose": False}),
        ("ultradp-no-wrench-pose", {"use_wrench": False, "use_pose": False}),
    ],
)
def test_an_ablation_recipe_is_ultradps_but_for_the_inputs_it_drops(name, dropped):
    ultradp, ablation = load_train_config("ultradp"), load_train_config(name)
    expected = ultradp.model_copy(update={"name": name, "net": ultradp.net.model_copy(update=dropped)})
    assert ablation == expected


def test_normalisation_round_trips(tiny):
    from ultradp.data.store import ReplayBuffer
    from ultradp.data.training import normalizers

    store = ReplayBuffer.open(tiny[1])
    for key, normalizer in normalizers(store).items():
        values = store.array(key)[:]
        np.testing.assert_allclose(normalizer.unnormalize(normalizer.normalize(values)), values, atol=1e-12)


def test_two_ddp_processes_hold_identical_weights(tiny, tmp_path):
    import socket

    import torch.multiprocessing as mp

    config = recipe(tiny, epochs=1, validation_fraction=0.0)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    runs = [str(tmp_path / f"rank{r}") for r in range(2)]
    context = mp.get_context("spawn")
    processes = [context.Process(target=_ddp_rank, args=(r, config.model_dump_json(), runs[r], port)) for r in range(2)]
    for p in processes:
        p.start()
    for p in processes:
        p.join(120)
    assert [p.exitcode for p in processes] == [0, 0]
    weights = [torch.load(os.path.join(run, "weights.pt"), weights_only=True) for run in runs]
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        torch.testing.assert_close(weights[0][key], weights[1][key], rtol=0, atol=0)
    assert (tmp_path / "rank0" / "policy.pt").is_file() and not (tmp_path / "rank1" / "policy.pt").exists()


def _ddp_rank(rank: int, config_json: str, run_dir: str, port: int) -> None:
    """One DDP process: trains, then saves its own copy of the trained (non-EMA) weights."""
    os.environ.update(
        {
            "WORLD_SIZE": "2",
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }
    )
    from pathlib import Path

    torch.set_num_threads(1)
    result = train(TrainConfig.from_json(config_json), Path(run_dir), log=lambda line: None)
    torch.save(result["net"].state_dict(), Path(run_dir) / "weights.pt")


def test_train_command_refuses_to_overwrite_a_run_and_names_unknown_recipes(tiny, tmp_path, capsys):
    from ultradp.cli import main

    (tmp_path / "recipe.json").write_text(recipe(tiny, epochs=1).model_dump_json())
    args = ["train", "--config", str(tmp_path / "recipe.json"), "--out", str(tmp_path / "run"), "--threads", "1"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["epochs"] == 1
    assert (tmp_path / "run" / "policy.pt").is_file() and (tmp_path / "run" / "policy.md").is_file()
    before = (tmp_path / "run" / "state.pt").read_bytes()
    assert main(args) == 2 and "pass --resume" in capsys.readouterr().err
    assert (tmp_path / "run" / "state.pt").read_bytes() == before
    assert main(["train", "--config", "no-such-recipe"]) == 2
    assert "unknown training config 'no-such-recipe'" in capsys.readouterr().err


def test_a_scan_records_the_checkpoint_hash(tiny, tmp_path):
    """run_scan records ``policy.checkpoint_hash``; a learned policy must provide it."""
    import hashlib

    checkpoint = train(recipe(tiny, epochs=1), tmp_path / "run", log=lambda line: None)["checkpoint"]
    policy = LearnedPolicy(checkpoint, threads=None)
    assert policy.checkpoint_hash == hashlib.sha256(open(checkpoint, "rb").read()).hexdigest()


def _shipped_recipes() -> list[str]:
    from ultradp.policies.registry import LEARNED, checkpoint_path

    return sorted({recipe for recipe, _ in LEARNED.values() if checkpoint_path(recipe).is_file()})


def test_the_main_checkpoints_are_shipped():
    assert {"ultradp", "bc"} <= set(_shipped_recipes())


@pytest.mark.parametrize("name", _shipped_recipes())
def test_the_shipped_checkpoints_load_with_their_cards_and_act(name):
    from ultradp.policies.registry import checkpoint_path, make_policy

    path = checkpoint_path(name)
    assert path.stat().st_size <= 25 * 2**20
    card = path.with_suffix(".md").read_text()
    assert f"`ultradp train --config {name}`" in card and "| epoch | step | train loss | validation loss |" in card
    policy = make_policy(name)
    h, w = policy.landmark.config.image_height_px, policy.landmark.config.image_width_px
    rng = np.random.default_rng(0)
    pose, wrench = np.r_[0.6, 0.05, 0.45, 1, 0, 0, 0, -1, 0], np.r_[0, 0, 2.0, 0, 0, 0]
    images = [
        (rng.integers(0, 255, (h, w)).astype(np.uint8), rng.uniform(0, 0.2, (96, 128, 4)).astype(np.float32))
        for _ in range(2)
    ]
    history = [Observation(0.1 * k, us, rgbd, pose, wrench) for k, (us, rgbd) in enumerate(images)]
    out = policy.act(history)
    assert out.actions.shape == (policy.config.horizon, 15) and np.all(np.isfinite(out.actions))
    from ultradp.policies.checkpoint import settings_origin, weights_sha256

    document = torch.load(path, map_location="cpu", weights_only=True)
    origin = settings_origin(document)
    if name == "ultradp":  # every stored setting chosen on the validation population, for these very weights
        assert origin and set(origin.values()) == {"tuned"}, origin
        latest = {r["setting"]: r for r in document["metadata"]["tuning"]}
        for setting, value in document["inference"].items():
            record = latest[setting]
            assert record["weights_sha256"] == weights_sha256(document) and record["chosen"] == value
            assert record["set"] == "validation" and record["subjects"] >= 20, setting
    elif name.startswith("ultradp"):  # the ablations run with UltraDP's settings, flagged as not their own
        shipped = torch.load(checkpoint_path("ultradp"), map_location="cpu", weights_only=True)["inference"]
        assert document["inference"] == shipped and set(origin.values()) == {"inherited"}
        assert policy.inherited_settings == tuple(sorted(shipped)) and "Not chosen for these weights" in card


def test_settings_tuned_for_other_weights_are_flagged(tiny, tmp_path):
    """A checkpoint's settings are its own only where a tuning record carries its weights' hash."""
    from ultradp.policies.checkpoint import settings_origin, weights_sha256

    checkpoint = Path(train(recipe(tiny, epochs=1), tmp_path / "run", log=lambda line: None)["checkpoint"])
    document = torch.load(checkpoint, map_location="cpu", weights_only=True)
    record = {
        "setting": "kappa",
        "set": "validation",
        "subjects": 20,
        "trials": 1,
        "seed": 0,
        "chosen": 1.0,
        "candidates": [],
    }
    document["inference"] = {"kappa": 1.0}
    document["metadata"]["tuning"] = [{**record, "weights_sha256": "0" * 64}]  # chosen for other weights
    assert settings_origin(document) == {"kappa": "inherited"}
    document["metadata"]["tuning"].append({**record, "weights_sha256": weights_sha256(document)})
    assert settings_origin(document) == {"kappa": "tuned"}
    document["state_dict"] = {k: v + 1 if v.is_floating_point() else v for k, v in document["state_dict"].items()}
    assert settings_origin(document) == {"kappa": "inherited"}  # retrained weights: the choice is not theirs


def test_a_frozen_wrist_trunk_is_cached_per_crop_and_inference_sees_the_centred_one(tiny, tmp_path):
    """A wrist trunk taken from an end-to-end run, frozen: training leaves it bit for bit, the
    checkpoint names it; the cache holds the centred crop (what the loaded policy computes from the
    same frame) and random crops that differ from it; a snapshot is exported at its epoch."""
    from ultradp.data.store import ReplayBuffer
    from ultradp.data.training import masked_rgbd
    from ultradp.models.wrist import PREFIX, extract_wrist_trunk, load_wrist_trunk, trunk_sha256

    end_to_end = train(recipe(tiny, epochs=1), tmp_path / "e2e", log=lambda line: None)["checkpoint"]
    wrist = extract_wrist_trunk(Path(end_to_end), tmp_path / "wrist.pt")
    trunk, document = load_wrist_trunk(wrist)
    config = recipe(
        tiny,
        epochs=2,
        rgbd_trunk=str(wrist),
        rgbd_crops=2,
        snapshot_epochs=[1],
        net={"freeze_rgbd": True, "rgbd_crop": 0.75},
    )
    result = train(config, tmp_path / "run", log=lambda line: None)
    assert (tmp_path / "run" / "policy-e001.pt").is_file()
    saved = torch.load(result["checkpoint"], map_location="cpu", weights_only=True)
    state = {k[len(PREFIX) :]: v for k, v in saved["state_dict"].items() if k.startswith(PREFIX)}
    assert trunk_sha256(state) == document["sha256"] == saved["metadata"]["rgbd_trunk_sha256"]
    caches = list((tiny[1].parent / "features").glob("rgbd-*-x2-*.npy"))
    assert len(caches) == 1
    cache = np.load(caches[0])
    store = ReplayBuffer.open(tiny[1])
    assert cache.shape[:2] == (store.n_rows, 3)
    policy = LearnedPolicy(result["checkpoint"], threads=None)
    rows = [0, 30, store.n_rows - 1]
    frames = torch.from_numpy(masked_rgbd(store.array("rgb")[:][rows], store.array("depth")[:][rows]))
    with torch.inference_mode():
        live = policy.net.encoder.rgbd_features(frames).numpy()
    np.testing.assert_allclose(cache[rows, 0], live, atol=2e-2 * np.abs(live).max())
    assert np.abs(cache[rows, 1].astype(np.float32) - cache[rows, 0]).max() > 0.1 * np.abs(live).max()
    tampered = torch.load(wrist, weights_only=True)
    first = next(iter(tampered["state_dict"]))
    tampered["state_dict"][first] = tampered["state_dict"][first] + 1
    torch.save(tampered, tmp_path / "tampered.pt")
    with pytest.raises(ValueError, match="do not match its sha256"):
        load_wrist_trunk(tmp_path / "tampered.pt")


def test_a_checkpoint_path_is_a_policy_spec_and_its_trials_tabulate_along_training(tiny, tmp_path):
    """``make_policy`` takes a checkpoint's path (with settings); the trials that name a run's
    checkpoints by hash become the model card's table along training, by epoch."""
    from ultradp.documents import file_sha256
    from ultradp.policies.checkpoint import best_along_training
    from ultradp.policies.registry import make_policy
    from ultradp.train.policy import along_training, ship_checkpoint

    train(recipe(tiny, epochs=2, snapshot_epochs=[1]), tmp_path / "run", log=lambda line: None)
    snapshot = tmp_path / "run" / "policy-e001.pt"
    policy = make_policy(f"{snapshot}:kappa=1.0")
    assert policy.inference.kappa == 1.0 and policy.name == f"{snapshot}:kappa=1.0"
    with pytest.raises(KeyError, match="no policy checkpoint at"):
        make_policy(str(tmp_path / "missing.pt"))
    evaluation = tmp_path / "eval"
    evaluation.mkdir()
    trials = []
    for name, wins in (("policy-e001.pt", 1), ("policy.pt", 2)):
        for k in range(3):
            trials.append(
                {
                    "policy": str(tmp_path / "run" / name),
                    "subject": f"validation-{k:04d}",
                    "seed": k,
                    "start": "placed",
                    "success": k < wins,
                    "failure": None if k < wins else "did_not_stop",
                    "max_fz_n": 3.0,
                    "stop_offset_m": 0.001 * k,
                    "end_reason": "policy_stop",
                    "safety_events": 0,
                    "checkpoint_sha256": file_sha256(tmp_path / "run" / name),
                }
            )
    trials.append({**trials[0], "checkpoint_sha256": "0" * 64})  # another checkpoint's: not counted
    (evaluation / "trials.jsonl").write_text("".join(json.dumps(t) + "\n" for t in trials))
    rows = along_training(tmp_path / "run", evaluation)
    assert [(r["epoch"], r["n_trials"], r["success_rate"]) for r in rows] == [(1, 3, 1 / 3), (2, 3, 2 / 3)]
    assert best_along_training(rows)["checkpoint"] == "policy.pt"  # 2 of 3 beat 1 of 3
    tied = [{**rows[0], "success_rate": 2 / 3, "clear_and_centred": 0.99}, rows[1]]
    assert best_along_training(tied)["checkpoint"] == "policy-e001.pt"  # a tie goes to the cleaner scans
    (tmp_path / "weights").mkdir()
    target = ship_checkpoint(tmp_path / "run" / "policy.pt", tmp_path / "weights", evaluation=evaluation)
    card = target.with_suffix(".md").read_text()
    assert "## Validation along training (closed loop)" in card and "| 2 ← shipped |" in card and "67% (" in card
    assert f"(`{tiny[2]}`, also the detector its guidance and stop read" in card  # the recipe's own network
    snapshot_target = ship_checkpoint(snapshot, tmp_path / "weights", evaluation=evaluation)  # a snapshot ships
    document = torch.load(snapshot_target, weights_only=True)
    assert [h["epoch"] for h in document["metadata"]["history"]] == [1]
    assert [h["epoch"] for h in document["metadata"]["run_history"]] == [1, 2]  # the whole run, beside it
    card = snapshot_target.with_suffix(".md").read_text()
    assert "A snapshot of the run at epoch 1 of 2" in card and "| 1 ← shipped |" in card
    with pytest.raises(ValueError, match="no trial in"):
        along_training(tmp_path / "e2e-missing", evaluation)
    # Data scaling: another run's checkpoints validated with the same settings, put beside the
    # shipped run's own rows in its card (here the same run stands in for the larger one).
    from ultradp.train.policy import record_data_scaling

    scaling = tmp_path / "scaling"
    scaling.mkdir()
    (scaling / "trials.jsonl").write_text(
        "".join(json.dumps({**t, "policy": f"{t['policy']}:kappa=1.0"}) + "\n" for t in trials)
        + "".join(json.dumps({**t, "policy": f"{t['policy']}:kappa=2.0", "success": True}) + "\n" for t in trials)
    )
    assert [r["success_rate"] for r in along_training(tmp_path / "run", scaling, "kappa=1.0")] == [1 / 3, 2 / 3]
    target = ship_checkpoint(tmp_path / "run" / "policy.pt", tmp_path / "weights", evaluation=evaluation)
    with pytest.raises(ValueError, match="no validation along training run as 'kappa=1.0'"):
        record_data_scaling(target, tmp_path / "run", scaling, "kappa=1.0")  # its own rows ran without settings
    own = tmp_path / "own"  # the shipped run's validation along training, as kappa=1.0
    own.mkdir()
    (own / "trials.jsonl").write_text(
        "".join(json.dumps({**t, "policy": f"{t['policy']}:kappa=1.0"}) + "\n" for t in trials)
    )
    target = ship_checkpoint(tmp_path / "run" / "policy.pt", tmp_path / "weights", evaluation=own)
    rows = record_data_scaling(target, tmp_path / "run", scaling, "kappa=1.0")  # kappa=2.0's trials left out
    assert [(r["epoch"], r["success_rate"]) for r in rows] == [(1, 1 / 3), (2, 2 / 3)] * 2
    assert rows[0]["episodes"] >= 1 and rows[0]["recipe"] == rows[2]["recipe"]
    card = target.with_suffix(".md").read_text()
    assert card.split("## Data scaling (closed loop, validation)")[1].count("| 33% (") == 2


def test_a_checkpoint_write_killed_midway_leaves_the_old_file_loadable(tiny, tmp_path, monkeypatch):
    """Every change to a checkpoint (calibration, tuning, shipping) is written whole: a save that
    dies halfway through leaves the previous file as it was."""
    from ultradp.policies.checkpoint import amend_policy_checkpoint, read_policy_checkpoint

    checkpoint = Path(train(recipe(tiny, epochs=1), tmp_path / "run", log=lambda line: None)["checkpoint"])
    before = checkpoint.read_bytes()

    def dies_halfway(document, path):
        Path(path).write_bytes(before[: len(before) // 2])  # half a file on disk, then the process is gone
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dies_halfway)
    with pytest.raises(KeyboardInterrupt):
        amend_policy_checkpoint(checkpoint, lambda document: document.update(inference={"kappa": 1.0}))
    monkeypatch.undo()
    assert checkpoint.read_bytes() == before
    assert "inference" not in read_policy_checkpoint(checkpoint)
    LearnedPolicy(checkpoint, threads=None)  # still loads


@pytest.mark.parametrize("offset_px", [12.0, -12.0])
def test_act_shifts_the_executed_chunk_towards_a_detected_off_centre_artery(tiny, tmp_path, offset_px):
    """Through ``act`` itself: with the detector reporting the artery ``offset_px`` columns off
    centre, the executed lateral motion (the first n_exec actions, probe +y) differs from that of
    a centred detection, same noise, by κ·Δy* = κ·a·(u − u_c) in sign and (±35 %) size."""
    checkpoint = train(recipe(tiny, epochs=6, validation_fraction=0.0), tmp_path / "run", log=lambda line: None)
    policy = LearnedPolicy(checkpoint["checkpoint"], {"kappa": 1.0}, threads=None)
    rng = np.random.default_rng(3)
    history = [observation(0.1 * k, rng) for k in range(2)]
    centre = (policy.width - 1) / 2
    executed = {}
    for column in (centre, centre + offset_px):
        found = (torch.tensor([8.0]), torch.tensor([column / (policy.width - 1)]))  # logit, column fraction
        policy.landmark.read_heads = lambda maps, found=found: found
        motions = []
        for seed in range(24):
            policy.reset(seed)
            out = policy.act(history)
            assert out.actions is not None and not out.done
            motions.append(out.actions[: policy.n_exec, 1].sum())
        executed[column] = np.mean(motions)
    wanted = 1.0 * policy.spacing_m * offset_px  # κ·Δy*
    added = executed[centre + offset_px] - executed[centre]
    assert np.sign(added) == np.sign(offset_px)
    assert added == pytest.approx(wanted, rel=0.35)


@pytest.mark.parametrize("kernel, stride, padding", [(5, 1, 2), (3, 2, 1), (1, 1, 0)])
@pytest.mark.parametrize("batch", [1, 3])
def test_the_unets_convolution_is_torchs_to_float_rounding(kernel, stride, padding, batch):
    """The U-Net's matrix-product convolution gives ``nn.Conv1d``'s output and gradients for its
    weights, input lengths that the stride does not divide included."""
    from ultradp.models.unet1d import Conv1d

    torch.manual_seed(0)
    ours = Conv1d(12, 20, kernel, stride=stride, padding=padding)
    theirs = torch.nn.Conv1d(12, 20, kernel, stride=stride, padding=padding)
    theirs.load_state_dict(ours.state_dict())
    x = torch.randn(batch, 12, 9, requires_grad=True)
    y_ours, y_theirs = ours(x), theirs(x)
    assert y_ours.shape == y_theirs.shape
    torch.testing.assert_close(y_ours, y_theirs, rtol=1e-5, atol=1e-6)
    weights = torch.randn_like(y_theirs)
    (grad_ours,) = torch.autograd.grad((y_ours * weights).sum(), ours.weight)
    (grad_theirs,) = torch.autograd.grad((y_theirs * weights).sum(), theirs.weight)
    torch.testing.assert_close(grad_ours, grad_theirs, rtol=1e-5, atol=1e-5)
