#!/usr/bin/env python3
"""Planner benchmarks (``make bench``): a table, no pass/fail.

For each cost mode: the cold-start solve time (median of --runs), iterations,
milliseconds per iteration split into derivatives / backward / forward, a warm
re-plan with the targets moved by 0.01 rad, and the time per iteration of the
same 3 s throw resampled at N = 375, 750, 1500, 3000 steps (it should grow
linearly in N). The compiled kernels are warmed up first, so no compile time
is counted.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pam_hybrid_control.config.params import COST_MODES, apply_overrides, load_params  # noqa: E402
from pam_hybrid_control.solver import ilqg  # noqa: E402
from pam_hybrid_control.throw.cold_start import plan_throw  # noqa: E402
from pam_hybrid_control.throw.problem import make_problem, throw_spec  # noqa: E402

SIZES = (375, 750, 1500, 3000)


def cold_start(params, mode: str, runs: int) -> dict:
    plans = [plan_throw(params, mode) for _ in range(runs)]
    times = [p.solve_time_s for p in plans]
    plan = plans[-1]
    its = plan.iterations
    per_phase = {k: 1e3 * v / its for k, v in plan.timings.items()}
    return {"median_s": statistics.median(times), "min_s": min(times), "iterations": its,
            "cost": plan.solution.cost, "ms_per_iteration": 1e3 * plan.solve_time_s / its,
            "phase_ms_per_iteration": per_phase, "plan": plan}


def warm_replan(params, mode: str, plan, runs: int) -> dict:
    moved = apply_overrides(params, {"task.via_theta": params.planner["task.via_theta"] + 0.01,
                                     "task.final_theta": params.planner["task.final_theta"]
                                     + 0.01})
    replans = [plan_throw(moved, mode, warm_start=plan.u) for _ in range(runs)]
    return {"median_s": statistics.median(r.solve_time_s for r in replans),
            "iterations": replans[-1].iterations, "cost": replans[-1].solution.cost}


def scaling(params, mode: str, iterations: int = 30) -> dict:
    """ms per iteration of a fixed number of iterations from zero controls."""
    horizon = params.planner["task.horizon"]
    out = {}
    options = ilqg.Options(max_iterations=iterations, tolerance=1e-300,
                           gradient_tolerance=1e-300)
    for n in SIZES:
        spec = throw_spec(params, mode, dt=horizon / n)
        problem = make_problem(spec)
        started = time.perf_counter()
        solution = ilqg.solve(problem, np.zeros((spec.horizon, 2)), options)
        elapsed = time.perf_counter() - started
        out[n] = 1e3 * elapsed / max(solution.iterations, 1)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="repetitions per measurement")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    params = load_params()
    warm = make_problem(throw_spec(params, "pressure"))
    ilqg.solve(warm, np.zeros((warm.horizon, 2)),  # compile
               ilqg.Options(max_iterations=2, tolerance=0.0, gradient_tolerance=0.0))
    report = {}
    for mode in COST_MODES:
        print(f"[{mode}] cold start x{args.runs} ...", file=sys.stderr, flush=True)
        cold = cold_start(params, mode, args.runs)
        report[mode] = {"cold": {k: v for k, v in cold.items() if k != "plan"},
                        "warm": warm_replan(params, mode, cold["plan"], args.runs),
                        "scaling_ms_per_iteration": scaling(params, mode)}
    print(format_report(report, args.runs))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


def format_report(report: dict, runs: int) -> str:
    lines = [f"{'':36}" + "".join(f"{m:>14}" for m in report), "-" * 64]

    def row(label, get):
        lines.append(f"{label:36}" + "".join(f"{get(report[m]):>14}" for m in report))

    row(f"cold start, median of {runs} [s]", lambda r: f"{r['cold']['median_s']:.2f}")
    row("cold start iterations", lambda r: f"{r['cold']['iterations']}")
    row("cold start cost J", lambda r: f"{r['cold']['cost']:.4f}")
    row("ms / iteration (all)", lambda r: f"{r['cold']['ms_per_iteration']:.2f}")
    for phase in ("derivatives", "backward", "forward"):
        row(f"  ms / iteration, {phase}",
            lambda r, p=phase: f"{r['cold']['phase_ms_per_iteration'][p]:.2f}")
    row("warm re-plan (targets +0.01 rad) [ms]", lambda r: f"{1e3 * r['warm']['median_s']:.0f}")
    row("warm re-plan iterations", lambda r: f"{r['warm']['iterations']}")
    for n in SIZES:
        row(f"ms / iteration at N = {n}",
            lambda r, n=n: f"{r['scaling_ms_per_iteration'][n]:.2f}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
