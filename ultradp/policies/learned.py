"""UltraDP and BC behind the one Policy protocol: checkpoint loading, the observation pipeline,
denoising with centring guidance (paper eq. 5), and the stopping rule.

**Observations.** The last ``n_obs`` observations (the first repeated while fewer exist), as
the training dataset builds them (:mod:`ultradp.data.training`): B-mode frames through the
frozen landmark trunk — each frame once, its feature map kept while it stays in the window —
the depth-masked wrist RGB-D image, and the pose and wrench normalised with the training
store's statistics. The landmark heads read the newest frame's feature map: that is the
detector of the guidance, at no extra cost.

**Guidance** (UltraDP only). With the artery detected at column u, centring needs the lateral
motion Δy* = a·(u − u_c) (docs/control.md; a the lateral pixel spacing, u_c the centre column). Each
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

**Stopping** (:mod:`ultradp.policies.stopping`): with ``stop_rule = "detector"`` (the default)
the landmark network's bifurcation heads read every frame the policy is shown, once, from the
same feature maps; the scan is done once enough consecutive frames show the bifurcation.
``stop_rule = "advance"`` is the earlier rule on the predicted chunk's advance.

A chunk that comes out non-finite is never handed on: the policy returns no actions, which
the loop treats as a refused chunk (a hold).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from ultradp.documents import file_sha256
from ultradp.models.landmark import frames_tensor
from ultradp.models.policy_net import ddim_scheduler
from ultradp.policies.base import Policy, PolicyOutput
from ultradp.policies.checkpoint import amend_policy_checkpoint, load_policy_checkpoint, settings_origin
from ultradp.policies.settings import InferenceConfig
from ultradp.policies.stopping import AdvanceStop, BifurcationStop
from ultradp.processes import inference_threads
from ultradp.robot_description import TOOL
from ultradp.sim.env import Observation

LATERAL = 1  # action dimension of the lateral (probe +y) translation


def calibrate_guidance(checkpoint: Path, samples: list[dict[str, torch.Tensor]]) -> float:
    """Measure a diffusion policy's realised guidance fraction on ``samples`` (training-dataset
    items) and store its inverse as the checkpoint's ``guidance_gain`` (the card rewritten);
    returns the fraction."""
    policy = LearnedPolicy(checkpoint, threads=None)
    if policy.config.kind != "diffusion":
        raise ValueError(f"{checkpoint} is a {policy.config.kind} policy: it has no guidance to calibrate")
    with torch.inference_mode():
        batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0] if k != "action"}
        conds = policy.net.encoder(batch)
    fraction = float(np.mean([policy.realized_guidance(c[None]) for c in conds]))

    def store(document: dict) -> None:
        document["guidance_gain"] = 1.0 / fraction if fraction > 0.05 else 1.0
        document["metadata"]["guidance_realized_fraction"] = fraction

    amend_policy_checkpoint(checkpoint, store)
    return fraction


class LearnedPolicy(Policy):
    """UltraDP (diffusion) or BC, from a checkpoint."""

    mode = "autonomous"

    def __init__(
        self,
        checkpoint: str | Path,
        overrides: dict | None = None,
        name: str | None = None,
        threads: int | Literal["all"] | None = "all",
    ):
        """``overrides``: :class:`InferenceConfig` fields over the checkpoint's own (those chosen
        on the validation population by ``ultradp tune``, else the defaults). ``threads``: torch's
        CPU threads — ``"all"`` the cores this process may run on (a scan's process, where the
        simulator and the policy take turns), a number where it shares them (docs/policy.md,
        "Threads"), None leaves torch's setting."""
        if threads:
            torch.set_num_threads(inference_threads() if threads == "all" else threads)
        self.net, document, self.normalizers, self.landmark = load_policy_checkpoint(checkpoint)
        self.checkpoint = Path(checkpoint)
        self.checkpoint_hash = file_sha256(self.checkpoint)
        self.recipe = document["config"]
        self.config = self.net.config
        self.inference = InferenceConfig.from_dict(
            {**document.get("inference", {}), **(overrides or {})},
            source=f"inference settings of {self.checkpoint.name}",
        )
        self.name = name or self.recipe["name"]
        # Settings chosen on validation for other weights are flagged, with every scan's record (docs/policy.md).
        self.inherited_settings = tuple(sorted(k for k, v in settings_origin(document).items() if v != "tuned"))
        self.n_exec = self.inference.n_exec or self.config.n_exec
        self.scheduler = ddim_scheduler(
            self.config.model_copy(
                update={"inference_steps": self.inference.inference_steps or self.config.inference_steps}
            )
        )
        self.guidance_gain = float(document.get("guidance_gain", 1.0))
        self.width = self.landmark.config.image_width_px
        self.spacing_m = TOOL.face_length_m / self.width
        self.reset(0)

    def recorded_config(self) -> dict[str, Any]:
        return self.config.model_dump(mode="json")

    def settings(self) -> dict[str, Any]:
        return self.inference.model_dump(mode="json")

    def reset(self, seed: int | None) -> None:
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        self._features: dict[float, torch.Tensor] = {}
        i = self.inference
        self.bifurcation_stop = BifurcationStop.from_config(i)
        self.advance_stop = AdvanceStop(i.stop_motion_m, i.stop_patience, i.min_scan_s, i.contact_n)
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
    def _feature_maps(self, observations: list[Observation]) -> torch.Tensor:
        """The landmark trunk's maps of these frames, each computed once while it is needed."""
        fresh = {o.t: o for o in observations if o.t not in self._features}
        if fresh:
            maps = self.landmark.features(frames_tensor(np.stack([o.us for o in fresh.values()])))
            self._features.update(zip(fresh, maps, strict=True))
        return torch.stack([self._features[o.t] for o in observations])

    def _read_bifurcation(self, history: Sequence[Observation]) -> bool:
        """Feed the stop every frame shown since the last query; whether the scan is over."""

        def heads(unread: list[Observation]) -> list[tuple[float, float]]:
            logit, offset = self.landmark.read_bifurcation(self._feature_maps(unread))
            readings = list(zip(torch.sigmoid(logit).tolist(), offset.tolist(), strict=True))
            p, d = readings[-1]
            self.last_diagnostics |= {"bifurcation_probability": p, "bifurcation_offset_m": d}
            return readings

        return self.bifurcation_stop.read(history, heads)

    def _batch(self, window: list[Observation]) -> dict[str, torch.Tensor]:
        n = self.normalizers
        batch = {
            "pose": torch.from_numpy(n["pose"].normalize(np.stack([o.pose for o in window])).astype(np.float32)),
            "wrench": torch.from_numpy(n["wrench"].normalize(np.stack([o.wrench for o in window])).astype(np.float32)),
            "rgbd": torch.from_numpy(np.stack([o.rgbd for o in window]).transpose(0, 3, 1, 2).astype(np.float32)),
        }
        if self.config.use_us:
            batch["us_features"] = self._feature_maps(window)
        return {k: v[None] for k, v in batch.items()}

    # ------------------------------------------------------------------ acting
    @torch.inference_mode()
    def act(self, history: Sequence[Observation]) -> PolicyOutput:
        latest = history[-1]
        self._check(latest)
        window = list(history[-self.config.n_obs :])
        window = [window[0]] * (self.config.n_obs - len(window)) + window
        self.last_diagnostics = {}
        detected_stop = self.inference.stop_rule == "detector" and self._read_bifurcation(history)
        self._features = {o.t: self._features[o.t] for o in window if o.t in self._features}
        if detected_stop:
            self.last_diagnostics["stop"] = "bifurcation"
            return PolicyOutput(None, done=True)
        batch = self._batch(window)
        logit, fraction = self.landmark.read_heads(self._feature_maps([latest]))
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
        self.last_diagnostics |= {"landmark_found": found, "landmark_column": column, "guidance_shift_m": shift_m}
        if not np.all(np.isfinite(actions)):
            self.last_diagnostics["refused"] = "non-finite chunk"
            return PolicyOutput(None)
        advance_stop = self.inference.stop_rule == "advance" and self.advance_stop.update(
            latest.t, float(latest.wrench[2]), actions
        )
        if advance_stop:
            self.last_diagnostics["stop"] = "advance"
        return PolicyOutput(actions, done=advance_stop)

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
