"""Receding-horizon execution offline: every (mode, preset, execution) throw in one
process (pam_hybrid_testing.closed_loop: the plant and the planner's execution code tick
by tick, as a lockstep plant runs them), with the realized cost, the target errors and
the re-plans' solve-time distribution.

    python benchmarks/mpc.py [--mode pressure torque] [--preset nominal mild hardware_like]
                             [--execution feedforward feedback mpc] [--json]

Solve times are wall time of the re-planning thread (the machine's load shows in them;
the throws do not: the stream waits for each re-plan as a lockstep plant does).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from pam_hybrid_control.config.params import load_params
from pam_hybrid_control.throw.cold_start import plan_throw
from pam_hybrid_testing.closed_loop import run_closed_loop


def row(params, plan, mode: str, preset: str, execution: str) -> dict:
    began = time.monotonic()
    result = run_closed_loop(params, plan, {"execution.mode": execution}, preset)
    errors = result.errors(plan)
    out = {"mode": mode, "preset": preset, "execution": execution, "plan_cost": plan.solution.cost,
           "realized_cost": result.cost, **errors,
           "sum_P_ratio": float(result.states[:-1, 2].sum() / plan.x[:-1, 2].sum()),
           "wall_s": time.monotonic() - began}
    replanner = result.running.replanner
    if replanner is not None:
        stats = replanner.horizon.stats
        times = np.array(stats.solve_times) * 1e3
        out["mpc"] = {**stats.as_dict(), "solve_ms": {
            "p50": float(np.percentile(times, 50)), "p90": float(np.percentile(times, 90)),
            "max": float(times.max())},
            "estimate": replanner.horizon.estimate.significant().tolist()}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", nargs="+", default=["pressure", "torque"])
    parser.add_argument("--preset", nargs="+", default=["nominal", "mild", "hardware_like"])
    parser.add_argument("--execution", nargs="+", default=["feedforward", "feedback", "mpc"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    params = load_params()
    rows = []
    for mode in args.mode:
        plan = plan_throw(params, mode)
        for preset in args.preset:
            for execution in args.execution:
                rows.append(row(params, plan, mode, preset, execution))
                if not args.json:
                    r = rows[-1]
                    mpc = r.get("mpc")
                    extra = "" if mpc is None else (
                        f"  re-plans {mpc['accepted']}/{mpc['replans']} accepted, solve "
                        f"p50 {mpc['solve_ms']['p50']:.1f} p90 {mpc['solve_ms']['p90']:.1f} "
                        f"max {mpc['solve_ms']['max']:.1f} ms, estimate "
                        + "/".join(f"{v:.3f}" for v in mpc["estimate"]))
                    print(f"{mode:8s} {preset:13s} {execution:11s} "
                          f"J_exec {r['realized_cost']:10.2f}"
                          f"  via {1e3 * r['via_theta']:+7.1f} mrad {r['via_theta_dot']:+.3f} rad/s"
                          f"  final {1e3 * r['final_theta']:+7.1f} mrad "
                          f"{r['final_theta_dot']:+.3f} rad/s  sum P x{r['sum_P_ratio']:.3f}"
                          + extra, flush=True)
    if args.json:
        print(json.dumps({"load_average": os.getloadavg(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
