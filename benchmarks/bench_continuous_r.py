"""Per-bin against continuous R rule on the paper's and the robot scenario (Monte Carlo).

Run on demand:  python benchmarks/bench_continuous_r.py [--runs N]
The built-in GP2Y0A02YK0F and its table (the simulation's true noise is that table's
step function in voltage); the continuous rule is :func:`ikf.core.noise.continuous_r`
of the table's bins fitted by :func:`ikf.models.calibration.fit_continuous_std`. Same
runs, start, Q, gate and acceptance by prediction for every filter; prints the RMSE
over all runs and the paired per-run change of the mean squared error.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from ikf.core.kalman import DEFAULT_GATE
from ikf.core.noise import BinnedR, ConstantR, OracleR, branch_readings, continuous_r, observe, pooled_r
from ikf.core.scenarios import PaperScenario, RobotScenario
from ikf.estimation.study import default_q, estimate, simulate_robot, speed_q
from ikf.models.calibration import fit_continuous_std
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.rig import RigParams, simulate_batch


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sensor, table = default_sensor(), default_noise_table()
    table = dataclasses.replace(table, continuous=fit_continuous_std(table.mean_v, table.std_v, table.count,
                                                                     "reading"))
    rig = RigParams(sensor, table)
    for label, scenario in (("paper", PaperScenario()), ("robot", RobotScenario())):
        robot = isinstance(scenario, RobotScenario)
        log = simulate_robot(scenario, sensor, table, args.seed, args.runs) if robot \
            else simulate_batch(scenario, rig, args.seed, args.runs)
        q = speed_q(log.v_odo_mps, log.time_s) if robot else default_q(rig, scenario)
        observations = observe(log.voltage_v, sensor, table)
        screen = {"gate": DEFAULT_GATE, "branch": branch_readings(log.voltage_v, sensor, table)}
        models = {"per-bin": BinnedR.from_table(sensor, table), "continuous": continuous_r(sensor, table),
                  "oracle": OracleR(log.r_true_m2), "conventional": ConstantR(pooled_r(sensor, table))}
        mse = {}
        for name, model in models.items():
            est = estimate(log, observations, model, q, scenario.start_m, 1e-4, **screen)
            mse[name] = np.mean((est.x_hat_m - log.x_ref_m) ** 2, axis=0)
        change = mse["continuous"] / mse["per-bin"] - 1.0
        rmse = ", ".join(f"{name} {1000 * np.sqrt(v.mean()):.2f} mm" for name, v in mse.items())
        print(f"{label} scenario, {args.runs} runs: RMSE {rmse}; continuous vs per-bin MSE per run "
              f"{100 * change.mean():+.2f} % +- {100 * change.std(ddof=1) / np.sqrt(change.size):.2f} (SE), "
              f"lower in {100 * np.mean(change < 0):.0f} % of runs")


if __name__ == "__main__":
    main()
