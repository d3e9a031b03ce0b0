"""Peak memory of the Monte Carlo study against its number of runs (bounded by chunking).

Run on demand:  python benchmarks/bench_study_memory.py [--runs 250 1000 4000]
Runs `ikf simulate --seeds N --json --quiet` in a fresh process per N and prints its wall
time and peak resident memory; with chunks of `ikf.estimation.study.CHUNK_RUNS` runs the
peak should stay about flat as N grows (before chunking it grew by about 0.55 MB per run).
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time


def measure(runs: int) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of one `ikf simulate --seeds runs` in a child process."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ikf", "simulate", "--seeds", str(runs), "--json", "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # the largest child so far
    return wall, peak_kb / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[250, 1000, 4000])
    args = parser.parse_args()
    for runs in sorted(args.runs):  # ascending, as RUSAGE_CHILDREN keeps the maximum so far
        wall, peak = measure(runs)
        print(f"{runs:>7} runs  {wall:7.1f} s  peak {peak:7.0f} MB")


if __name__ == "__main__":
    main()
