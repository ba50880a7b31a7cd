"""Trials as Ray tasks (``--ray``): a local Ray cluster started here, as a user would start one
(``ray start --head``, token authentication on), gives the records the local process pool gives;
an address where no cluster answers is refused before anything on disk changes."""

import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from ultradp.cli import main
from ultradp.pools import RayUnavailable

RAY = Path(sys.executable).with_name("ray")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _closed_address() -> str:
    return f"127.0.0.1:{_free_port()}"  # bound a moment ago, listened on by nobody


@pytest.fixture(scope="module")
def ray_cluster():
    """A Ray head of two CPUs on this machine; yields its address (the token in the environment)."""
    pytest.importorskip("ray")
    port, token = _free_port(), secrets.token_hex(16)
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    env = {**os.environ, "RAY_AUTH_TOKEN": token}
    start = [str(RAY), "start", "--head", f"--port={port}", "--num-cpus=2", f"--temp-dir={temp}"]
    subprocess.run([*start, "--include-dashboard=false", "--disable-usage-stats"], env=env, check=True, timeout=120)
    saved = os.environ.get("RAY_AUTH_TOKEN")
    os.environ["RAY_AUTH_TOKEN"] = token  # this process joins as a client would
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([str(RAY), "stop", "--force"], env=env, timeout=120, capture_output=True)
        if saved is None:
            os.environ.pop("RAY_AUTH_TOKEN")
        else:
            os.environ["RAY_AUTH_TOKEN"] = saved
        shutil.rmtree(temp, ignore_errors=True)


def _records(folder: Path) -> list[str]:
    rows = [json.loads(line) for line in (folder / "trials.jsonl").read_text().splitlines()]
    return sorted(json.dumps(r, sort_keys=True) for r in rows)  # NaN-safe: compared as text


def test_an_evaluation_on_ray_writes_the_records_the_process_pool_writes(ray_cluster, tmp_path):
    """Four trials (the demonstrator's two references, the scripted scan's two) through the
    cluster, and the same four through two local processes: the same records, byte for byte;
    resumed on the cluster, nothing runs again."""
    from ultradp.eval.harness import evaluate
    from ultradp.sim.population import load_population

    subjects = load_population("combined-slim").subjects()[1:3]  # short scans: bifurcations 41 and 48 mm up
    evaluate(["scripted"], subjects, 1, seed=0, out=tmp_path / "local", workers=2)
    evaluate(["scripted"], subjects, 1, seed=0, out=tmp_path / "ray", ray=ray_cluster)
    local, on_ray = _records(tmp_path / "local"), _records(tmp_path / "ray")
    assert len(on_ray) == 4 and on_ray == local
    stamp = (tmp_path / "ray" / "trials.jsonl").stat().st_mtime_ns
    evaluate(["scripted"], subjects, 1, seed=0, out=tmp_path / "ray", ray=ray_cluster)
    assert (tmp_path / "ray" / "trials.jsonl").stat().st_mtime_ns == stamp


def test_a_ray_address_where_nothing_answers_is_refused_and_loses_nothing(tmp_path, capsys):
    """``--ray`` naming no cluster: a clear error that names the address, before the harness or
    the dataset generator touches the records, the store or (``--overwrite``) the folder."""
    pytest.importorskip("ray")
    from ultradp.eval.harness import evaluate
    from ultradp.generate import generate
    from ultradp.sim.population import subject_set

    address = _closed_address()
    records = tmp_path / "run" / "trials.jsonl"
    records.parent.mkdir()
    records.write_text('{"policy": "expert", "subject": "train-00", "seed": 0, "start": "placed"}\n')
    with pytest.raises(RayUnavailable, match=f"--ray {address}: no Ray cluster answers there"):
        evaluate(["expert"], subject_set("train")[:1], 1, 0, tmp_path / "run", ray=address)
    assert records.read_text().count("\n") == 1
    dataset = tmp_path / "data"
    (dataset / "episodes").mkdir(parents=True)
    (dataset / "dataset.json").write_text("{}")
    with pytest.raises(RayUnavailable, match=address):
        generate(dataset, "paper", 1, overwrite=True, ray=address)
    assert (dataset / "dataset.json").read_text() == "{}" and (dataset / "episodes").is_dir()
    assert main(["eval", "--policy", "expert", "--count", "1", "--out", str(tmp_path / "cli"), "--ray", address]) == 2
    assert f"error: --ray {address}: no Ray cluster answers there" in capsys.readouterr().err
    assert not (tmp_path / "cli" / "trials.jsonl").exists()
    assert main(["dataset", "generate", "--out", str(dataset), "--ray", "nowhere"]) == 2
    assert "expected auto or host:port" in capsys.readouterr().err
