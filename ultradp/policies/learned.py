"""UltraDP and BC behind the one Policy protocol: checkpoint loading, the observation pipeline,
denoising with centring guidance (paper eq. 5), and the stopping rule.

**Observations.** The last ``n_obs`` observations (the first repeated while fewer exist), as
the training dataset builds them (:mod:`ultradp.data.training`): B-mode frames through the
frozen landmark trunk — each frame once, its feature map kept while it stays in the window —
the depth-masked wrist RGB-D image, and the pose and wrench normalised with the training
store's statistics. The landmark heads read the newest frame's feature map: that is the
detector of the guidance, at no extra cost.

**Guidance** (UltraDP only). With the artery detected at column u, centring needs the lateral
motion Δy* = a·(u − u_c) (brief §2; a the lateral pixel spacing, u_c the centre column). Each
DDIM step k shifts the chunk along g, the constant gradient on the lateral translation (action
dimension 1) of every action, pointing towards centring, in normalised units (metres × the
normaliser's scale). A noise-predicting network gets eq. (5) as written, a^k ← a^k + ρ_k g
before its prediction, with ρ_k = √ᾱ_k · κ·Δy*·s_y / (n_exec · K): a shift added to a^k
reaches the clean chunk divided by √ᾱ_k (DDIM, η = 0), so each of the K steps contributes an
equal share. A clean-chunk-predicting one (``sample``) would mostly ignore a shifted input, so
the whole shift κ·Δy*·s_y / n_exec is added to the clean chunk it returns, at every step
(decision 53). Either way the n_exec executed actions together gain κ·Δy* if the network let
the shift through. It answers to the shifted samples (it denoises towards what
demonstrations do, and DDIM clips the clean estimate; a clean-chunk predictor also carries part
of a shifted input on), so the shift realised differs from the one requested: training
measures it as a fraction on validation observations (:meth:`LearnedPolicy.realized_guidance`) and stores its
inverse in the checkpoint (``guidance_gain``), by which every request is scaled. ``kappa`` is
therefore the fraction of the centring motion that guidance adds to a chunk's executed
lateral motion, whatever the sampler and its number of steps.
Guidance is off when the detector finds no artery, and for ``guidance = False`` (the ablation).

**Stopping** (brief §2, from the policy's own outputs): demonstrations end at the
bifurcation, and the training windows past an episode's end hold still, so a policy that has
reached the end predicts no advance. ``done`` when the predicted chunk's total translation
along the neck and the probe axis (x and z of the probe frame; the lateral y is left out, as
it carries the centring guidance adds) stays below ``stop_motion_m`` for ``stop_patience``
consecutive queries, once ``min_scan_s`` of simulated time have passed since the probe
touched the skin (F_z above ``contact_n``).

A chunk that comes out non-finite is never handed on: the policy returns no actions, which
the loop treats as a refused chunk (a hold).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import numpy as np
import torch

from ultradp.data.sequences import AffineNormalizer
from ultradp.data.training import CONTACT_N, make_normalizers
from ultradp.documents import StrictModel, bounded
from ultradp.models.checkpoints import read_checkpoint
from ultradp.models.landmark import SHIPPED_WEIGHTS, frames_tensor, load_checkpoint
from ultradp.models.policy_net import PolicyNet, ddim_scheduler
from ultradp.policies.base import PolicyOutput
from ultradp.robot_description import TOOL
from ultradp.sim.env import Observation

LATERAL = 1  # action dimension of the lateral (probe +y) translation


class CheckpointError(ValueError):
    """A policy checkpoint that is missing, corrupt, or made for something else."""


class InferenceConfig(StrictModel):
    """How a trained policy runs (nothing here changes its weights)."""

    guidance: bool = True
    kappa: Annotated[float, bounded(0.0, 2.0, "", "fraction of Δy* guidance adds per executed chunk")] = 0.5
    inference_steps: Annotated[int, bounded(1, 100, "steps", "DDIM steps (None: the recipe's)")] | None = None
    n_exec: Annotated[int, bounded(1, 16, "steps", "actions executed per chunk (None: the recipe's)")] | None = None
    stop_motion_m: Annotated[float, bounded(0.0, 0.05, "m", "chunk advance (x, z) counted as still")] = 0.002
    stop_patience: Annotated[int, bounded(1, 20, "queries", "consecutive still chunks that end the scan")] = 3
    min_scan_s: Annotated[float, bounded(0.0, 60.0, "s", "no stop before this long in contact")] = 8.0
    contact_n: Annotated[float, bounded(0.0, 5.0, "N", "F_z that counts as touching the skin")] = CONTACT_N


def load_policy_checkpoint(path: str | Path) -> tuple[PolicyNet, dict, dict[str, AffineNormalizer]]:
    """The network (fp32, eval), the checkpoint document and the normalisers; every mismatch
    is a :class:`CheckpointError` that says what."""
    from ultradp.train.policy import POLICY_FORMAT, TrainConfig, build_net

    path = Path(path)
    document = read_checkpoint(path, POLICY_FORMAT, "policy", CheckpointError)
    config = TrainConfig.from_dict(document["config"], source=f"the recipe in {path.name}")
    landmark = Path(config.landmark_weights) if config.landmark_weights else SHIPPED_WEIGHTS
    if config.net.use_us and hashlib.sha256(landmark.read_bytes()).hexdigest() != document["landmark_sha256"]:
        raise CheckpointError(f"{path} was trained on other landmark weights than {landmark}")
    net = build_net(config)
    state = {k: v.float() if v.is_floating_point() else v for k, v in document["state_dict"].items()}
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError as error:  # tensor shapes of another configuration
        first = str(error).split("\n\t")[1] if "\n\t" in str(error) else str(error)
        raise CheckpointError(f"{path} does not fit its recipe '{config.name}': {first.strip()}") from None
    missing = [k for k in missing if not (config.net.freeze_us and k.startswith("encoder.us_trunk."))]
    if missing or unexpected:
        raise CheckpointError(f"{path} does not fit its recipe '{config.name}': missing {missing[:3]}, "
                              f"unexpected {unexpected[:3]}")  # fmt: skip
    try:
        normalizers = make_normalizers(document["normalization"])
    except KeyError as error:  # a checkpoint from before actions were standardised (decision 26)
        raise CheckpointError(f"{path} lacks the normalisation statistic {error}; retrain it") from None
    return net.eval(), document, normalizers


def calibrate_guidance(checkpoint: Path, samples: list[dict[str, torch.Tensor]]) -> float:
    """Measure the realised guidance fraction on ``samples`` (training-dataset items) and store
    its inverse as the checkpoint's ``guidance_gain``; returns the fraction."""
    policy = LearnedPolicy(checkpoint, threads=None)
    if policy.config.kind != "diffusion":
        return 1.0
    with torch.inference_mode():
        batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0] if k != "action"}
        conds = policy.net.encoder(batch)
    fraction = float(np.mean([policy.realized_guidance(c[None]) for c in conds]))
    document = torch.load(checkpoint, map_location="cpu", weights_only=True)
    document["guidance_gain"] = 1.0 / fraction if fraction > 0.05 else 1.0
    document["metadata"]["guidance_realized_fraction"] = fraction
    torch.save(document, checkpoint)
    return fraction


class LearnedPolicy:
    """UltraDP (diffusion) or BC, from a checkpoint."""

    mode = "autonomous"

    def __init__(self, checkpoint: str | Path, overrides: dict | None = None, name: str | None = None,
                 threads: int | None = 2):  # fmt: skip
        """``overrides``: :class:`InferenceConfig` fields over the checkpoint's own (those chosen
        on the validation population by ``ultradp tune``, else the defaults)."""
        if threads:
            torch.set_num_threads(threads)
        self.net, document, self.normalizers = load_policy_checkpoint(checkpoint)
        self.checkpoint = Path(checkpoint)
        self.checkpoint_hash = hashlib.sha256(self.checkpoint.read_bytes()).hexdigest()
        self.recipe = document["config"]
        self.config = self.net.config
        self.inference = InferenceConfig.from_dict({**document.get("inference", {}), **(overrides or {})},
                                                   source=f"inference settings of {self.checkpoint.name}")  # fmt: skip
        self.name = name or self.recipe["name"]
        self.n_exec = self.inference.n_exec or self.config.n_exec
        landmark_path = self.recipe.get("landmark_weights") or SHIPPED_WEIGHTS
        self.landmark, _ = load_checkpoint(landmark_path)
        self.scheduler = ddim_scheduler(self.config.model_copy(
            update={"inference_steps": self.inference.inference_steps or self.config.inference_steps}))  # fmt: skip
        self.guidance_gain = float(document.get("guidance_gain", 1.0))
        self.width = self.landmark.config.image_width_px
        self.spacing_m = TOOL.face_length_m / self.width
        self.reset(0)

    def reset(self, seed: int | None) -> None:
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        self._features: dict[float, torch.Tensor] = {}
        self._still, self._contact_t = 0, None
        self.last_diagnostics: dict = {}

    # ------------------------------------------------------------------ observations
    def _check(self, obs: Observation) -> None:
        expected = {"us": (self.landmark.config.image_height_px, self.width), "pose": (9,), "wrench": (6,)}
        for field, shape in expected.items():
            value = np.asarray(getattr(obs, field))
            if value.shape != shape:
                raise ValueError(f"observation field '{field}' has shape {value.shape}, the policy expects {shape}")
        if np.asarray(obs.rgbd).ndim != 3 or np.asarray(obs.rgbd).shape[-1] != 4:
            raise ValueError(f"observation field 'rgbd' has shape {np.asarray(obs.rgbd).shape}, expected H × W × 4")

    @torch.inference_mode()
    def _us_maps(self, window: list[Observation]) -> torch.Tensor:
        fresh = [o for o in window if o.t not in self._features]
        if fresh:
            maps = self.landmark.features(frames_tensor(np.stack([o.us for o in fresh])))
            for o, m in zip(fresh, maps, strict=True):
                self._features[o.t] = m
        self._features = {o.t: self._features[o.t] for o in window}
        return torch.stack([self._features[o.t] for o in window])

    def _batch(self, window: list[Observation]) -> dict[str, torch.Tensor]:
        n = self.normalizers
        batch = {
            "pose": torch.from_numpy(n["pose"].normalize(np.stack([o.pose for o in window])).astype(np.float32)),
            "wrench": torch.from_numpy(n["wrench"].normalize(np.stack([o.wrench for o in window])).astype(np.float32)),
            "rgbd": torch.from_numpy(np.stack([o.rgbd for o in window]).transpose(0, 3, 1, 2).astype(np.float32)),
        }
        if self.config.use_us:
            batch["us_features"] = self._us_maps(window)
        return {k: v[None] for k, v in batch.items()}

    # ------------------------------------------------------------------ acting
    @torch.inference_mode()
    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        latest = history[-1]
        self._check(latest)
        window = list(history[-self.config.n_obs :])
        window = [window[0]] * (self.config.n_obs - len(window)) + window
        batch = self._batch(window)
        maps = batch["us_features"][0, -1:] if "us_features" in batch else \
            self.landmark.features(frames_tensor(latest.us))  # fmt: skip
        logit, fraction = self.landmark.read_heads(maps)
        found = bool(torch.sigmoid(logit)[0] >= 0.5)
        column = float(fraction[0]) * (self.width - 1) if found else None
        cond = self.net.encoder(batch)
        shift_m = 0.0
        if self.config.kind == "bc":
            chunk = self.net.regress(cond)[0]
        else:
            guide = self.inference.guidance and found
            if guide:
                shift_m = self.inference.kappa * self.spacing_m * (column - (self.width - 1) / 2)
            chunk = self.denoise(cond, self.guidance_gain * shift_m / self.n_exec if guide else 0.0)[0]
        actions = self.normalizers["action"].unnormalize(chunk.double().numpy())
        self.last_diagnostics = {"landmark_found": found, "landmark_column": column, "guidance_shift_m": shift_m}
        if not np.all(np.isfinite(actions)):
            self.last_diagnostics["refused"] = "non-finite chunk"
            return PolicyOutput(None)
        return PolicyOutput(actions, done=self._stop(latest, actions))

    def denoise(self, cond: torch.Tensor, lateral_per_action_m: float = 0.0) -> torch.Tensor:
        """DDIM from noise to a normalised chunk (1 × H × 15), each action's lateral
        translation guided by ``lateral_per_action_m`` (module docstring)."""
        c = self.config
        x = torch.randn((cond.shape[0], c.horizon, 15), generator=self.generator)
        steps = self.scheduler.timesteps
        predicts_noise = c.prediction == "epsilon"
        g = torch.zeros(15)  # per step: an equal share on the noisy chunk, the whole on the clean one
        g[LATERAL] = (
            lateral_per_action_m
            * float(self.normalizers["action"].scale[LATERAL])
            / (len(steps) if predicts_noise else 1)
        )
        for k in steps:
            if predicts_noise:  # eq. (5)
                x = x + float(self.scheduler.alphas_cumprod[k]) ** 0.5 * g
            prediction = self.net.denoiser(x, k, cond)
            if not predicts_noise:  # on the clean chunk the network returns
                prediction = prediction + g
            x = self.scheduler.step(prediction, k, x).prev_sample
        return x

    @torch.inference_mode()
    def realized_guidance(self, cond: torch.Tensor, lateral_m: float = 0.004, seeds: int = 16) -> float:
        """The executed lateral motion that a requested ``lateral_m`` per chunk adds, as a
        fraction of it, averaged over ``seeds`` noise draws (same noise with and without)."""
        added = []
        for seed in range(seeds):
            pair = []
            for shift in (0.0, lateral_m / self.n_exec):
                self.generator.manual_seed(seed)
                chunk = self.normalizers["action"].unnormalize(self.denoise(cond, shift).double().numpy())
                pair.append(chunk[:, : self.n_exec, LATERAL].sum(axis=1))
            added.append(pair[1] - pair[0])
        return float(np.mean(added) / lateral_m)

    def _stop(self, latest: Observation, actions: np.ndarray) -> bool:
        if self._contact_t is None and latest.wrench[2] > self.inference.contact_n:
            self._contact_t = latest.t
        motion = float(np.linalg.norm(actions[:, [0, 2]].sum(axis=0)))  # advance: probe x and z, not lateral y
        self._still = self._still + 1 if motion < self.inference.stop_motion_m else 0
        in_contact_s = latest.t - self._contact_t if self._contact_t is not None else 0.0
        return in_contact_s >= self.inference.min_scan_s and self._still >= self.inference.stop_patience
