"""The ``ultradp`` command and the benchmark script run end to end."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ultradp.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_scene_command_presses_the_probe_and_reports(tmp_path, capsys):
    assert main(["scene", "--hold-s", "0.3", "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["subject"] == "default"
    assert summary["contact_fraction"] > 0.5
    assert 0.5 < summary["true_contact_force_n"] < 8.0
    assert abs(summary["measured_fz_n_mean_last_100ms"] - summary["true_contact_force_n"]) < 0.3
    assert summary["robot_contacts"] == []
    assert (tmp_path / "wrist_camera.png").stat().st_size > 1000


def test_scene_command_rejects_a_bad_subject_naming_the_field(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    document = json.loads((ROOT / "ultradp/sim/subjects/default.json").read_text())
    document["bmi"] = 80
    bad.write_text(json.dumps(document))
    assert main(["scene", "--subject", str(bad), "--out", str(tmp_path)]) == 2
    assert "bmi = 80 is out of range; allowed 16 ≤ bmi ≤ 40" in capsys.readouterr().err


@pytest.mark.slow  # the benchmark's own start-up and rollout, ≈ 80 s: make test-slow
def test_sim_speed_benchmark_writes_its_table_and_json(tmp_path):
    out = tmp_path / "sim_speed.json"
    result = subprocess.run(
        [sys.executable, "benchmarks/sim_speed.py", "--steps", "200", "--frames", "10", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "physics_step_us" in result.stdout and "render_ms" in result.stdout
    figures = json.loads(out.read_text())
    assert figures["physics_step_us"] > 0 and figures["render_ms"] > 0
    assert figures["render_size"] == [128, 128]


def test_tissue_command_tabulates_the_response(capsys):
    assert main(["tissue"]) == 0
    out = capsys.readouterr().out
    assert "tissue_stiffness_n_per_m = 1200" in out
    assert "3.0 N   10°" in out and "/ 64" in out


def _scan_cli(*args):  # a process of its own: what a terminal (not) attached shows
    return subprocess.run(
        [sys.executable, "-m", "ultradp.cli", "scan", *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )


def test_scan_command_records_and_prints_a_json_summary_last(tmp_path):
    config = tmp_path / "fast.json"
    config.write_text(json.dumps({"n_exec": 8, "scene": {"camera": {"width": 64, "height": 64}}}))
    result = _scan_cli("--policy", "scripted", "--out", str(tmp_path / "out"), "--seed", "2", "--config", str(config))
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert {"duration_s", "mean_fz_n", "max_fz_n", "safety_events", "end_reason", "episode"} <= set(summary)
    assert summary["end_reason"] == "policy_stop" and summary["safety_events"] == []
    assert 1.5 < summary["mean_fz_n"] < 3.5 and summary["max_fz_n"] < 8.0
    assert Path(summary["episode"]).name == "default-scripted-seed2.zarr"
    assert Path(summary["episode"]).is_dir()
    assert "it/s" not in result.stderr  # no progress bar when stderr is not a terminal


@pytest.mark.parametrize(
    ("document", "named"),
    [({"controller": {"force_gain": 99}}, "controller.force_gain = 99 is out of range; allowed 0 ≤ force_gain ≤ 5"),
     ({"safety": {"abort_force": 10}}, "safety.abort_force: unknown field"),
     ({"n_exec": "4"}, "n_exec: Input should be a valid integer")],
)  # fmt: skip
def test_scan_with_a_bad_configuration_exits_2_and_writes_nothing(tmp_path, capsys, document, named):
    config = tmp_path / "bad.json"
    config.write_text(json.dumps(document))
    assert main(["scan", "--out", str(tmp_path / "out"), "--config", str(config)]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_scan_with_a_bad_subject_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    document = json.loads((ROOT / "ultradp/sim/subjects/default.json").read_text())
    document["neck_length_m"] = 0.5
    bad.write_text(json.dumps(document))
    assert main(["scan", "--subject", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "neck_length_m = 0.5 is out of range" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    assert main(["scan", "--policy", "nobody", "--out", str(tmp_path / "out")]) == 2
    assert "unknown policy 'nobody'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_us_sweep_writes_a_montage_and_an_h264_video(tmp_path, capsys):
    import av
    import cv2

    assert main(["us-sweep", "--subject", "train-03", "--out", str(tmp_path), "--frames", "12"]) == 0
    result = json.loads(capsys.readouterr().out)
    montage = cv2.imread(result["montage"])
    assert montage.shape == (512, 2048, 3) and montage.std() > 20
    with av.open(result["video"]) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert sum(1 for _ in container.decode(stream)) == 12


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (["--policy", "nobody"], "unknown policy 'nobody'"),
        (["--policy", "vs:servo_gain=9"], "servo_gain"),
        (["--subjects", "everyone"], "unknown subject set 'everyone'"),
    ],
)
def test_eval_with_bad_input_exits_2_before_any_rollout(tmp_path, capsys, args, reason):
    assert main(["eval", *args, "--out", str(tmp_path / "out")]) == 2
    assert reason in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_eval_with_an_invalid_population_names_the_field(tmp_path, capsys):
    document = json.loads((ROOT / "ultradp/sim/populations/validation.json").read_text())
    document["female_fraction"] = 1.7
    bad = tmp_path / "population.json"
    bad.write_text(json.dumps(document))
    assert main(["eval", "--population", str(bad), "--policy", "scripted", "--out", str(tmp_path / "out")]) == 2
    assert "female_fraction" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_ship_and_calibrate_vs_refuse_missing_inputs_and_write_nothing(tmp_path, capsys):
    assert main(["ship", str(tmp_path / "no-run")]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
    out = tmp_path / "vs.json"
    assert main(["calibrate-vs", "--episodes", str(tmp_path), "--out", str(out)]) == 2
    assert "no recorded episodes" in capsys.readouterr().err and not out.exists()
    assert main(["ship", str(tmp_path / "no-run"), "--checkpoint", "best"]) == 2  # best needs its evaluation
    assert "give --along-training" in capsys.readouterr().err


def test_inherit_refuses_what_is_not_a_shipped_learned_policy_and_changes_nothing(capsys):
    from ultradp.policies.registry import checkpoint_path

    before = checkpoint_path("ultradp-no-wrench").read_bytes()
    assert main(["inherit", "ultradp-no-wrench", "vs"]) == 2
    assert "'vs' is not a shipped learned policy" in capsys.readouterr().err
    assert main(["inherit", "ultradp"]) == 2
    assert "cannot take over its own settings" in capsys.readouterr().err
    assert checkpoint_path("ultradp-no-wrench").read_bytes() == before
