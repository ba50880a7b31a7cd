"""The episode store (replay buffer) and dataset generation."""

import json

import numpy as np
import pytest

from ultradp.data.episode import Episode
from ultradp.data.store import ReplayBuffer, StoreError, episode_pairs
from ultradp.eval.harness import trial_code_sha256
from ultradp.generate import _open_store, dataset_manifest, generate
from ultradp.geometry import matrix_from_rot6d, rot6d_from_matrix, transform_from_pose9
from ultradp.policies.expert import ExpertPolicy
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig


@pytest.fixture(scope="module")
def episodes(tmp_path_factory, subject):
    folder = tmp_path_factory.mktemp("episodes")
    paths = []
    for seed in (0, 1):
        path = folder / f"e{seed}.zarr"
        run_scan(subject, ExpertPolicy(), EnvConfig(mode="data_collection"), seed, path)
        paths.append(path)
    return paths


def test_episode_ends_and_metadata_agree(episodes, tmp_path):
    store = ReplayBuffer.create(tmp_path / "r.zarr")
    for path in episodes:
        store.append(*episode_pairs(Episode(path)))
    store = ReplayBuffer.open(tmp_path / "r.zarr")
    lengths = np.diff(np.r_[0, store.episode_ends])
    assert store.n_episodes == 2 and [e["length"] for e in store.episodes] == lengths.tolist()
    assert store.n_rows == sum(lengths) and store.partial_rows() == 0
    for i, meta in enumerate(store.episodes):
        rows = store.episode(i)
        assert len(rows["action"]) == lengths[i] and meta["seed"] == i and meta["policy"]["name"] == "expert"
        assert rows["us"].dtype == np.uint8 and rows["rgb"].shape[1:] == (128, 128, 3)
        logged = Episode(episodes[i]).attrs["policy_diagnostics"]["lapses"]
        assert meta["lapses_t"] == [lapse["t"] for lapse in logged]  # the lapses that began during the scan
        assert all(0.0 < t < rows["t"][-1] + 5.0 for t in meta["lapses_t"])
    commanded, measured = store.array("commanded_fz")[:], store.array("wrench")[:, 2]
    assert np.isfinite(commanded).all() and 1.0 <= np.median(commanded[measured > 1.0]) <= 5.5  # the expert's request
    assert np.std(np.diff(commanded[measured > 1.0])) < np.std(np.diff(measured[measured > 1.0]))  # no sensor noise


def test_chaining_the_stored_actions_reconstructs_the_trajectory(episodes):
    rows, _ = episode_pairs(Episode(episodes[0]))
    T = transform_from_pose9(rows["pose"][0])
    for k, action in enumerate(rows["action"][:-1]):
        T = T @ transform_from_pose9(action[:9])
        np.testing.assert_allclose(T, transform_from_pose9(rows["pose"][k + 1]), atol=1e-9)
    np.testing.assert_array_equal(rows["action"][:, 9:], rows["wrench"])  # w_t, recorded at t


def test_the_six_d_rotation_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        np.testing.assert_allclose(matrix_from_rot6d(rot6d_from_matrix(R)), R, atol=1e-12)


def test_a_writer_killed_mid_episode_leaves_earlier_episodes_intact(episodes, tmp_path):
    store = ReplayBuffer.create(tmp_path / "r.zarr")
    rows, meta = episode_pairs(Episode(episodes[0]))
    store.append(rows, meta)
    # The second episode's rows reach the disk, its commit never does.
    for key, values in episode_pairs(Episode(episodes[1]))[0].items():
        array = store.group[f"data/{key}"]
        array.resize((store.n_rows + len(values), *array.shape[1:]))
        array[store.n_rows :] = values
    reopened = ReplayBuffer.open(tmp_path / "r.zarr")
    assert reopened.n_episodes == 1 and reopened.partial_rows() > 0
    np.testing.assert_array_equal(reopened.episode(0)["action"], rows["action"])


def test_bad_stores_say_what_and_where(episodes, tmp_path):
    with pytest.raises(StoreError, match="no episode store at"):
        ReplayBuffer.open(tmp_path / "missing.zarr")
    with pytest.raises(StoreError, match="holds something else"):
        ReplayBuffer.open(episodes[0])  # an episode, not a store
    store = ReplayBuffer.create(tmp_path / "r.zarr")
    rows, meta = episode_pairs(Episode(episodes[0]))
    store.append(rows, meta)
    bad = dict(rows, us=rows["us"][:, :64])
    with pytest.raises(StoreError, match=r"observation 'us' has shape \[64, 128\]"):
        store.append(bad, meta)
    with pytest.raises(StoreError, match="no normalisation file at"):
        store.normalization()
    with pytest.raises(StoreError, match="already exists"):
        ReplayBuffer.create(tmp_path / "r.zarr")
    stats = json.loads(store.write_normalization().read_text())
    assert len(stats["action"]["min"]) == 15


@pytest.mark.slow  # two datasets, ≈ 2 min; one episode's determinism is test_episode's: make test-slow
def test_generating_twice_with_one_seed_gives_identical_data(tmp_path):
    a = generate(tmp_path / "a", "paper", 1, seed=3, workers=2)
    b = generate(tmp_path / "b", "paper", 1, seed=3, workers=2)
    assert a["episodes"] == b["episodes"] == 4 and a["pairs"] == b["pairs"]
    sa, sb = ReplayBuffer.open(tmp_path / "a/replay.zarr"), ReplayBuffer.open(tmp_path / "b/replay.zarr")
    for key in sa.attrs["keys"]:
        np.testing.assert_array_equal(sa.array(key)[:], sb.array(key)[:], err_msg=key)
    again = generate(tmp_path / "a", "paper", 1, seed=3, workers=2)  # resumes: nothing to do
    assert again["episodes"] == 4 and again["scans_per_minute"] is None
    with pytest.raises(StoreError, match="use --overwrite"):
        generate(tmp_path / "a", "paper", 1, seed=4, workers=2)


def test_a_dataset_recorded_by_other_code_is_not_resumed(tmp_path):
    manifest = dataset_manifest("paper", 1, 3, "expert")
    assert manifest["code_sha256"] == trial_code_sha256()
    _open_store(tmp_path / "d", {**manifest, "code_sha256": "0" * 64}, overwrite=False)  # recorded before an edit
    with pytest.raises(StoreError, match=f"'code_sha256': '{'0' * 64}'.*use --overwrite"):
        _open_store(tmp_path / "d", manifest, overwrite=False)
    assert _open_store(tmp_path / "d", manifest, overwrite=True).n_episodes == 0


def test_each_episode_in_the_store_carries_its_verdict(episodes):
    _, meta = episode_pairs(Episode(episodes[0]))
    assert meta["verdict"]["success"] in (True, False) and "failure" in meta["verdict"]
    assert Episode(episodes[0]).attrs["summary"]["verdict"]["success"] == meta["verdict"]["success"]
