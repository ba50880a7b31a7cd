"""The episode recorder: one schema, incremental, deterministic, readable after a crash."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from ultradp.data import episode as episode_module
from ultradp.data.episode import SCHEMA, Episode, EpisodeWriter, WriterProcess
from ultradp.policies.scripted import ScriptedConfig, ScriptedPolicy
from ultradp.scan import run_scan
from ultradp.sim.env import EnvConfig, Observation
from ultradp.sim.truth import FrameTruth

ROOT = Path(__file__).resolve().parents[1]
SHORT = ScriptedConfig(sweep_length_m=0.01, settle_s=0.5)


def _scan(subject, path, seed=7, writer_process=None):
    return run_scan(subject, ScriptedPolicy(SHORT), EnvConfig(), seed, path, writer_process=writer_process)


@pytest.fixture
def writer_process():
    process = WriterProcess()
    yield process
    process.close()


def test_a_scan_records_every_stream_with_its_metadata(subject, tmp_path):
    summary = _scan(subject, tmp_path / "e.zarr")
    episode = Episode(tmp_path / "e.zarr")
    assert episode.complete and episode.attrs["schema"] == SCHEMA
    assert episode.attrs["end_reason"] == summary["end_reason"] == "policy_stop"
    assert episode.attrs["subject"]["id"] == "default" and episode.attrs["seed"] == 7
    assert episode.attrs["policy"]["name"] == "scripted" and episode.attrs["policy"]["config"]["sweep_length_m"] == 0.01
    assert set(episode.attrs["placement"]) == {"x_m", "y_m", "yaw_rad", "head_turn_rad"}
    assert episode.attrs["software_version"] and episode.attrs["created_at"].endswith("Z")
    n = len(episode)
    t = episode["obs/t"]
    np.testing.assert_allclose(np.diff(t[:-1]), 0.1, atol=1e-9)
    assert t[-1] == pytest.approx(summary["duration_s"], abs=1e-6)
    for name, shape in [("obs/us", (128, 128)), ("obs/rgb", (128, 128, 3)), ("obs/pose", (9,)),
                        ("obs/wrench", (6,)), ("action/executed", (15,))]:  # fmt: skip
        assert episode[name].shape == (n, *shape)
    assert episode.rgbd.shape == (n, 128, 128, 4) and episode.rgbd[..., 3].max() < 0.2
    traces = episode["trace/t"]
    assert len(traces) == pytest.approx(summary["duration_s"] * 100, abs=2)
    assert episode["trace/true_fz_n"].max() == pytest.approx(summary["true_max_fz_n"], abs=1e-3)
    executed = episode["action/executed"]
    assert np.isfinite(executed[:, 0]).sum() > 10  # actions were executed ...
    assert np.isnan(executed[-1, 0])  # ... but none after the last observation
    assert len(episode["chunks/t"]) >= 3 and episode["chunks/accepted"].all()


def test_two_runs_with_one_seed_give_identical_episodes(subject, tmp_path, writer_process):
    _scan(subject, tmp_path / "a.zarr")
    _scan(subject, tmp_path / "b.zarr", writer_process=writer_process)  # written by the other process, identically
    a, b = Episode(tmp_path / "a.zarr"), Episode(tmp_path / "b.zarr")
    for name, values in a.arrays().items():
        np.testing.assert_array_equal(values, b[name], err_msg=name)
    volatile = {"created_at", "ended_at", "summary"}
    assert {k: v for k, v in a.attrs.items() if k not in volatile} == {
        k: v for k, v in b.attrs.items() if k not in volatile
    }
    assert a.attrs["summary"] | {"episode": None} == b.attrs["summary"] | {"episode": None}


def _observation(t: float) -> Observation:
    return Observation(t, np.zeros((8, 8), np.uint8), np.zeros((4, 4, 4), np.float32), np.ones(9), np.zeros(6))


TRUTH = FrameTruth(True, 63.5, 0.0, 0.015, 0.05, -0.02, False, 1.0)


class _Clock:
    """The recorder's wall clock, advanced only by the test (a loaded machine cannot move it)."""

    def __init__(self):
        self.now = 1000.0

    def monotonic(self):
        return self.now


@pytest.mark.parametrize("in_process", [False, True], ids=["thread", "writer-process"])
def test_rows_are_committed_every_simulated_second(tmp_path, in_process, request, monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(episode_module, "time", clock)
    process = request.getfixturevalue("writer_process") if in_process else None
    writer = EpisodeWriter(tmp_path / "w.zarr", {"seed": 1}, (8, 8), (4, 4), 16, process)
    for k in range(25):
        writer.add_observation(_observation(round(0.1 * k, 9)), np.zeros(15), TRUTH)
        writer.wait()  # the files are written in the background
        committed = Episode(tmp_path / "w.zarr").committed["obs/t"]
        assert committed >= k + 1 - 10  # never more than a second behind
    assert Episode(tmp_path / "w.zarr").committed["obs/t"] == 21  # flushed at t = 1.0 and 2.0
    clock.now += 1.0  # a second of wall time without a simulated one (a paced loop that lags)
    writer.add_observation(_observation(2.5), np.zeros(15), TRUTH)
    writer.wait()
    assert Episode(tmp_path / "w.zarr").committed["obs/t"] == 26


def test_a_failed_background_write_raises_in_the_scans_thread(tmp_path, monkeypatch):
    writer = EpisodeWriter(tmp_path / "f.zarr", {"seed": 1}, (8, 8), (4, 4), 16)
    writer.add_observation(_observation(0.0), np.zeros(15), TRUTH)

    def full_disk(self, shape):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(type(writer.group["obs/t"]), "resize", full_disk)
    writer.flush(wait=False)  # the write fails in the writer's thread ...
    with pytest.raises(OSError, match="a write failed") as raised:
        writer.wait()  # ... and is raised here
    assert "No space left" in str(raised.value.__cause__)
    assert Episode(tmp_path / "f.zarr").committed["obs/t"] == 0  # the episode still opens


def test_a_failed_write_in_the_writer_process_raises_in_the_scans_thread(tmp_path, writer_process):
    writer = EpisodeWriter(tmp_path / "g.zarr", {"seed": 1}, (8, 8), (4, 4), 16, writer_process)
    writer.add_observation(_observation(0.5), np.zeros(15), TRUTH)  # not the fill value: its chunk is written
    writer.flush()
    assert Episode(tmp_path / "g.zarr").committed["obs/t"] == 1
    chunks = tmp_path / "g.zarr" / "obs" / "t" / "c"
    shutil.rmtree(chunks)
    chunks.write_text("")  # the chunks' folder is a file now: the next write of obs/t fails
    writer.add_observation(_observation(0.6), np.zeros(15), TRUTH)
    writer.flush(wait=False)  # queued: the loop does not wait ...
    with pytest.raises(OSError, match="a write failed") as raised:
        writer.wait()  # ... and the failure is raised here
    assert isinstance(raised.value.__cause__, OSError)  # as the process raised it
    later = EpisodeWriter(tmp_path / "h.zarr", {"seed": 2}, (8, 8), (4, 4), 16, writer_process)
    later.add_observation(_observation(0.0), np.zeros(15), TRUTH)
    later.flush()  # the process goes on with the next episode
    assert Episode(tmp_path / "h.zarr").committed["obs/t"] == 1


def test_a_writer_process_that_died_is_a_failed_write(tmp_path, writer_process):
    writer = EpisodeWriter(tmp_path / "k.zarr", {"seed": 1}, (8, 8), (4, 4), 16, writer_process)
    os.kill(writer_process.pid, signal.SIGKILL)
    writer.add_observation(_observation(0.0), np.zeros(15), TRUTH)
    with pytest.raises(OSError, match="a write failed") as raised:
        writer.flush()
    assert "exited" in str(raised.value.__cause__)
    assert Episode(tmp_path / "k.zarr").committed["obs/t"] == 0  # the episode still opens


def test_an_existing_episode_is_never_overwritten(tmp_path):
    EpisodeWriter(tmp_path / "x.zarr", {}, (8, 8), (4, 4), 16)
    with pytest.raises(FileExistsError):
        EpisodeWriter(tmp_path / "x.zarr", {}, (8, 8), (4, 4), 16)


def test_a_killed_scan_leaves_a_readable_episode(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    process = subprocess.Popen(
        [sys.executable, "-m", "ultradp.cli", "scan", "--policy", "scripted", "--out", str(tmp_path), "--seed", "3"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    path = tmp_path / "default-scripted-seed3.zarr"
    seen, deadline = 0, time.monotonic() + 120
    try:
        while seen < 40:
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "the scan did not record 4 s in time"
            time.sleep(0.05)
            try:
                seen = json.loads((path / "zarr.json").read_text())["attributes"]["committed"]["obs/t"]
            except (FileNotFoundError, KeyError, json.JSONDecodeError):
                continue
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    episode = Episode(path)
    assert not episode.complete and episode.attrs["status"] == "recording"
    n = len(episode)
    assert n >= seen
    t = episode["obs/t"]
    np.testing.assert_allclose(t, 0.1 * np.arange(n), atol=1e-9)
    rotation = episode["obs/pose"][:, 3:6]
    np.testing.assert_allclose(np.linalg.norm(rotation, axis=1), 1.0, atol=1e-9)  # no unwritten rows
    traces = episode["trace/t"]
    assert len(traces) >= 10 * (n - 10) and np.all(np.diff(traces) > 0)
    zarr.open_group(str(path), mode="r")  # and zarr itself opens it
