"""What sharing UltraDP's inference across a batch of trials would pay, and what it would cost.

Times the two parts of a query that a batch would share, on one torch thread in this thread's CPU time
(``time.thread_time``, so other processes' time does not count): the observation encoder
(wrist RGB-D trunk and the fusion of the cached ultrasound maps, the pose and the wrench) and
one denoiser call (a query makes ``inference_steps`` of them), at batch sizes 1, 2, 4 and 8,
as one sample's share: the median over rounds that visit every batch size in turn. Inputs are
random tensors of the network's shapes (the cost does not depend on their values). It then
checks whether a batch gives each sample what it alone would get: the largest difference
between the batched outputs and the same samples one at a time.

Prints a table and writes ``benchmarks/results/policy_batching.json``; docs/policy.md ("Threads")
says what follows from it.

    python benchmarks/policy_batching.py [--checkpoint PATH] [--rounds 15]
"""

from __future__ import annotations

import ultradp  # noqa: F401  (selects MuJoCo's headless EGL backend, so it must precede `import mujoco`)

# isort: split
import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from results_file import report

from ultradp.control.actions import ACTION_DIM
from ultradp.models.policy_net import ddim_scheduler
from ultradp.policies.checkpoint import load_policy_checkpoint
from ultradp.policies.registry import CHECKPOINTS_DIR
from ultradp.sim.sensors import CameraConfig

RESULTS = Path(__file__).parent / "results" / "policy_batching.json"
BATCHES = (1, 2, 4, 8)
REPEATS = 4  # calls per timing


def _cpu_ms(call, repeats: int) -> float:
    """The mean CPU time of ``repeats`` calls of ``call`` (ms, this thread)."""
    start = time.thread_time()
    for _ in range(repeats):
        call()
    return (time.thread_time() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=CHECKPOINTS_DIR / "ultradp.pt")
    parser.add_argument("--rounds", type=int, default=15, help="rounds over the batch sizes (medians)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    net, _, _, landmark = load_policy_checkpoint(args.checkpoint)
    net.eval()
    c = net.config
    generator = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        maps = landmark.features(torch.rand(1, 1, c.us_px, c.us_px))
        camera = CameraConfig()  # the wrist frames as observed; the encoder resizes them

        def inputs(batch: int) -> dict[str, torch.Tensor]:
            return {
                "pose": torch.randn(batch, c.n_obs, 9, generator=generator),
                "wrench": torch.randn(batch, c.n_obs, 6, generator=generator),
                "rgbd": torch.rand(batch, c.n_obs, 4, camera.height, camera.width, generator=generator),
                "us_features": torch.randn(batch, c.n_obs, *maps.shape[1:], generator=generator),
            }

        step = ddim_scheduler(c).timesteps[0]  # the first denoising step (each costs the same)
        calls = {}  # per batch size: the encoder and one denoiser step on its inputs
        for batch in BATCHES:
            observations = inputs(batch)
            cond = net.encoder(observations)
            chunk = torch.randn(batch, c.horizon, ACTION_DIM, generator=generator)
            calls[batch] = (lambda o=observations: net.encoder(o), lambda x=chunk, y=cond: net.denoiser(x, step, y))
        # rounds that visit every batch size in turn, so that a spell of load falls on all of them
        times = {(b, part): [] for b in BATCHES for part in range(2)}
        for _ in range(args.rounds):
            for batch, pair in calls.items():
                for part, call in enumerate(pair):
                    times[batch, part].append(_cpu_ms(call, REPEATS) / batch)
        per_sample = {
            b: {"encoder_ms": float(np.median(times[b, 0])), "denoiser_ms": float(np.median(times[b, 1]))}
            for b in BATCHES
        }
        observations = inputs(4)
        cond = net.encoder(observations)
        alone = torch.cat([net.encoder({k: v[i : i + 1] for k, v in observations.items()}) for i in range(4)])
        chunk = torch.randn(4, c.horizon, ACTION_DIM, generator=generator)
        denoised = net.denoiser(chunk, step, cond)
        denoised_alone = torch.cat([net.denoiser(chunk[i : i + 1], step, cond[i : i + 1]) for i in range(4)])
    one = per_sample[1]
    report(
        args.out,
        {
            "checkpoint": str(args.checkpoint),
            "threads": 1,
            "clock": "thread CPU time",
            "load_average": os.getloadavg()[0],
            "inference_steps": c.inference_steps,
            **{
                f"batch{b}_{part}": round(v[part], 3)
                for b, v in per_sample.items()
                for part in ("encoder_ms", "denoiser_ms")
            },
            **{
                f"batch{b}_query_ratio": round(
                    (one["encoder_ms"] + c.inference_steps * one["denoiser_ms"])
                    / (v["encoder_ms"] + c.inference_steps * v["denoiser_ms"]),
                    3,
                )
                for b, v in per_sample.items()
                if b > 1
            },
            "encoder_batched_max_difference": float((cond - alone).abs().max()),
            "denoiser_batched_max_difference": float((denoised - denoised_alone).abs().max()),
            "batched_equals_alone": bool(torch.equal(cond, alone) and torch.equal(denoised, denoised_alone)),
        },
    )


if __name__ == "__main__":
    main()
