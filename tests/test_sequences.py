"""Training windows, augmentation and normalisation."""

import numpy as np

from ultradp.control.actions import IDENTITY_POSE
from ultradp.data.sequences import AffineNormalizer, SequenceSampler, augment_poses
from ultradp.geometry import pose9_from_transform, relative_pose, rot_x, transform, transform_from_pose9


def _episode_data(lengths):
    rows = sum(lengths)
    action = np.zeros((rows, 15))
    action[:, :9] = IDENTITY_POSE
    action[:, 0] = np.arange(rows)  # each action names its row
    action[:, 11] = 2.0 + 0.01 * np.arange(rows)
    return {"action": action, "pose": np.arange(rows, dtype=float)[:, None].repeat(9, 1)}


def test_windows_pad_at_both_ends_of_each_episode():
    lengths = [5, 7]
    sampler = SequenceSampler(np.cumsum(lengths), n_obs=2, horizon=4)
    data = _episode_data(lengths)
    assert len(sampler) == 12
    first = sampler.sample(0, data, ("pose",))  # start of episode 0: the first frame repeated
    np.testing.assert_array_equal(first["pose"][:, 0], [0, 0])
    second_start = sampler.sample(5, data, ("pose",))  # start of episode 1: never reaches into episode 0
    np.testing.assert_array_equal(second_start["pose"][:, 0], [5, 5])
    end = sampler.sample(3, data, ("pose",))  # near the end of episode 0 (rows 0–4)
    np.testing.assert_array_equal(end["action"][:2, 0], [3, 4])
    np.testing.assert_array_equal(end["action"][2:, :9], np.tile(IDENTITY_POSE, (2, 1)))  # no motion after the end
    np.testing.assert_array_equal(end["action"][2:, 11], data["action"][4, 11])  # the last wrench held
    inside = sampler.sample(7, data, ("pose",))
    np.testing.assert_array_equal(inside["action"][:, 0], [7, 8, 9, 10])
    np.testing.assert_array_equal(inside["pose"][:, 0], [6, 7])


def test_augmentation_keeps_relative_actions_consistent():
    rng = np.random.default_rng(3)
    T = transform(np.eye(3), np.array([0.6, 0.0, 0.45]))
    poses = []
    for _ in range(20):
        T = T @ transform(rot_x(0.02), np.array([0.001, 0.0004, 0.0]))
        poses.append(pose9_from_transform(T))
    poses = np.array(poses)
    moved = augment_poses(poses, rng)
    assert np.abs(moved[:, :3] - poses[:, :3]).max() > 1e-3  # the trajectory did move
    for k in range(len(poses) - 1):
        original = relative_pose(transform_from_pose9(poses[k]), transform_from_pose9(poses[k + 1]))
        augmented = relative_pose(transform_from_pose9(moved[k]), transform_from_pose9(moved[k + 1]))
        np.testing.assert_allclose(augmented, original, atol=1e-12)


def test_min_max_normalisation():
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 5, size=(100, 15))
    x[:, 10] = 0.7  # a near-constant dimension
    x[:, 3:9] = rng.uniform(-1, 1, size=(100, 6))
    norm = AffineNormalizer.min_max(x.min(0), x.max(0))
    y = norm.normalize(x)
    free = [i for i in range(15) if i not in range(3, 9) and i != 10]
    np.testing.assert_allclose(y[:, free].min(0), -1.0)
    np.testing.assert_allclose(y[:, free].max(0), 1.0)
    np.testing.assert_allclose(y[:, 10], 0.0)  # only shifted
    np.testing.assert_array_equal(y[:, 3:9], x[:, 3:9])  # the 6-D rotation untouched
    np.testing.assert_allclose(norm.unnormalize(y), x, atol=1e-12)


def test_standard_normalisation():
    rng = np.random.default_rng(1)
    x = rng.normal(0.2, 3e-4, size=(500, 15))
    x[:, 4] = 1.0  # a constant dimension
    norm = AffineNormalizer.standard(x.mean(0), x.std(0))
    y = norm.normalize(x)
    live = [i for i in range(15) if i != 4]
    np.testing.assert_allclose(y[:, live].mean(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(y[:, live].std(0), 1.0, atol=1e-9)
    np.testing.assert_allclose(y[:, 4], 0.0)  # only shifted
    np.testing.assert_allclose(norm.unnormalize(y), x, atol=1e-12)
