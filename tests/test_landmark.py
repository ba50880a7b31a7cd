"""The landmark network: labelled frames, the checkpoint, the shipped detector."""

import numpy as np
import pytest
import torch

from ultradp.models.landmark import (
    SHIPPED_WEIGHTS,
    LandmarkConfig,
    LandmarkDetector,
    LandmarkNet,
    load_checkpoint,
    save_checkpoint,
)
from ultradp.sim.population import load_population
from ultradp.sim.scene import Scene
from ultradp.train.landmark_frames import subject_frames
from ultradp.train.pretrain import roc_auc


@pytest.fixture(scope="module")
def frames():
    return subject_frames(load_population("train").sample(2), 80, seed=5)


def test_frames_cover_the_mix_and_label_only_visible_arteries(frames):
    kinds = np.bincount(frames["kind"], minlength=3) / len(frames["kind"])
    assert 0.35 < kinds[0] < 0.75 and 0.15 < kinds[1] < 0.45 and 0.04 < kinds[2] < 0.3
    present = frames["present"]
    assert 0.4 < present.mean() < 0.9  # about a third without the CCA
    assert not present[frames["contact_fraction"] == 0].any()  # a lifted probe shows nothing
    assert np.all(frames["coupling"][present] >= 0.5)
    columns = frames["column"]
    assert np.all((columns[present] >= 0) & (columns[present] <= 127)) and np.isnan(columns[~present]).all()
    beside = frames["kind"] == 1
    assert present[beside].mean() < 0.4 < present[frames["kind"] == 0].mean()


def test_frames_are_deterministic_for_a_seed(frames):
    again = subject_frames(load_population("train").sample(2), 80, seed=5)
    for key in frames:
        np.testing.assert_array_equal(frames[key], again[key])


def test_roc_auc_matches_its_definition():
    rng = np.random.default_rng(0)
    labels = rng.uniform(size=200) < 0.4
    scores = rng.normal(size=200) + labels
    pairs = [(p > n) + 0.5 * (p == n) for p in scores[labels] for n in scores[~labels]]
    assert roc_auc(scores, labels) == pytest.approx(np.mean(pairs))


def test_checkpoint_round_trips_and_refuses_other_files(tmp_path):
    net = LandmarkNet(LandmarkConfig(width=8))
    path = save_checkpoint(net, tmp_path / "l.pt", {"note": "test"})
    loaded, metadata = load_checkpoint(path)
    assert metadata == {"note": "test"} and loaded.config.width == 8
    x = torch.rand(2, 1, 128, 128)
    with torch.inference_mode():
        torch.testing.assert_close(loaded(x)[1], net.eval()(x)[1], atol=2e-3, rtol=0)  # fp16 storage
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt is not a readable landmark checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_the_shipped_weights_are_small_and_have_a_model_card():
    assert SHIPPED_WEIGHTS.stat().st_size <= 25 * 2**20
    card = SHIPPED_WEIGHTS.with_suffix(".md").read_text()
    _, metadata = load_checkpoint()
    metrics = metadata["unseen_metrics"]
    assert f"{metrics['presence_accuracy']:.2%}" in card and f"{metrics['x_mae_px']:.2f} px" in card
    assert metadata["commit"] and metadata["train_wall_s"] > 0


def test_the_shipped_detector_finds_the_artery_of_an_unseen_subject():
    """Frames rendered here, on a subject of the unseen population, over and beside the CCA."""
    from ultradp.sim.truth import frame_truth

    detector = LandmarkDetector()
    scene = Scene(load_population("unseen").sample(7), seed=11)
    zero = np.zeros(3)
    errors, misses = [], 0
    for s, lateral in [(0.01, 0.0), (0.025, 0.006), (0.035, -0.008), (0.045, 0.003)]:
        pose = scene.probe_pose_over_artery(s, 0.0025, lateral_m=lateral)
        contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero)
        labels = np.empty((128, 128), dtype=np.int8)
        image = scene.ultrasound.render(pose, contact, 0.0, labels)
        truth = frame_truth(
            scene.anatomy, scene.motion, scene.neck, pose, contact, 0.0, labels, scene.config.ultrasound
        )
        found = detector.detect(image)
        misses += not found.found
        if found.found:
            errors.append(abs(found.column - truth.cca_column))
    lifted = scene.probe_pose_over_artery(0.02, -0.004)
    blank = scene.ultrasound.render(lifted, scene.tissue.evaluate(lifted[:3, 3], lifted[:3, :3], zero, zero), 0.0)
    assert misses == 0 and max(errors) < 4.0
    assert not detector.detect(blank).found
    with pytest.raises(ValueError, match=r"frames of shape \(64, 64\)"):
        detector.detect(np.zeros((64, 64), dtype=np.uint8))


def test_pretrain_command_trains_evaluates_and_refuses_to_overwrite(tmp_path, monkeypatch, capsys):
    """A tiny recipe end to end: frames generated and cached, a checkpoint with its card, the
    evaluation's JSON line last, and bad input refused with exit status 2."""
    import json

    from ultradp.cli import main

    monkeypatch.chdir(tmp_path)
    recipe = {
        "net": {"width": 8},
        "train_frames": {"population": "train", "subjects": 2, "per_subject": 24, "seed": 9},
        "validation_frames": {"population": "validation", "subjects": 1, "per_subject": 12, "seed": 9},
        "eval_frames": {"population": "unseen", "subjects": 1, "per_subject": 12, "seed": 9},
        **{name: {"population": population, "subjects": 1, "per_subject": 8, "seed": 9, "mix": "bifurcation"}
           for name, population in (("bifurcation_frames", "train"), ("validation_bifurcation_frames", "validation"),
                                    ("eval_bifurcation_frames", "unseen"))},
        "band_frames": {"population": "stratified", "subjects": 4, "per_subject": 3, "seed": 9},
        "extra_train_frames": [
            {"population": "train", "subjects": 1, "per_subject": 8, "seed": 9, "mix": "bifurcation"}],
        "epochs": 1, "bifurcation_epochs": 1, "batch_size": 16, "warmup_steps": 1, "augment_copies": 2,
    }  # fmt: skip
    (tmp_path / "recipe.json").write_text(json.dumps(recipe))
    weights = tmp_path / "out" / "landmark.pt"
    args = ["pretrain", "--config", "recipe.json", "--weights", str(weights), "--workers", "1"]
    assert main(args) == 0
    trained = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert weights.is_file() and weights.with_suffix(".md").is_file()
    assert len(list(tmp_path.glob("data/landmark/*.zarr"))) == 7  # train, validation, unseen frames twice; bands
    card = weights.with_suffix(".md").read_text()
    # stage 1 also trained on the frames near the bifurcation (the stage-2 set, generated once)
    assert "- Training: 56 frames, 2 subjects" in card and "and 1 × 8 of `train` (seed 9, near the bifurcation)" in card
    assert "## By band, on the `stratified` population" in card
    weights.with_suffix(".md").write_text(card.split("## By band")[0])
    assert main(["pretrain", "--evaluate", "--write-card", "--weights", str(weights), "--workers", "1"]) == 0
    measured = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for field in ("cca_depth_m", "bmi"):  # every band frame in exactly one band of each field
        bands = measured["bands"]["fields"][field]
        assert len(bands) == 4 and sum(b["frames"] for b in bands) == 12 and bands[0]["low"] < bands[-1]["high"]
    assert measured["bands"]["held"] == all(b["held"] for r in measured["bands"]["fields"].values() for b in r)
    assert {
        "presence_accuracy",
        "roc_auc",
        "x_mae_px",
        "bifurcation_accuracy",
        "bifurcation_offset_mae_mm",
        "near_bifurcation_accuracy",
        "near_bifurcation_offset_mae_mm",
    } <= set(measured)
    assert measured["presence_accuracy"] == trained["presence_accuracy"] and measured["frames"] == 12
    assert (
        measured["near_bifurcation_accuracy"] == trained["near_bifurcation_accuracy"] and measured["near_frames"] == 8
    )
    card = weights.with_suffix(".md").read_text()
    assert f"{measured['near_bifurcation_accuracy']:.2%}" in card and "## By band" in card  # written again
    before = weights.read_bytes()
    assert main(args) == 2 and "already exists; pass --overwrite" in capsys.readouterr().err
    assert weights.read_bytes() == before
    assert main(["pretrain", "--evaluate", "--weights", "missing.pt"]) == 2
    assert "no landmark checkpoint at missing.pt" in capsys.readouterr().err


def test_bifurcation_frames_cover_both_sides_and_label_two_lumens_only_at_the_bifurcation():
    from ultradp.train.landmark_frames import NEAR_BIFURCATION_M, FrameMix

    subject = load_population("train").sample(3)
    near = subject_frames(subject, 60, seed=6, mix=FrameMix(on=0.0, beside=0.0, poor=0.0, near=1.0))
    offset, in_view = near["offset"], near["bifurcation"]
    assert (near["kind"] == 3).all()
    assert offset.min() < -NEAR_BIFURCATION_M / 2 and offset.max() > 0.005  # below and past it
    assert np.all(np.abs(offset) <= NEAR_BIFURCATION_M + 0.005)
    assert 0.1 < in_view.mean() < 0.9
    assert offset[in_view].min() > -0.005  # two lumens appear at the bifurcation, not far below it
    assert in_view[offset > 0.008].mean() > 0.6
    plain = subject_frames(subject, 40, seed=6)  # the scan mix draws exactly as before "near" existed
    assert not (plain["kind"] == 3).any()


def test_the_artery_detector_hash_ignores_the_bifurcation_heads(tmp_path):
    from ultradp.models.landmark import artery_detector_sha256, load_artery_detector

    net = LandmarkNet(LandmarkConfig(width=8))
    path = save_checkpoint(net, tmp_path / "a.pt", {})
    reloaded, _ = load_artery_detector(path)  # trunk and artery heads kept, bifurcation heads fresh
    assert artery_detector_sha256(reloaded) == artery_detector_sha256(net)
    with torch.no_grad():
        reloaded.bifurcation_heads[-1].bias += 1.0
        assert artery_detector_sha256(reloaded) == artery_detector_sha256(net)
        reloaded.heads[-1].bias += 1.0
    assert artery_detector_sha256(reloaded) != artery_detector_sha256(net)


def test_pretraining_on_a_kept_artery_detector_trains_only_the_bifurcation_heads(tmp_path, monkeypatch, capsys):
    import json

    from ultradp.cli import main
    from ultradp.train.pretrain import PretrainConfig

    monkeypatch.chdir(tmp_path)
    stage1 = {
        "config": PretrainConfig(net=LandmarkConfig(width=8)).model_dump(),
        "train_frames": 1,
        "train_present_fraction": 0.5,
        "frame_generation_s": 0.0,
        "train_wall_s": 1.0,
        "history": [{"epoch": 1, "loss": 1.0, "wall_s": 1.0}],
    }
    source = save_checkpoint(LandmarkNet(LandmarkConfig(width=8)), tmp_path / "source.pt", stage1)
    small = {"subjects": 1, "per_subject": 8, "seed": 9}
    recipe = {"net": {"width": 8}, "bifurcation_epochs": 2, "batch_size": 8, "warmup_steps": 1, "augment_copies": 1,
              **{name: {"population": population, **small, **({"mix": "bifurcation"} if "bifurcation" in name else {})}
                 for name, population in (("train_frames", "train"), ("validation_frames", "validation"),
                                          ("eval_frames", "unseen"), ("bifurcation_frames", "train"),
                                          ("validation_bifurcation_frames", "validation"),
                                          ("eval_bifurcation_frames", "unseen"),
                                          ("band_frames", "stratified"))}}  # fmt: skip
    (tmp_path / "recipe.json").write_text(json.dumps(recipe))
    out = tmp_path / "out.pt"
    assert (
        main(
            [
                "pretrain",
                "--config",
                "recipe.json",
                "--artery-detector-from",
                str(source),
                "--weights",
                str(out),
                "--workers",
                "1",
            ]
        )
        == 0
    )
    capsys.readouterr()
    before, after = (torch.load(p, weights_only=True)["state_dict"] for p in (source, out))
    for key in before:
        same = torch.equal(before[key], after[key])
        assert same != key.startswith("bifurcation_heads."), key  # everything else bit for bit
    _, metadata = load_checkpoint(out)
    assert metadata["artery_detector"]["from"] == str(source) and metadata["train_wall_s"] == 1.0


def test_a_cards_reproduce_line_names_the_recipe_file_it_was_trained_with():
    from ultradp.train.pretrain import RECIPES_DIR, PretrainConfig, _recipe_option

    wide = PretrainConfig.from_file(RECIPES_DIR / "landmark-wide.json").model_dump()
    assert _recipe_option(PretrainConfig().model_dump()) == ""
    assert _recipe_option({**PretrainConfig().model_dump(), "artery_detector_from": "landmark-0.pt"}) == ""
    assert _recipe_option(wide) == " --config ultradp/train/configs/pretrain/landmark-wide.json"
    assert _recipe_option({**wide, "epochs": 3}).startswith(" --config FILE")


def test_an_interrupted_first_stage_resumes_to_the_same_weights_and_refuses_another_recipe(tmp_path, monkeypatch):
    """Stage 1 keeps its state after every epoch: stopped after its first epoch and resumed, it
    ends bit for bit where an uninterrupted run does; a state is never continued by another
    recipe, nor silently replaced by a new run."""
    from ultradp.train.pretrain import PretrainConfig, pretrain, stage1_state_path, train

    monkeypatch.chdir(tmp_path)
    config = PretrainConfig(
        net=LandmarkConfig(width=8),
        train_frames={"population": "train", "subjects": 1, "per_subject": 24, "seed": 9},
        epochs=3,
        batch_size=8,
        warmup_steps=1,
    )
    uninterrupted, record = train(config, workers=1, log=lambda line: None, state_path=tmp_path / "a.pt")

    class Stopped(Exception):
        pass

    def stop_after_first_epoch(line: str) -> None:
        if '"epoch": 1,' in line:
            raise Stopped

    state = tmp_path / "b.pt"
    with pytest.raises(Stopped):
        train(config, workers=1, log=stop_after_first_epoch, state_path=state)
    assert len(torch.load(state, weights_only=True)["history"]) == 1
    lines = []
    resumed, resumed_record = train(config, workers=1, log=lines.append, state_path=state)
    assert '"epochs_done": 1' in lines[0] and len(lines) == 3  # the notice, then epochs 2 and 3 only
    for key, value in uninterrupted.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key
    assert [h["loss"] for h in resumed_record["history"]] == [h["loss"] for h in record["history"]]
    assert resumed_record["resumed_after_epoch"] == 1 and "resumed_after_epoch" not in record
    with pytest.raises(ValueError, match=r"another recipe \(it differs in lr\)"):
        train(config.model_copy(update={"lr": 1e-3}), workers=1, log=lambda line: None, state_path=state)

    weights = tmp_path / "c" / "landmark.pt"
    stage1_state_path(weights).parent.mkdir()
    stage1_state_path(weights).write_bytes(b"torn")
    with pytest.raises(FileExistsError, match="pass --resume to continue it or --overwrite"):
        pretrain(config, weights, workers=1, log=lambda line: None)
    with pytest.raises(ValueError, match="is not a readable landmark stage-1 state checkpoint"):
        pretrain(config, weights, workers=1, log=lambda line: None, resume=True)
    assert stage1_state_path(weights).read_bytes() == b"torn" and not weights.exists()  # nothing lost or written
