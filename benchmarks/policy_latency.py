"""Latency of one action chunk on the CPU: the shipped UltraDP beside the reference.

UltraDP is timed through ``LearnedPolicy.act`` as the scan loop queries it, every n_exec
observations with the latest ``HISTORY_LENGTH`` shown — everything a query costs: the n_exec
new frames through the landmark trunk and the bifurcation heads (the stop reads every frame),
the artery heads, the wrist encoder, DDIM denoising with guidance, unnormalisation.
Observations are rendered here, the probe in the air (no stop).

``--threads`` sets torch's CPU threads; by default those the shipped processes choose
(``ultradp.processes.inference_threads``, docs/policy.md "Threads"): all the cores for the
idle figure (a scan's own process), the console's policy process's share for ``--loaded``,
which measures UltraDP alone while a 2-worker ``ultradp eval`` of the paper protocol runs
beside it, as on a workstation where the robot process, the server and the policy share the
cores; it writes ``policy_latency_loaded.json`` and records the load average.

The reference is Diffusion Policy's real-world configuration (docs/policy.md) built with the same
libraries: two ResNet-18 (torchvision, BatchNorm replaced by GroupNorm) on 128×128 images of
two observation steps, global pooling, a conditional 1-D U-Net with down_dims (256, 512,
1024), kernel 5, horizon 16, DDIM 16 steps — both images of both steps encoded every query,
as the reference code does.

    python benchmarks/policy_latency.py [--queries 60] [--threads N] [--loaded] [--checkpoint PATH]
"""

from __future__ import annotations

import ultradp  # noqa: F401  (selects MuJoCo's headless EGL backend, so it must precede `import mujoco`)

# isort: split
import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torchvision
from results_file import report
from torch import nn

from ultradp.models.policy_net import PolicyNetConfig, ddim_scheduler
from ultradp.models.unet1d import ConditionalUnet1D
from ultradp.policies.base import HISTORY_LENGTH
from ultradp.policies.learned import LearnedPolicy
from ultradp.policies.registry import CHECKPOINTS_DIR
from ultradp.processes import inference_threads
from ultradp.sim.env import EnvConfig, ScanEnv
from ultradp.sim.subject import load_subject

RESULTS = Path(__file__).parent / "results" / "policy_latency.json"


class ReferencePolicy(nn.Module):
    """Diffusion Policy's real-world image configuration (docs/policy.md)."""

    def __init__(self):
        super().__init__()

        def resnet18() -> nn.Module:
            net = torchvision.models.resnet18(weights=None, norm_layer=partial(nn.GroupNorm, 8))
            net.fc = nn.Identity()
            return net

        self.encoders = nn.ModuleList([resnet18(), resnet18()])
        self.unet = ConditionalUnet1D(15, 2 * (2 * 512 + 9 + 6), (256, 512, 1024), 128, 5)
        self.scheduler = ddim_scheduler(PolicyNetConfig(inference_steps=16))

    @torch.inference_mode()
    def act(self, images: list[torch.Tensor], low_dim: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        features = [encoder(x) for encoder, x in zip(self.encoders, images, strict=True)]  # (2 steps, 512) each
        cond = torch.cat([*features, low_dim], dim=-1).reshape(1, -1)
        x = torch.randn((1, 16, 15), generator=generator)
        for k in self.scheduler.timesteps:
            x = self.scheduler.step(self.unet(x, k, cond), k, x).prev_sample
        return x


def percentiles(samples: list[float]) -> tuple[float, float]:
    ms = np.asarray(samples) * 1000
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def _ultradp_latency(checkpoint: Path, queries: int, threads: int) -> tuple[list[float], LearnedPolicy]:
    """Seconds per ``LearnedPolicy.act`` over ``queries`` queries (module docstring)."""
    policy = LearnedPolicy(checkpoint, threads=threads)
    env = ScanEnv(load_subject("default"), EnvConfig())
    observations = [env.reset(0)]
    for _ in range((queries + 2) * policy.n_exec):
        observations.append(env.step())
    env.scene.close()
    policy.reset(0)
    times = []
    for k in range(0, len(observations), policy.n_exec):
        t0 = time.perf_counter()
        out = policy.act(observations[max(0, k + 1 - HISTORY_LENGTH) : k + 1])
        times.append(time.perf_counter() - t0)
        assert out.actions is not None, "the benchmark's probe is in the air: no query may stop"
    return times[2:], policy


def _loaded(args: argparse.Namespace) -> None:
    """UltraDP's latency beside a 2-worker evaluation (module docstring)."""
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, "-m", "ultradp.cli", "eval", "--policy", "ultradp", "--subjects", "paper"]
        command += ["--trials", "5", "--workers", "2", "--out", folder]
        beside = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            time.sleep(30)  # the workers load their policies and start scanning
            if beside.poll() is not None:
                raise RuntimeError("the evaluation beside the benchmark ended before it was measured")
            load = os.getloadavg()[0]
            times, policy = _ultradp_latency(args.checkpoint, args.queries, args.threads)
            still_running = beside.poll() is None
        finally:
            os.killpg(beside.pid, signal.SIGKILL)  # the evaluation and its workers
            beside.wait()
    p50, p95 = percentiles(times)
    report(
        args.results.with_name("policy_latency_loaded.json"),
        {
            "ultradp_p50_ms": p50,
            "ultradp_p95_ms": p95,
            "queries": len(times),
            "threads": args.threads,
            "beside": "ultradp eval --policy ultradp --subjects paper --trials 5 --workers 2",
            "evaluation_ran_throughout": still_running,
            "load_average_1min": load,
            "checkpoint": str(args.checkpoint),
            "inference_steps": policy.scheduler.num_inference_steps,
            "torch": str(torch.__version__),
        },
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: as the shipped processes size them)")
    parser.add_argument("--loaded", action="store_true", help="beside a 2-worker evaluation (UltraDP only)")
    parser.add_argument("--checkpoint", type=Path, default=CHECKPOINTS_DIR / "ultradp.pt")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()
    args.threads = args.threads or inference_threads(2 if args.loaded else 1)
    torch.set_num_threads(args.threads)
    if args.loaded:
        _loaded(args)
        return
    times, policy = _ultradp_latency(args.checkpoint, args.queries, args.threads)
    ultradp_p50, ultradp_p95 = percentiles(times)

    reference = ReferencePolicy().eval()
    generator = torch.Generator().manual_seed(0)
    image = torch.rand(2, 3, 128, 128)
    low_dim = torch.randn(2, 15)
    ref_times = []
    for _ in range(max(8, args.queries // 4)):
        t0 = time.perf_counter()
        reference.act([image, image.clone()], low_dim, generator)
        ref_times.append(time.perf_counter() - t0)
    reference_p50, reference_p95 = percentiles(ref_times[2:])
    results = {
        "ultradp_p50_ms": ultradp_p50,
        "ultradp_p95_ms": ultradp_p95,
        "reference_p50_ms": reference_p50,
        "reference_p95_ms": reference_p95,
        "speedup": reference_p50 / ultradp_p50,
        "queries": len(times),
        "threads": torch.get_num_threads(),
        "checkpoint": str(args.checkpoint),
        "inference_steps": policy.scheduler.num_inference_steps,
        "torch": str(torch.__version__),
    }
    report(args.results, results)


if __name__ == "__main__":
    main()
