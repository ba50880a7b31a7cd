"""The ``ultradp`` command.

``ultradp scan``: run one scan in lockstep, record the episode, print a one-line JSON summary.

``ultradp us-sweep``: ultrasound frames along a subject's neck, as a montage and a video.

``ultradp tissue``: tabulate a subject's probe–skin response (F/δ against the document's
stiffness, and how many array elements touch at a given force and roll).

``ultradp dataset generate``: expert demonstrations into an episode store (resumable).

``ultradp pretrain``: train the landmark network and write its checkpoint and model card;
``--evaluate`` measures a checkpoint (the shipped one by default) on unseen subjects' frames.
Both print a JSON line last.

``ultradp train --config NAME``: train UltraDP, an ablation or BC from a shipped recipe
(``ultradp/train/configs``) or a recipe file; ``--resume`` continues a run folder. Under
``torchrun`` it trains with DistributedDataParallel.

``ultradp eval``: registered policies closed-loop on a subject set (paired trials, judged),
resumable; prints the summary as JSON last. A learned policy may carry inference settings,
``--policy ultradp:kappa=1.0``.

``ultradp sensitivity RUN [RUN:policy+...]``: evaluations' figures band by band of each subject field
(success, failure types, landmark detection; the goal per band), into ``sensitivity.{json,md,png}``.

``ultradp open-loop``: recorded demonstrations fed to a policy, its chunks compared with what
followed (tracking, force and torque errors, force rate); prints JSON last.

``ultradp ship RUN``: a training run's checkpoint into the shipped weights with its model card
(``--inference-from ultradp``: an ablation takes over UltraDP's validated inference settings);
``ultradp inherit NAME …``: shipped policies take over those settings again once they change.

``ultradp reproduce``: the paper's Tables I–III, the large protocol and the shifted cohort from
the shipped checkpoints, into ``docs/results.md`` and ``docs/results.json`` (``--quick``: a
reduced plan); ``ultradp calibrate-vs``: the visual-servoing baseline's model from training
demonstrations.

``ultradp tune``: choose one setting of a learned policy (κ, the stopping threshold, …) or of
the visual-servoing baseline on the validation population and store it with the policy (the
shipped checkpoint and its model card, or ``weights/vs.json``).

``ultradp scene``: build the scene of a subject and trial seed, put the probe on the start of
the scan line (above the clavicle) pressed into the skin, let physics run while the robot
holds that posture, and print what the sensors report. It writes the wrist camera's frame.

``ultradp serve`` and ``ultradp tokens`` come from the console (``server.cli``), which adds them
through the ``ultradp.commands`` entry points.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib.metadata import entry_points
from pathlib import Path

import cv2
import numpy as np

from ultradp.control.joint_hold import JointHold
from ultradp.control.robot_model import RobotModel
from ultradp.sim.scene import Scene
from ultradp.sim.subject import Subject, SubjectDocumentError, load_subject


class UsageError(Exception):
    """Bad input from the command line: printed as ``error: …``, exit status 2."""


def _subject(args: argparse.Namespace) -> Subject:
    try:
        return load_subject(args.subject)
    except (SubjectDocumentError, KeyError) as error:
        raise UsageError(str(error).strip("'\"")) from None


def _scene(args: argparse.Namespace) -> int:
    subject = _subject(args)
    scene = Scene(subject, seed=args.seed)
    robot = RobotModel()
    start = scene.neck.probe_pose(args.height_m, scene.scan_line_angle_rad, args.indentation_m)
    ik = robot.inverse_kinematics(start)
    scene.reset(ik.q)
    hold = JointHold(robot, ik.q)
    steps = int(round(args.hold_s / 0.001))
    forces = np.empty(steps)
    t0 = time.perf_counter()
    for k in range(steps):
        state = scene.joint_state()
        scene.step(hold.torque(state.q, state.dq))
        forces[k] = scene.wrench_reading[2]
    step_us = (time.perf_counter() - t0) / max(steps, 1) * 1e6
    scene.render_camera()  # the first frame also creates the EGL context
    t0 = time.perf_counter()
    frame = scene.render_camera()
    render_ms = (time.perf_counter() - t0) * 1e3
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    depth8 = (np.clip(frame.depth / scene.camera.config.far_m, 0, 1) * 255).astype(np.uint8)
    image = np.hstack([frame.rgb[..., ::-1], cv2.cvtColor(depth8, cv2.COLOR_GRAY2BGR)])
    cv2.imwrite(str(out / "wrist_camera.png"), image)
    pose = scene.probe_pose()
    summary = {
        "subject": subject.id,
        "seed": args.seed,
        "placement": {key: round(value, 4) for key, value in vars(scene.placement).items()},
        "probe_position_m": pose[:3].round(4).tolist(),
        "true_contact_force_n": round(scene.true_contact_force_n(), 3),
        "measured_fz_n_mean_last_100ms": round(float(forces[-100:].mean()), 3),
        "contact_fraction": scene.contact.contact_fraction,
        "robot_contacts": [c.link + "-" + c.other for c in scene.robot_contacts],
        "sim_time_s": round(scene.time, 3),
        "physics_step_us": round(step_us, 1),
        "render_ms": round(render_ms, 2),
        "camera_image": str(out / "wrist_camera.png"),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        width = max(map(len, summary))
        for key, value in summary.items():
            print(f"{key:<{width}}  {value}")
    scene.close()
    return 0


def _tissue(args: argparse.Namespace) -> int:
    subject = _subject(args)
    scene = Scene(subject, seed=None)
    neck, theta = scene.neck, scene.scan_line_angle_rad
    zero = np.zeros(3)

    def contact(indentation_m: float, roll_rad: float = 0.0):
        pose = neck.probe_pose(args.height_m, theta, indentation_m, roll_rad=roll_rad)
        return scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero)

    def at_force(force_n: float, roll_rad: float) -> tuple[float, object]:
        lo, hi = 0.0, 0.03
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if contact(mid, roll_rad).wrench_probe[2] < force_n else (lo, mid)
        return mid, contact(mid, roll_rad)

    k = subject.tissue_stiffness_n_per_m
    print(
        f"subject {subject.id}: tissue_stiffness_n_per_m = {k:g}; "
        f"probe {args.height_m * 1000:.0f} mm above the clavicle"
    )
    print(f"{'indentation':>12} {'F_z (N)':>9} {'F/δ (N/m)':>10} {'F/δ / k':>8} {'contact':>8}")
    for mm in (1, 2, 3, 4, 5, 6, 8):
        c = contact(mm / 1000)
        print(
            f"{mm:>9} mm {c.wrench_probe[2]:>9.3f} {c.wrench_probe[2] / (mm / 1000):>10.0f} "
            f"{c.wrench_probe[2] / (mm / 1000) / k:>8.3f} {c.contact_fraction:>8.3f}"
        )
    print(f"{'force':>8} {'roll':>6} {'indentation':>12} {'elements in contact':>20}")
    for force, roll_deg in ((0.5, 0), (1.0, 0), (2.0, 0), (3.0, 0), (5.0, 0), (3.0, 10)):
        d, c = at_force(force, np.radians(roll_deg))
        n = len(c.element_contact)
        print(f"{force:>6.1f} N {roll_deg:>4}° {d * 1000:>9.2f} mm {int(c.element_contact.sum()):>14} / {n}")
    return 0


def _scan(args: argparse.Namespace) -> int:
    from ultradp.policies.registry import PRODUCT_POLICY, make_policy
    from ultradp.scan import ScanHooks, run_scan, scan_config
    from ultradp.sim.env import ConfigError, EnvConfig

    subject = _subject(args)
    try:
        config = EnvConfig.from_file(args.config) if args.config else EnvConfig()
    except ConfigError as error:
        raise UsageError(str(error)) from None
    except OSError as error:
        raise UsageError(f"cannot read configuration {args.config}: {error.strerror}") from None
    try:
        policy = make_policy(args.policy or PRODUCT_POLICY)
    except (KeyError, ValueError) as error:  # an unknown name, a missing or unfit checkpoint
        raise UsageError(str(error).strip("'\"")) from None
    if not (args.config and "mode" in json.loads(Path(args.config).read_text())):
        config = scan_config(policy, config)
    if args.start:
        config = config.model_copy(update={"start": config.start.model_copy(update={"mode": args.start})})
    out = Path(args.out)
    episode = out / f"{subject.id}-{policy.name}-seed{args.seed}.zarr"
    if episode.exists():
        raise UsageError(f"episode {episode} already exists; choose another --out or --seed")
    out.mkdir(parents=True, exist_ok=True)
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=config.max_duration_s, unit="sim s", bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s")

    def progress(env, obs) -> None:
        bar.update(obs.t - bar.n)

    summary = run_scan(subject, policy, config, args.seed, episode, ScanHooks(on_observation=progress if bar else None))
    if bar:
        bar.close()
    print(json.dumps(summary, separators=(",", ":")))
    return 0


def _us_sweep(args: argparse.Namespace) -> int:
    from ultradp.data.video import write_mp4
    from ultradp.sim.scene import SceneConfig
    from ultradp.sim.ultrasound import UltrasoundConfig

    subject = _subject(args)
    config = SceneConfig(ultrasound=UltrasoundConfig(width_px=args.size, height_px=args.size))
    scene = Scene(subject, seed=args.seed, config=config)
    zero = np.zeros(3)

    def frame(s_m: float, force_n: float, roll_rad: float = 0.0, lift_m: float | None = None) -> np.ndarray:
        if lift_m is None:  # bisect the indentation that gives force_n
            lo, hi = 0.0, 0.02
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                pose = scene.probe_pose_over_artery(s_m, mid, roll_rad=roll_rad)
                fz = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero).wrench_probe[2]
                lo, hi = (mid, hi) if fz < force_n else (lo, mid)
        else:
            pose = scene.probe_pose_over_artery(s_m, -lift_m, roll_rad=roll_rad)
        contact = scene.tissue.evaluate(pose[:3, 3], pose[:3, :3], zero, zero)
        return scene.ultrasound.render(pose, contact, 0.0)

    def caption(image: np.ndarray, text: str) -> np.ndarray:
        out = cv2.cvtColor(cv2.resize(image, (256, 256), interpolation=cv2.INTER_LINEAR), cv2.COLOR_GRAY2BGR)
        cv2.putText(out, text, (6, 250), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 220, 255), 1, cv2.LINE_AA)
        return out

    bif = subject.bifurcation_height_m
    heights = np.linspace(0.0, min(bif + 0.02, subject.neck_length_m - 0.005), args.frames)
    sweep = [frame(s, args.force_n) for s in heights]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    picks = np.linspace(0, len(sweep) - 1, 8).astype(int)
    row1 = [caption(sweep[i], f"{(heights[i] - bif) * 1000:+.0f} mm from bif.") for i in picks]
    mid = max(0.015, bif - 0.03)
    conditions = [
        (frame(mid, 1.0), "1 N"), (frame(mid, 4.0), "4 N"), (frame(mid, 0.3), "0.3 N: light touch"),
        (frame(mid, args.force_n, roll_rad=np.radians(10)), "10 deg roll"), (frame(mid, 0.0, lift_m=0.003), "lifted"),
        (frame(bif - 0.008, args.force_n), "8 mm below bif."), (frame(bif + 0.004, args.force_n), "4 mm above bif."),
        (frame(bif + 0.012, args.force_n), "12 mm above bif."),
    ]  # fmt: skip
    row2 = [caption(image, text) for image, text in conditions]
    montage = np.vstack([np.hstack(row1), np.hstack(row2)])
    png = out / f"{subject.id}-sweep.png"
    cv2.imwrite(str(png), montage)
    mp4 = out / f"{subject.id}-sweep.mp4"
    write_mp4(sweep, mp4, fps=10)
    print(json.dumps({"subject": subject.id, "montage": str(png), "video": str(mp4), "frames": len(sweep)}))
    return 0


def _count_bar(unit: str):
    """A progress bar on a terminal (else none) and its ``progress(done, total)`` callback."""
    if not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(unit=unit)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    return bar, progress


def _dataset_generate(args: argparse.Namespace) -> int:
    from ultradp.data.store import StoreError
    from ultradp.generate import generate

    bar, progress = _count_bar("scan")
    try:
        figures = generate(
            Path(args.out),
            args.set,
            args.scans_per_subject,
            args.seed,
            args.workers,
            args.policy,
            args.overwrite,
            progress,
            args.ray,
        )
    except (StoreError, KeyError, ValueError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    if bar:
        bar.close()
    print(json.dumps(figures))
    return 0


def _pretrain(args: argparse.Namespace) -> int:
    import torch

    from ultradp.documents import DocumentError
    from ultradp.models.landmark import SHIPPED_WEIGHTS
    from ultradp.train.pretrain import PretrainConfig, evaluate_checkpoint, pretrain

    torch.set_num_threads(args.threads)
    try:
        config = PretrainConfig.from_file(args.config) if args.config else None
        if args.evaluate:
            weights = Path(args.weights) if args.weights else SHIPPED_WEIGHTS
            metrics = evaluate_checkpoint(weights, config, args.workers, write_card=args.write_card)
        else:
            config = config or PretrainConfig()
            if args.epochs is not None:
                config = config.model_copy(update={"epochs": args.epochs})
            if args.artery_detector_from:
                config = config.model_copy(update={"artery_detector_from": args.artery_detector_from})
            out = (
                Path(args.weights)
                if args.weights
                else Path("runs") / time.strftime("pretrain-%Y%m%dT%H%M%SZ", time.gmtime()) / "landmark.pt"
            )
            metrics = pretrain(
                config,
                out,
                args.workers,
                args.overwrite,
                log=lambda line: print(line, file=sys.stderr),
                resume=args.resume,
            )
            metrics = {"weights": str(out), **metrics}
    except (DocumentError, FileNotFoundError, FileExistsError, ValueError, KeyError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    print(json.dumps(metrics))
    return 0


def _train(args: argparse.Namespace) -> int:
    import torch

    from ultradp.data.store import StoreError
    from ultradp.documents import DocumentError
    from ultradp.train.policy import load_train_config, train

    torch.set_num_threads(args.threads)
    try:
        config = load_train_config(args.config)
        out = Path(args.out) if args.out else Path("runs") / f"train-{config.name}"
        if (out / "state.pt").exists() and not (args.resume or args.overwrite):
            raise UsageError(f"{out} holds a training run; pass --resume to continue it or --overwrite to restart")
        if args.overwrite and (out / "state.pt").exists():
            (out / "state.pt").unlink()
        result = train(
            config, out, resume=args.resume, log=lambda line: print(line, file=sys.stderr), progress=sys.stderr.isatty()
        )
    except (DocumentError, StoreError, FileNotFoundError, ValueError, KeyError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    last = result["history"][-1] if result["history"] else {}
    print(json.dumps({"checkpoint": result.get("checkpoint"), "epochs": result["epochs"], **last}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from ultradp.eval.harness import evaluate

    try:
        subjects = _eval_subjects(args)
        name = args.subjects if not args.population else "pop"
        out = Path(args.out) if args.out else Path("runs") / f"eval-{name}{'-blind' if args.start == 'blind' else ''}"
        bar, progress = _count_bar("trial")
        summary = evaluate(
            args.policy or ["ultradp"],
            subjects,
            args.trials,
            args.seed,
            out,
            args.workers,
            progress,
            start=args.start,
            ray=args.ray,
        )
        if bar:
            bar.close()
    except (KeyError, ValueError) as error:  # raised before any rollout (a failed trial is a TrialError)
        raise UsageError(str(error).strip("'\"")) from None
    print(json.dumps(summary))
    return 0


def _eval_subjects(args: argparse.Namespace) -> list:
    """The subjects ``--subjects``/``--population`` and ``--count`` name (``eval``, ``sensitivity``)."""
    from ultradp.sim.population import load_population, subject_set

    if args.population:
        population = load_population(args.population)
        return [population.sample(i) for i in range(min(args.count or population.size, population.size))]
    return subject_set(args.subjects)[: args.count]


def _sensitivity(args: argparse.Namespace) -> int:
    from ultradp.eval.sensitivity import write
    from ultradp.policies.registry import PRODUCT_POLICY

    everyone = _eval_subjects(argparse.Namespace(**{**vars(args), "count": None}))
    count = len(everyone) if args.count is None else args.count
    later = frozenset(s.id for s in everyone[count:])  # their trials are left out, not refused
    runs = []
    for run in args.folders:  # RUN, or RUN:spec+spec (a spec may hold colons and commas: ultradp:kappa=1,n_exec=4)
        folder, _, names = (run, "", "") if Path(run).is_dir() else run.partition(":")
        runs.append((Path(folder), tuple(n for n in names.split("+") if n)))
    try:
        out = Path(args.out) if args.out else None
        result = write(runs, everyone[:count], out, later, args.judged or PRODUCT_POLICY, tuple(args.policy))
    except (KeyError, FileNotFoundError, ValueError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    if result["left_out_trials"]:
        print(f"left out {result['left_out_trials']} trials of subjects beyond the first {count}", file=sys.stderr)
    print(json.dumps({"policies": result["policies"], "goal": result["goal"]}))
    return 0


def _open_loop(args: argparse.Namespace) -> int:
    from ultradp.eval.open_loop import open_loop_study
    from ultradp.policies.registry import make_policy

    episodes = sorted(p for p in Path(args.episodes).glob("*.zarr") if p.is_dir())
    if args.subject:
        episodes = [p for p in episodes if p.name.startswith(f"{args.subject}-")]
    episodes = episodes[: args.count]
    if not episodes:
        raise UsageError(f"no recorded episodes in {args.episodes}" + (f" of {args.subject}" if args.subject else ""))
    try:
        policy = make_policy(args.policy)
    except (KeyError, ValueError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    study = open_loop_study(policy, episodes, policy.n_exec)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(study, indent=2) + "\n")
    print(json.dumps({k: v for k, v in study.items() if k != "per_episode"}))
    return 0


def _approach(args: argparse.Namespace) -> int:
    from ultradp.eval.approach import approach_fit, approach_trials
    from ultradp.policies.registry import make_policy

    subject = _subject(args)
    if args.seeds < 3:
        raise UsageError(f"--seeds {args.seeds}: a line needs at least 3 trials")
    try:
        policies = {spec: make_policy(spec) for spec in args.policy}  # every spec checked before any scan
    except (KeyError, ValueError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    results = {}
    for spec, policy in policies.items():
        fit = approach_fit(approach_trials(policy, subject, list(range(args.seeds)), args.duration))
        results[spec] = fit
        aligned = f"{fit['aligns_to_mm']:.1f} mm" if fit["aligns_to_mm"] is not None else "–"
        print(
            f"{spec}: motion along the CCA in {args.duration:g} s = {fit['slope']:+.2f} × start height "
            f"{fit['intercept_mm']:+.1f} mm (r = {fit['correlation']:+.2f}); aligns to {aligned}",
            file=sys.stderr,
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps({spec: {k: v for k, v in fit.items() if k != "per_trial"} for spec, fit in results.items()}))
    return 0


def _tune(args: argparse.Namespace) -> int:
    from ultradp.eval.tune import tune_setting

    try:
        bar, progress = _count_bar("trial")
        record = tune_setting(
            args.policy,
            args.setting,
            args.values,
            args.count,
            args.trials,
            args.seed,
            Path(args.out) if args.out else None,
            args.workers,
            progress,
            args.ray,
            args.subjects,
        )
        if bar:
            bar.close()
    except (KeyError, ValueError) as error:
        raise UsageError(str(error).strip("'\"")) from None
    print(json.dumps(record))
    return 0


def _inherit(args: argparse.Namespace) -> int:
    from ultradp.policies.checkpoint import amend_policy_checkpoint, inherit_inference
    from ultradp.policies.registry import LEARNED, checkpoint_path

    for name in [*args.names, args.source]:
        if name not in LEARNED or not checkpoint_path(name).is_file():
            raise UsageError(f"{name!r} is not a shipped learned policy; shipped: {', '.join(sorted(LEARNED))}")
    if args.source in args.names:
        raise UsageError(f"{args.source!r} cannot take over its own settings")
    source = checkpoint_path(args.source)
    for name in args.names:
        document = amend_policy_checkpoint(checkpoint_path(name), lambda d: inherit_inference(d, source))
        print(json.dumps({"policy": name, "inference": document["inference"], "from": source.name}))
    return 0


def _wrist_trunk(args: argparse.Namespace) -> int:
    from ultradp.models.wrist import WRIST_WEIGHTS, extract_wrist_trunk, load_wrist_trunk, write_wrist_card

    source = Path(args.source)
    if not source.is_file():
        raise UsageError(f"--from: no checkpoint at {source}")
    out = extract_wrist_trunk(source, Path(args.out) if args.out else WRIST_WEIGHTS)
    _, document = load_wrist_trunk(out)
    card = write_wrist_card(out)
    print(
        json.dumps(
            {"wrist_trunk": str(out), "card": str(card), "sha256": document["sha256"], "source": document["source"]}
        )
    )
    return 0


def _ship(args: argparse.Namespace) -> int:
    from ultradp.policies.checkpoint import best_along_training
    from ultradp.policies.registry import CHECKPOINTS_DIR
    from ultradp.train.policy import along_training, ship_checkpoint

    source = CHECKPOINTS_DIR / f"{args.inference_from}.pt" if args.inference_from else None
    evaluation = Path(args.along_training) if args.along_training else None
    if evaluation is not None and not (evaluation / "trials.jsonl").is_file():
        raise UsageError(f"--along-training: no trials.jsonl in {evaluation}")
    if args.checkpoint == "best":
        if evaluation is None:
            raise UsageError("--checkpoint best chooses on the validation along training: give --along-training")
        try:
            args.checkpoint = best_along_training(along_training(Path(args.run_dir), evaluation))["checkpoint"]
        except ValueError as error:
            raise UsageError(str(error)) from None
    run = Path(args.run_dir) / args.checkpoint
    for path in filter(None, (run, source)):
        if not path.is_file():
            raise UsageError(f"no checkpoint at {path}")
    target = ship_checkpoint(run, CHECKPOINTS_DIR, source, evaluation)
    print(json.dumps({"shipped": str(target), "from": str(run), "card": str(target.with_suffix(".md"))}))
    return 0


def _data_scaling(args: argparse.Namespace) -> int:
    from ultradp.policies.registry import checkpoint_path
    from ultradp.train.policy import record_data_scaling

    try:
        rows = record_data_scaling(
            checkpoint_path(args.policy), Path(args.run_dir), Path(args.evaluation), args.settings
        )
    except (KeyError, ValueError, FileNotFoundError, StopIteration) as error:
        raise UsageError(str(error).strip("'\"") or f"no checkpoint in {args.run_dir}") from None
    print(json.dumps([{k: r[k] for k in ("recipe", "episodes", "epoch", "step", "success_rate")} for r in rows]))
    return 0


def _calibrate_vs(args: argparse.Namespace) -> int:
    from ultradp.data.episode import Episode
    from ultradp.policies.visual_servo import PARAMETERS_PATH, calibrate, write_parameters
    from ultradp.sim.population import subject_set

    paths = sorted(p for p in Path(args.episodes).glob("*.zarr") if p.is_dir())
    if not paths:
        raise UsageError(f"no recorded episodes in {args.episodes}")
    try:
        calibration = calibrate((Episode(p) for p in paths), {s.id for s in subject_set("train")})
    except ValueError as error:
        raise UsageError(str(error)) from None
    out = write_parameters(calibration, Path(args.out) if args.out else PARAMETERS_PATH)
    print(
        json.dumps(
            {
                "parameters": calibration["parameters"],
                "episodes": calibration["calibration"]["episodes"],
                "out": str(out),
            }
        )
    )
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from ultradp.eval.reproduce import FULL, QUICK, goals, reproduce

    command = (
        "ultradp reproduce" + (" --quick" if args.quick else "") + (" --start blind" if args.start == "blind" else "")
    )
    out = Path(args.out) if args.out else Path("runs") / ("reproduce-quick" if args.quick else "reproduce")
    if args.report_only:  # the discussion was edited: the same results, written again
        from ultradp.eval.report import write_report

        saved = Path(args.docs) / "results.json"
        if not saved.is_file():
            raise UsageError(f"no results at {saved}: run ultradp reproduce first")
        results = json.loads(saved.read_text())
        results["goals"] = goals(results)  # judged again from the same figures
        print(json.dumps({"results": str(write_report(results, out, Path(args.docs)))}))
        return 0
    results = reproduce(
        out,
        Path(args.docs),
        QUICK if args.quick else FULL,
        args.workers,
        command,
        log=lambda line: print(line, file=sys.stderr, flush=True),
        start=args.start,
    )
    print(
        json.dumps(
            {
                "results": str(Path(args.docs) / "results.md"),
                "wall_time_s": results["wall_time_s"],
                "goals": {k: g["met"] for k, g in results["goals"].items()},
            }
        )
    )
    return 0


def _trial_arguments(parser: argparse.ArgumentParser, trials: int) -> None:
    """The paired-trial options of ``eval`` and ``tune``."""
    parser.add_argument("--trials", type=int, default=trials, help="trials per subject (and candidate)")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the paired trials")
    _pool_arguments(parser)


def _pool_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the jobs run (``eval``, ``tune``, ``dataset generate``): local processes or Ray."""
    parser.add_argument("--workers", type=int, default=2, help="worker processes (without --ray)")
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run the jobs as tasks on a Ray cluster, one CPU each: auto (this machine's) or its head's host:port",
    )


def _subject_arguments(parser: argparse.ArgumentParser, default: str) -> None:
    """Which subjects (``eval``, ``sensitivity``): a named set or a population document, the first N."""
    sets = "train, paper, validation, unseen, shifted, combined, stratified"
    parser.add_argument("--subjects", default=default, help=f"subject set: {sets}")
    parser.add_argument("--population", help="a population document instead of a named set")
    parser.add_argument("--count", type=int, help="the first N subjects of the set or population")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ultradp", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    scene = commands.add_parser("scene", help="build a scene, press the probe on the neck, report the sensors")
    scene.add_argument("--subject", default="default", help="subject name or path to a subject document")
    scene.add_argument("--seed", type=int, default=0, help="trial seed (placement on the table, sensor noise)")
    scene.add_argument("--height-m", type=float, default=0.015, help="probe height above the clavicle (m)")
    scene.add_argument("--indentation-m", type=float, default=0.0025, help="initial indentation (m)")
    scene.add_argument("--hold-s", type=float, default=1.0, help="simulated time to hold the posture (s)")
    scene.add_argument("--out", default="out", help="folder for the camera image")
    scene.add_argument("--json", action="store_true", help="print the summary as JSON")
    scene.set_defaults(run=_scene)
    dataset = commands.add_parser("dataset", help="demonstration datasets").add_subparsers(dest="verb", required=True)
    gen = dataset.add_parser("generate", help="expert demonstrations into an episode store (resumable)")
    gen.add_argument("--out", required=True, help="dataset folder (episodes/, replay.zarr, dataset.json)")
    gen.add_argument(
        "--set", default="train", help="subject set: train, paper, validation, unseen, shifted, combined, stratified"
    )
    gen.add_argument("--scans-per-subject", type=int, default=10)
    gen.add_argument("--seed", type=int, default=0)
    _pool_arguments(gen)
    gen.add_argument("--policy", default="expert")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    gen.set_defaults(run=_dataset_generate)
    pre = commands.add_parser("pretrain", help="train the landmark network (or --evaluate a checkpoint)")
    pre.add_argument(
        "--evaluate", action="store_true", help="only measure a checkpoint on unseen subjects' frames, also per band"
    )
    pre.add_argument("--write-card", action="store_true", help="with --evaluate: its model card with the band figures")
    pre.add_argument(
        "--weights",
        help="checkpoint to write (training; default runs/pretrain-<time>/landmark.pt) "
        "or to measure (--evaluate; default the shipped one)",
    )
    pre.add_argument("--config", help="JSON PretrainConfig (network, frame sets, schedule)")
    pre.add_argument("--epochs", type=int, help="override the recipe's epochs")
    pre.add_argument(
        "--artery-detector-from",
        help="a landmark checkpoint whose trunk and artery heads are kept bit "
        "for bit (only the bifurcation heads are trained; the policies on that trunk stay valid)",
    )
    pre.add_argument("--workers", type=int, default=2, help="processes generating frames")
    pre.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    pre.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --weights")
    pre.add_argument(
        "--resume", action="store_true", help="continue an interrupted run from the stage-1 state beside --weights"
    )
    pre.set_defaults(run=_pretrain)
    ih = commands.add_parser("inherit", help="shipped policies take over another's validated inference settings")
    ih.add_argument("names", nargs="+", metavar="NAME", help="shipped learned policies (the ablations, bc)")
    ih.add_argument("--from", dest="source", default="ultradp", help="the policy whose settings they take over")
    ih.set_defaults(run=_inherit)

    wt = commands.add_parser("wrist-trunk", help="a policy's wrist RGB-D trunk, as the frozen one of recipes")
    wt.add_argument(
        "--from",
        dest="source",
        required=True,
        metavar="CHECKPOINT",
        help="a policy checkpoint that trained its wrist encoder end to end",
    )
    wt.add_argument("--out", help="wrist-trunk file to write (default the shipped ultradp/models/weights/wrist.pt)")
    wt.set_defaults(run=_wrist_trunk)
    tr = commands.add_parser("train", help="train UltraDP, an ablation or BC on the demonstration store")
    tr.add_argument(
        "--config", default="ultradp", help="recipe name (ultradp, bc, ultradp-no-wrench, ...) or JSON file"
    )
    tr.add_argument("--out", help="run folder (default runs/train-<recipe name>)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out")
    tr.add_argument("--overwrite", action="store_true", help="start --out afresh")
    tr.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    tr.set_defaults(run=_train)
    ev = commands.add_parser("eval", help="policies closed-loop on a subject set, paired and judged")
    ev.add_argument("--policy", action="append", help="registered policy (repeat for several; default ultradp)")
    _subject_arguments(ev, "paper")
    _trial_arguments(ev, trials=5)
    ev.add_argument("--out", help="folder for trials.jsonl and summary.json (default runs/eval-<set>[-blind])")
    ev.add_argument(
        "--start",
        choices=("placed", "blind"),
        default="placed",
        help="where the probe starts (docs/control.md): placed on the subject with an operator's "
        "error, or blind on its nominal placement",
    )
    ev.set_defaults(run=_eval)
    se = commands.add_parser(
        "sensitivity", help="an evaluation's success, failures and detection band by band of each subject field"
    )
    se.add_argument(
        "folders",
        metavar="RUN",
        nargs="+",
        help="an `ultradp eval` output folder (its trials.jsonl); RUN:spec+spec maps only those policies' "
        "trials of it; each policy's trials come from one run",
    )
    _subject_arguments(se, "stratified")  # as the run was given
    se.add_argument("--out", help="folder for sensitivity.{json,md,png} (default: the run's)")
    se.add_argument("--judged", help="the policy the goal is judged for (default the product's, ultradp-wide)")
    se.add_argument(
        "--policy", action="append", default=[], help="map only this policy's trials (repeat; default every one)"
    )
    se.set_defaults(run=_sensitivity)
    ol = commands.add_parser("open-loop", help="recorded demonstrations fed to a policy (paper Table I)")
    ol.add_argument("--policy", default="ultradp", help="registered policy (or spec)")
    ol.add_argument("--episodes", default="data/paper/episodes", help="folder of recorded episodes (*.zarr)")
    ol.add_argument("--subject", help="only this subject's episodes")
    ol.add_argument("--count", type=int, help="the first N episodes")
    ol.add_argument("--out", help="JSON file for the per-episode figures")
    ol.set_defaults(run=_open_loop)
    ap = commands.add_parser("approach", help="how far policies move along the neck in the air, against their start")
    ap.add_argument("--policy", action="append", required=True, help="registered policy or spec (repeatable)")
    ap.add_argument("--subject", default="unseen-f1", help="named subject or subject document")
    ap.add_argument("--seeds", type=int, default=12, help="trial seeds 0 … N-1 (placements)")
    ap.add_argument("--duration", type=float, default=3.0, help="sim seconds of each scan")
    ap.add_argument("--out", help="JSON file with every trial")
    ap.set_defaults(run=_approach)
    tu = commands.add_parser("tune", help="choose a policy setting (κ, VS gain, …) on the validation population")
    tu.add_argument("--policy", default="ultradp", help="learned policy (or vs) whose shipped settings get the choice")
    tu.add_argument("--setting", default="kappa", help="the setting to choose (kappa, stop_motion_m, servo_gain, …)")
    tu.add_argument("--values", type=float, nargs="+", default=[0.0, 0.5, 1.0], help="candidate values")
    tu.add_argument(
        "--subjects",
        default="validation",
        help="the validation set that chooses: validation (the paper recipe's) or validation-wide (the wide recipe's)",
    )
    tu.add_argument("--count", type=int, default=12, help="the first N subjects of that set")
    _trial_arguments(tu, trials=1)
    tu.add_argument(
        "--out", help="folder for the trials (default runs/tune-<policy>-<setting>-<set>-<checkpoint hash>)"
    )
    tu.set_defaults(run=_tune)
    sh = commands.add_parser("ship", help="a training run's checkpoint into ultradp/models/weights, with its card")
    sh.add_argument("run_dir", metavar="RUN", help="the run folder (runs/train-<name>), holding policy.pt")
    sh.add_argument(
        "--checkpoint",
        default="policy.pt",
        help="the run's last checkpoint (policy.pt), a snapshot (policy-e025.pt), or best: the one "
        "the validation along training chooses (docs/policy.md)",
    )
    sh.add_argument("--inference-from", help="shipped policy whose validated inference settings it takes over")
    sh.add_argument(
        "--along-training",
        metavar="EVAL_DIR",
        help="an evaluation folder of the run's checkpoints (policy-e*.pt, policy.pt): the model "
        "card's closed-loop validation along training",
    )
    sh.set_defaults(run=_ship)

    ds = commands.add_parser(
        "data-scaling", help="a shipped policy's card: another recipe's run (more data) validated as it was"
    )
    ds.add_argument("policy", help="the shipped learned policy (ultradp)")
    ds.add_argument("run_dir", metavar="RUN", help="the other recipe's run folder (runs/train-ultradp-630)")
    ds.add_argument("--evaluation", required=True, help="the evaluation folder of both runs' checkpoints")
    ds.add_argument("--settings", required=True, help="the settings both were run with (kappa=1.0,stop_frames=4)")
    ds.set_defaults(run=_data_scaling)
    cv = commands.add_parser("calibrate-vs", help="the visual-servoing baseline's model from training demonstrations")
    cv.add_argument("--episodes", default="data/paper/episodes", help="folder of training subjects' episodes")
    cv.add_argument("--out", help="parameters document to write (default: the shipped vs.json; drops its tuning)")
    cv.set_defaults(run=_calibrate_vs)

    rp = commands.add_parser("reproduce", help="the paper's tables, the large and shifted protocols → docs/results.md")
    rp.add_argument("--quick", action="store_true", help="the reduced plan: checks the pipeline end to end")
    rp.add_argument("--out", help="folder of the runs (default runs/reproduce[-quick]; resumes what it holds)")
    rp.add_argument("--docs", default="docs", help="folder for results.md, results.json and images/")
    rp.add_argument("--workers", type=int, default=2, help="worker processes")
    rp.add_argument("--report-only", action="store_true", help="rewrite results.md from results.json (no runs)")
    rp.add_argument(
        "--start",
        choices=("placed", "blind"),
        default="placed",
        help="where the probe starts (docs/control.md): placed on the subject with an operator's "
        "error, or blind on its nominal placement",
    )
    rp.set_defaults(run=_reproduce)

    tissue = commands.add_parser("tissue", help="tabulate a subject's tissue response: F/δ and contact vs force")
    tissue.add_argument("--subject", default="default", help="subject name or path to a subject document")
    tissue.add_argument("--height-m", type=float, default=0.05, help="probe height above the clavicle (m)")
    tissue.set_defaults(run=_tissue)
    scan = commands.add_parser("scan", help="run one scan in lockstep and record the episode")
    scan.add_argument("--subject", default="default", help="subject name or path to a subject document")
    scan.add_argument(
        "--policy", help="registered policy name (or spec, ultradp:kappa=0.5); default the product's, ultradp-wide"
    )
    scan.add_argument("--out", required=True, help="folder to write the episode into")
    scan.add_argument("--seed", type=int, default=0, help="trial seed (placement, sensor noise, policy)")
    scan.add_argument("--config", help="JSON configuration (EnvConfig: controller, safety, scene, ...)")
    scan.add_argument(
        "--start",
        choices=("placed", "blind"),
        help="where the probe starts (docs/control.md): placed on the subject with an operator's "
        "error, or blind on its nominal placement; default: the "
        "configuration's, placed",
    )
    scan.set_defaults(run=_scan)
    sweep = commands.add_parser("us-sweep", help="ultrasound frames along the neck: a montage PNG and an H.264 MP4")
    sweep.add_argument("--subject", default="default", help="subject name or path to a subject document")
    sweep.add_argument("--out", required=True, help="folder for the montage and the video")
    sweep.add_argument("--seed", type=int, default=0, help="trial seed (placement, electronic noise)")
    sweep.add_argument("--force-n", type=float, default=2.5, help="contact force of the sweep (N)")
    sweep.add_argument("--frames", type=int, default=60, help="frames along the neck")
    sweep.add_argument("--size", type=int, default=128, help="image size (pixels)")
    sweep.set_defaults(run=_us_sweep)
    for plugin in entry_points(group="ultradp.commands"):  # the console's `serve` and `tokens`
        plugin.load()(commands, UsageError)
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
