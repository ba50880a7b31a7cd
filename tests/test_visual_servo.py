"""The visual-servoing baseline: its model's calibration and its finite-state scan."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ultradp.geometry import pose9_from_transform, rot_x, rot_z, transform
from ultradp.models.landmark import Landmark
from ultradp.policies.registry import make_policy
from ultradp.policies.settings import VSConfig
from ultradp.policies.visual_servo import (
    CALIBRATED,
    PARAMETERS_PATH,
    VisualServoPolicy,
    calibrate,
    episode_model,
    read_parameters,
)
from ultradp.sim.env import Observation
from ultradp.sim.population import subject_set

HOME_R = rot_z(0.3) @ rot_x(math.pi)  # probe z down into the skin


class FakeEpisode:
    """What calibration reads of an episode: poses, contact, the stop time, the subject, the image
    plane's height along the neck (here 30 mm at contact)."""

    def __init__(self, subject: str, contact_xyz, ascent_xy, end_reason="policy_stop", neck_length_m=0.1):
        n, touch, stop = 60, 20, 50
        home = np.array([0.6, 0.0, 0.5])
        local = np.zeros((n, 3))
        local[touch:] = contact_xyz
        for k in range(touch, stop + 1):  # a straight ascent from the contact point to the stop
            local[k, :2] = np.asarray(contact_xyz[:2]) + np.asarray(ascent_xy) * (k - touch) / (stop - touch)
        local[stop + 1 :] = local[stop]
        self.arrays = {
            "obs/pose": np.stack([pose9_from_transform(transform(HOME_R, home + HOME_R @ p)) for p in local]),
            "gt/contact_fraction": np.where(np.arange(n) >= touch, 1.0, 0.0),
            "obs/t": np.arange(n) * 0.1,
            "gt/plane_s_m": 0.01 + 0.001 * np.arange(n),
        }
        self.attrs = {
            "subject": {"id": subject, "neck_length_m": neck_length_m},
            "end_reason": end_reason,
            "summary": {"stop_t_s": stop * 0.1},
        }
        self.path = Path(f"{subject}.zarr")

    def __getitem__(self, name):
        return self.arrays[name]


def test_one_demonstration_gives_its_model_in_the_home_probe_frame():
    model = episode_model(FakeEpisode("train-01", (-0.004, 0.002, 0.03), (0.045, 0.009)))
    assert model["target_offset_x_m"] == pytest.approx(-0.004) and model["target_offset_y_m"] == pytest.approx(0.002)
    assert model["z_offset_m"] == pytest.approx(0.03)
    assert model["neck_length_m"] == pytest.approx(0.1 - 0.03)  # from the image plane at contact to the neck's top
    assert model["artery_angle_rad"] == pytest.approx(math.atan2(0.009, 0.045))


def test_calibration_averages_per_subject_then_over_subjects():
    episodes = [
        FakeEpisode("train-01", (0.0, 0.0, 0.03), (0.04, 0.0), neck_length_m=0.07),
        FakeEpisode("train-01", (0.0, 0.0, 0.03), (0.06, 0.0), neck_length_m=0.09),  # train-01: 50 mm on average
        FakeEpisode("train-02", (0.0, 0.0, 0.03), (0.03, 0.0), neck_length_m=0.06),
        FakeEpisode("train-02", (0.0, 0.0, 0.03), (0.2, 0.0), end_reason="did_not_stop"),
    ]
    result = calibrate(episodes, {"train-01", "train-02"})
    assert result["parameters"]["neck_length_m"] == pytest.approx((0.05 + 0.03) / 2)  # not (0.04+0.06+0.03)/3
    assert result["calibration"]["subjects"] == ["train-01", "train-02"] and result["calibration"]["episodes"] == 3
    assert set(result["parameters"]) == set(CALIBRATED)


def test_calibration_refuses_a_subject_outside_the_training_set():
    training = {s.id for s in subject_set("train")}
    episodes = [
        FakeEpisode("train-01", (0.0, 0.0, 0.03), (0.04, 0.0)),
        FakeEpisode("unseen-f1", (0.0, 0.0, 0.03), (0.04, 0.0)),
    ]
    with pytest.raises(ValueError, match="'unseen-f1', not a training subject"):
        calibrate(episodes, training)


def test_the_shipped_model_was_calibrated_on_training_subjects_only():
    document = read_parameters(PARAMETERS_PATH)
    training = {s.id for s in subject_set("train")}
    assert document["calibration"]["subjects"] and set(document["calibration"]["subjects"]) <= training
    VSConfig.from_dict(document["parameters"])  # valid settings
    for record in document["tuning"]:  # tuned on the validation population only
        assert record["set"] == "validation"


class StubDetector:
    """Finds the artery at ``column`` (or nowhere); the bifurcation in view with ``bifurcation``."""

    shape = (128, 128)

    def __init__(self, column=None, bifurcation=0.0):
        self.column, self.bifurcation = column, bifurcation
        self.frames = 0  # frames read

    def detect_batch(self, frames):
        self.frames += len(frames)
        found = self.column is not None
        return [Landmark(found, self.column, float(found), self.bifurcation, -0.015) for _ in frames]


def _obs(t, position, fz=0.0):
    pose = pose9_from_transform(transform(HOME_R, np.asarray(position, float)))
    return Observation(
        t, np.zeros((128, 128), np.uint8), np.zeros((8, 8, 4), np.float32), pose, np.array([0, 0, fz, 0, 0, 0], float)
    )


def test_the_scan_aligns_approaches_settles_ascends_and_stops_after_the_neck_length():
    cfg = VSConfig(target_offset_x_m=0.0, target_offset_y_m=0.0, neck_length_m=0.02, settle_s=0.5, servo_gain=0.0)
    vs = VisualServoPolicy(cfg, landmark=StubDetector())
    home = np.array([0.6, 0.0, 0.5])
    out = vs.act([_obs(0.0, home)])  # already over the target: approach, requesting the force
    assert vs.phase == "approach" and out.actions[0, 11] == cfg.force_n and not out.done
    down = home + HOME_R @ [0, 0, 0.03]
    vs.act([_obs(1.0, down, fz=2.4)])
    assert vs.phase == "settle"
    vs.act([_obs(1.6, down, fz=2.5)])
    out = vs.act([_obs(1.7, down, fz=2.5)])
    assert vs.phase == "ascend" and out.actions[0, 0] == pytest.approx(cfg.speed_m_s * 0.1)
    assert not vs.act([_obs(5.0, down + HOME_R @ [0.019, 0, 0], fz=2.5)]).done
    assert vs.act([_obs(6.0, down + HOME_R @ [0.021, 0, 0], fz=2.5)]).done
    assert vs.diagnostics() == {"stop": "neck length"}  # never saw the bifurcation: up to the model's top


def test_the_bifurcation_ends_the_ascent_on_its_stop_frames_th_frame_after_the_minimum_time():
    cfg = VSConfig(target_offset_x_m=0.0, target_offset_y_m=0.0, settle_s=0.0, stop_frames=3, min_scan_s=2.0)
    detector = StubDetector(column=63.5)
    vs = VisualServoPolicy(cfg, landmark=detector)
    home = np.array([0.6, 0.0, 0.5])
    history: list[Observation] = []

    def frame(t: float, fz: float) -> bool:  # one new observation every 0.1 s, the latest 16 shown
        history.append(_obs(t, home, fz))
        return vs.act(history[-16:]).done

    assert not any(frame(0.1 * k, 0.0) for k in range(5))  # in the air
    assert not any(frame(0.1 * k, 2.5) for k in range(5, 30))  # contact at 0.5 s, no bifurcation
    assert vs.phase == "ascend" and detector.frames == 30  # every frame read once (the approach's backlog too)
    detector.bifurcation = 0.9  # in view from 3.0 s on: 2.5 s in contact
    assert [frame(3.0 + 0.1 * k, 2.5) for k in range(3)] == [False, False, True]
    assert vs.diagnostics() == {"stop": "bifurcation"}
    vs, history = VisualServoPolicy(cfg, landmark=StubDetector(column=63.5, bifurcation=0.9)), []  # always in view
    frame(0.0, 0.0)
    done = [frame(0.5 + 0.1 * k, 2.5) for k in range(25)]
    assert done.index(True) == 20  # the first frame 2 s after contact (0.5 s), not before


def test_servoing_moves_towards_the_detected_artery_and_a_missing_skin_ends_the_scan():
    cfg = VSConfig(target_offset_x_m=0.0, target_offset_y_m=0.0, settle_s=0.0, servo_gain=1.0)
    vs = VisualServoPolicy(cfg, landmark=StubDetector(column=63.5 + 10))  # 10 columns to +y
    home = np.array([0.6, 0.0, 0.5])
    vs.act([_obs(0.0, home)])
    vs.act([_obs(1.0, home, fz=2.5)])  # contact
    vs.act([_obs(1.1, home, fz=2.5)])  # settled
    out = vs.act([_obs(1.2, home, fz=2.5)])
    assert vs.phase == "ascend"
    per_chunk = out.actions[: cfg.n_exec, 1].sum()
    assert per_chunk == pytest.approx(10 * vs.spacing_m)  # the whole Δy* with gain 1
    lost = VisualServoPolicy(cfg, landmark=StubDetector())
    lost.act([_obs(0.0, home)])
    assert lost.act([_obs(5.0, home + HOME_R @ [0, 0, cfg.z_offset_m + cfg.z_margin_m + 0.001])]).done
    assert lost.diagnostics() == {"stop": "no skin"}


def test_a_non_finite_pose_while_ascending_is_refused_not_commanded():
    cfg = VSConfig(target_offset_x_m=0.0, target_offset_y_m=0.0, settle_s=0.0)
    vs = VisualServoPolicy(cfg, landmark=StubDetector(column=70.0))
    home = np.array([0.6, 0.0, 0.5])
    vs.act([_obs(0.0, home)])
    vs.act([_obs(1.0, home, fz=2.5)])
    assert vs.act([_obs(1.1, home, fz=2.5)]).actions is not None
    broken = _obs(1.2, home, fz=2.5)
    broken.pose[:3] = np.nan
    out = vs.act([broken])
    assert out.actions is None and not out.done and vs.last_diagnostics["refused"] == "non-finite observation"


def test_vs_takes_validated_settings_by_spec(tmp_path):
    vs = make_policy("vs:servo_gain=1.5")
    assert vs.name == "vs:servo_gain=1.5" and vs.config.servo_gain == 1.5
    assert vs.config.neck_length_m == read_parameters()["parameters"]["neck_length_m"]
    with pytest.raises(ValueError, match="servo_gain"):
        make_policy("vs:servo_gain=7")
    bad = tmp_path / "vs.json"
    bad.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a visual-servoing parameters document"):
        read_parameters(bad)


def test_the_servo_gain_changes_the_closed_loop_scan(tmp_path):
    """Closed loop on a validation subject whose artery runs off the model's heading: without the
    servo term the artery drifts off the image centre, with gain 1.5 it is held near it,
    and the two scans take different paths (a servo term that never engaged would give one)."""
    from ultradp.data.episode import Episode
    from ultradp.scan import run_scan, scan_config
    from ultradp.sim.env import EnvConfig, StartPlacement

    subject = subject_set("validation")[3]
    paths, drift = {}, {}
    for gain in (0.0, 1.5):
        vs = make_policy(f"vs:servo_gain={gain}")
        config = scan_config(vs, EnvConfig(start=StartPlacement(mode="placed")))
        run_scan(subject, vs, config, 0, tmp_path / f"g{gain}.zarr")
        episode = Episode(tmp_path / f"g{gain}.zarr")
        paths[gain] = np.asarray(episode["obs/pose"])[:, :3]
        drift[gain] = float(np.nanmean(np.abs(episode["gt/cca_lateral_m"])))
        assert episode.attrs["policy_diagnostics"]["stop"] in ("bifurcation", "neck length")  # it ended the scan
    n = min(len(p) for p in paths.values())
    assert np.abs(paths[0.0][:n] - paths[1.5][:n]).max() > 0.005
    assert drift[1.5] < 0.5 * drift[0.0] and drift[1.5] < 0.005, drift
