"""Dataset generation at the paper's scale: scans per minute, pairs, bytes on disk.

Runs ``ultradp dataset generate`` (21 training subjects × 10 expert scans, 2 workers) into a
fresh folder and writes ``benchmarks/results/dataset.json``. ``loader_samples_per_s`` (the
training loader, 2 workers) is null until the training loader exists.

    python benchmarks/dataset.py [--out runs/dataset-bench] [--scans-per-subject 10] [--workers 2]
"""

from __future__ import annotations

import ultradp  # selects MuJoCo's headless EGL backend, so it must precede `import mujoco`

# isort: split
import argparse
import platform
import time
from pathlib import Path

from results_file import write_results

from ultradp.data.generate import generate

RESULTS = Path(__file__).parent / "results" / "dataset.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/dataset-bench"))
    parser.add_argument("--scans-per-subject", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()
    t0 = time.perf_counter()
    figures = generate(args.out, "train", args.scans_per_subject, 0, args.workers, overwrite=True)
    wall = time.perf_counter() - t0
    results = {
        **figures,
        "wall_s": wall,
        "loader_samples_per_s": None,
        "ultradp": ultradp.__version__,
        "python": platform.python_version(),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    for key, value in results.items():
        print(f"{key:<22} {value}")
    write_results(args.results, results)


if __name__ == "__main__":
    main()
