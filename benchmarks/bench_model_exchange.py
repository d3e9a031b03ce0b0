"""Benchmark (run on demand, not a test): a model-exchange plant behind the master (CVode)
against a co-simulation plant (the native C cart), CPU time per communication step.

    python benchmarks/bench_model_exchange.py [--repeat R]

Set-ups, each run ``R`` times (median reported, CPU seconds of this process per
communication point, initialisation included): the native cart FMU alone (co-simulation,
exact piecewise integration inside the FMU); the test's model-exchange oscillator
(``tests/me_models.c``) alone, with no input (the integrator never restarts); the
oscillator driven by the position of a second one (an input that changes at every step:
event mode and an integrator restart at each), less the second's cost alone; and the
end-stop cart (state, time and step events).
Each at the default relative tolerance (1e-6) and at 1e-9.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from me_fmus import build_me_fmu  # noqa: E402  (the test's model-exchange FMUs)

from ikf.cosim.build import build_fmu  # noqa: E402
from ikf.cosim.master import run_system  # noqa: E402
from ikf.cosim.system import Connection, FmuSpec, System  # noqa: E402


def cpu_per_point(system: System, repeat: int) -> float:
    costs = []
    for _ in range(repeat):
        cpu = time.process_time()
        result = run_system(system, record=False)
        costs.append((time.process_time() - cpu) / result.points)
    return float(np.median(costs))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per set-up (default 5)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_me_") as tmp:
        folder = Path(tmp)
        cart = build_fmu("cart_c", folder / "cart.fmu")
        oscillator = build_me_fmu("oscillator", folder / "oscillator.fmu")
        end_stop = build_me_fmu("end_stop", folder / "end_stop.fmu")
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; 0.01 s steps, "
              f"median of {args.repeat} runs, CPU time per communication point")
        base = cpu_per_point(System("cs", (FmuSpec("cart", cart, {"mode": 1}),), (), 0.01, 16.0), args.repeat)
        print(f"  co-simulation: the native cart alone: {base * 1e6:.1f} us")
        for tolerance in (None, 1e-9):
            label = "default tolerance 1e-6" if tolerance is None else f"tolerance {tolerance:g}"
            alone = System("me", (FmuSpec("plant", oscillator, {}, tolerance),), (), 0.01, 16.0)
            driven = System("driven", (FmuSpec("source", oscillator, {"omega": 3.0}, tolerance),
                                       FmuSpec("plant", oscillator, {}, tolerance)),
                            (Connection("source", "x", "plant", "drive", -0.8, 1.0),), 0.01, 16.0)
            events = System("events", (FmuSpec("plant", end_stop, {}, tolerance),), (), 0.01, 8.0)
            single = cpu_per_point(alone, args.repeat)
            for name, system, reference in (("oscillator alone, no input", None, 0.0),
                                            ("oscillator driven by another (its input changes every step), less "
                                             "the other", driven, single),
                                            ("end stop (2 impacts, a time event, a step event)", events, 0.0)):
                cost = (single if system is None else cpu_per_point(system, args.repeat)) - reference
                print(f"  model exchange, {label}: {name}: {cost * 1e6:.1f} us ({cost / base:.1f}x the cart)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
