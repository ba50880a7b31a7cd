"""Dataset generation at the paper's scale and the training loader's throughput.

Runs ``ultradp dataset generate`` (21 training subjects × 10 expert scans, 2 workers) into a
fresh folder, then measures the training loader on the result (batch 64, augmentation on,
2 worker processes, beside the same loader without workers as the baseline of this run), and
writes ``benchmarks/results/dataset.json``. ``--reuse`` keeps a complete dataset at ``--out``
(and the generation figures already in the results file) and measures only the loader.

    python benchmarks/dataset.py [--out data/paper] [--scans-per-subject 10] [--workers 2] [--reuse]
"""

from __future__ import annotations

import ultradp  # noqa: F401  (selects MuJoCo's headless EGL backend, so it must precede `import mujoco`)

# isort: split
import argparse
import json
import time
from pathlib import Path

from results_file import report

from ultradp.data.training import DemonstrationDataset, training_loader
from ultradp.generate import generate

RESULTS = Path(__file__).parent / "results" / "dataset.json"


def loader_rate(store: Path, workers: int, batches: int, batch_size: int = 64) -> float:
    """Training samples per second delivered by the loader, after two warm-up batches."""
    loader = training_loader(DemonstrationDataset(store, augment=True), batch_size, workers, seed=0)
    iterator = iter(loader)
    for _ in range(2):
        next(iterator)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * batch_size / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("data/paper"))
    parser.add_argument("--scans-per-subject", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batches", type=int, default=40, help="loader batches timed")
    parser.add_argument("--reuse", action="store_true", help="keep the dataset at --out, measure only the loader")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.reuse:
        previous = json.loads(args.results.read_text())
        figures = {
            k: previous[k]
            for k in (
                "episodes",
                "pairs",
                "bytes_on_disk",
                "scans_per_minute",
                "success_rate",
                "workers",
                "wall_s",
                "measured_at",
            )
        }
        figures = {**figures, **generate(args.out, "train", args.scans_per_subject, 0, args.workers)}
        figures["scans_per_minute"] = previous["scans_per_minute"]  # nothing was recorded now
        figures["generation_measured_at"] = previous.get("generation_measured_at", previous["measured_at"])
    else:
        t0 = time.perf_counter()
        figures = generate(args.out, "train", args.scans_per_subject, 0, args.workers, overwrite=True)
        figures["wall_s"] = time.perf_counter() - t0
        figures["generation_measured_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    figures.pop("measured_at", None)
    store = args.out / "replay.zarr"
    baseline = loader_rate(store, 0, max(5, args.batches // 4))
    rate = loader_rate(store, 2, args.batches)
    results = {
        **figures,
        "loader_samples_per_s": rate,
        "loader_baseline_no_workers_samples_per_s": baseline,
        "loader_speedup_vs_no_workers": rate / baseline,
        "loader_batch_size": 64,
    }
    report(args.results, results)


if __name__ == "__main__":
    main()
