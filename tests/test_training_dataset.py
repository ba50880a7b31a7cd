"""The torch training dataset and loader over a replay buffer."""

import numpy as np
import pytest
import torch
from synthetic import H, W, episode_rows, synthetic_store

from ultradp.data.episode import DEPTH_SCALE_M
from ultradp.data.store import ReplayBuffer, StoreError
from ultradp.data.training import DemonstrationDataset, WeightedEpochSampler, split_episodes, training_loader
from ultradp.geometry import relative_pose, transform_from_pose9


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return synthetic_store(tmp_path_factory.mktemp("store") / "replay.zarr")


def test_samples_are_normalised_masked_and_padded(store_path):
    data = DemonstrationDataset(store_path, n_obs=2, horizon=16, image_shapes={"us": (H, W), "rgb": (H, W, 3)})
    store = ReplayBuffer.open(store_path)
    assert len(data) == store.n_rows == 100
    sample = data[0]
    assert sample["us"].shape == (2, 1, H, W) and sample["rgbd"].shape == (2, 4, H, W)
    assert sample["pose"].shape == (2, 9) and sample["wrench"].shape == (2, 6) and sample["action"].shape == (16, 15)
    torch.testing.assert_close(sample["us"][0], sample["us"][1])  # the first frame repeated at the episode's start
    rgbd = sample["rgbd"][1]
    assert torch.all(rgbd[:3, :, : W // 4] == 0)  # RGB zero where the depth mask removed the pixel
    raw = store.episode(0)
    np.testing.assert_allclose(rgbd[3].numpy(), raw["depth"][0] * DEPTH_SCALE_M, rtol=1e-6)
    first = torch.stack([data[i]["action"][0] for i in range(len(data))]).double().numpy()  # each row's own A_t
    np.testing.assert_allclose(data.normalizers["action"].unnormalize(first), store.array("action")[:100], atol=1e-6)
    np.testing.assert_allclose(first[:, :3].mean(0), 0.0, atol=1e-5)  # standardised
    np.testing.assert_allclose(first[:, :3].std(0), 1.0, atol=1e-4)
    last = data[29]["action"]  # episode 0's last row: 15 of its 16 actions are past the end
    identity = data.normalizers["action"].normalize(np.r_[0, 0, 0, 1, 0, 0, 0, 1, 0, np.zeros(6)])[:9]
    np.testing.assert_allclose(last[1:, :9].numpy(), np.tile(identity, (15, 1)), atol=1e-6)


def test_augmentation_moves_poses_and_leaves_actions(store_path):
    plain = DemonstrationDataset(store_path)
    augmented = DemonstrationDataset(store_path, augment=True)
    torch.manual_seed(3)
    a, b = plain[40], augmented[40]
    torch.testing.assert_close(a["action"], b["action"])
    assert not torch.allclose(a["pose"], b["pose"])
    pose = [transform_from_pose9(plain.normalizers["pose"].unnormalize(p.double().numpy())) for p in b["pose"]]
    step = relative_pose(pose[0], pose[1])  # the augmented window's own motion ...
    original = [transform_from_pose9(plain.normalizers["pose"].unnormalize(p.double().numpy())) for p in a["pose"]]
    np.testing.assert_allclose(step, relative_pose(original[0], original[1]), atol=1e-5)  # ... is the recorded one


def test_the_loader_with_two_workers_delivers_every_row_once(store_path):
    data = DemonstrationDataset(store_path)
    data[0]  # the parent process has used zarr before the workers fork
    loader = training_loader(data, batch_size=10, workers=2, shuffle=False)
    batches = list(loader)
    assert sum(len(b["action"]) for b in batches) == len(data)
    torch.testing.assert_close(
        torch.cat([b["wrench"] for b in batches])[:5], torch.stack([data[i]["wrench"] for i in range(5)])
    )


def test_episode_split_is_disjoint_and_selects_rows(store_path):
    train, val = split_episodes(3, 1 / 3, seed=0)
    assert sorted(train + val) == [0, 1, 2] and len(val) == 1
    data = DemonstrationDataset(store_path, episodes=val)
    assert len(data) == (30, 45, 25)[val[0]]


def test_bad_stores_and_shapes_are_named(store_path, tmp_path):
    with pytest.raises(StoreError, match=r"observation 'us' .* has shape \[32, 32\], expected \[128, 128\]"):
        DemonstrationDataset(store_path, image_shapes={"us": (128, 128)})
    bare = ReplayBuffer.create(tmp_path / "bare.zarr")
    bare.append(episode_rows(np.random.default_rng(1), 10), {"seed": 0})
    with pytest.raises(StoreError, match=r"no normalisation file at .*bare.zarr/normalization.json"):
        DemonstrationDataset(tmp_path / "bare.zarr")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group", "attributes": {}}')
    with pytest.raises(StoreError, match="holds something else"):
        DemonstrationDataset(tmp_path / "other")


def test_the_approach_is_the_rows_before_the_first_contact_and_is_drawn_as_weighted(tmp_path):
    store = ReplayBuffer.create(tmp_path / "replay.zarr")
    rng = np.random.default_rng(4)
    for n, first_contact in ((40, 10), (30, 0), (20, None)):  # the last episode never touches
        rows = episode_rows(rng, n)
        rows["wrench"][:, 2] = 3.0
        rows["wrench"][: first_contact if first_contact is not None else n, 2] = 0.2
        store.append(rows, {"seed": 0})
    store.write_normalization()
    data = DemonstrationDataset(tmp_path / "replay.zarr")
    expected = np.r_[np.arange(40) < 10, np.zeros(30, bool), np.ones(20, bool)]
    np.testing.assert_array_equal(data.approach, expected)
    assert data.approach.mean() == pytest.approx(30 / 90)

    weights = np.where(data.approach, 4.0, 1.0)
    draws = []
    for epoch in range(40):
        sampler = WeightedEpochSampler(weights, seed=1)
        sampler.set_epoch(epoch)
        draws.append(list(sampler))
    assert all(len(d) == 90 for d in draws) and draws[0] != draws[1]
    drawn = np.concatenate(draws)
    assert data.approach[drawn].mean() == pytest.approx(4 * 30 / (4 * 30 + 60), abs=0.03)  # 2/3, not 1/3
    again = WeightedEpochSampler(weights, seed=1)
    again.set_epoch(1)
    assert list(again) == draws[1]  # a resumed run draws the same
    ranks = [list(WeightedEpochSampler(weights, rank, 2, seed=1)) for rank in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == 45 and ranks[0] != ranks[1]
    with pytest.raises(ValueError, match="positive"):
        WeightedEpochSampler(np.r_[weights[:-1], 0.0])


def test_actions_after_a_logged_lapse_carry_no_loss_and_only_passed_demonstrations_are_chosen(tmp_path):
    from ultradp.data.training import passed_episodes

    path = synthetic_store(tmp_path / "lapses.zarr", lengths=(40, 40), lapses={0: [1.0, 3.05]}, failed=(1,))
    data = DemonstrationDataset(path, horizon=16, lapse_mask_s=0.5)
    t = ReplayBuffer.open(path).array("t")[:]
    expected = ((t[:40] >= 1.0 - 1e-9) & (t[:40] < 1.5)) | (t[:40] >= 3.05 - 1e-9) & (t[:40] < 3.55)
    np.testing.assert_array_equal(data.masked[:40], expected)  # 1.0–1.4 s and 3.1–3.5 s of episode 0
    assert not data.masked[40:].any()  # the other episode logged none
    weight = data[5]["action_weight"].numpy()  # actions at rows 5…20: t = 0.5 … 2.0 s
    np.testing.assert_array_equal(weight, 1.0 - expected[5:21])
    assert weight.sum() == 11 and (DemonstrationDataset(path, horizon=16)[5]["action_weight"] == 1).all()
    assert passed_episodes(ReplayBuffer.open(path), [0, 1]) == [0]


def test_the_commanded_force_label_replaces_the_measured_f_z_with_its_own_statistics(store_path):
    from ultradp.control.actions import FZ_INDEX

    measured = DemonstrationDataset(store_path, horizon=16)
    commanded = DemonstrationDataset(store_path, horizon=16, force_label="commanded")
    store = ReplayBuffer.open(store_path)
    first = torch.stack([commanded[i]["action"][0] for i in range(len(commanded))]).double().numpy()
    actions = commanded.normalizers["action"].unnormalize(first)
    np.testing.assert_allclose(actions[:, FZ_INDEX], store.array("commanded_fz")[:], atol=1e-6)
    np.testing.assert_allclose(actions[:, :FZ_INDEX], store.array("action")[:, :FZ_INDEX], atol=1e-6)
    np.testing.assert_allclose(first[:, FZ_INDEX].std(), 1.0, atol=1e-3)  # standardised by its own statistics
    assert commanded.statistics["action"]["std"][FZ_INDEX] != measured.statistics["action"]["std"][FZ_INDEX]
    with pytest.raises(ValueError, match="force_label"):
        DemonstrationDataset(store_path, force_label="wished")


def test_the_loss_counts_only_the_weighted_actions():
    from ultradp.models.policy_net import weighted_mse

    target = torch.zeros(2, 4, 15)
    prediction = target.clone()
    prediction[0, 3] = 10.0  # a large error on one action only
    weight = torch.ones(2, 4)
    assert weighted_mse(prediction, target, weight) > 10.0
    weight[0, 3] = 0.0
    assert weighted_mse(prediction, target, weight) == 0.0
    assert weighted_mse(prediction, target, None) == torch.nn.functional.mse_loss(prediction, target)
