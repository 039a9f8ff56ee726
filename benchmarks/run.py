#!/usr/bin/env python3
"""Planner benchmarks (``make bench``): each figure next to its target, no pass/fail.

For each cost mode: the cold-start plan (median of --runs; iterations, time per
iteration and per phase), a warm re-plan with both targets moved by 0.01 rad,
the budget of an online re-planner (the cost a warm start reaches after 1, 2,
5 and 10 iterations, the time of one iteration at N = 100, 375, 750), and the
time per iteration of the same 3 s throw resampled at N = 375 ... 3000 steps
(it should grow linearly in N). The compiled kernels are loaded or compiled
first, so no compile time is counted.

Times are wall-clock (what a caller waits) and, beside them, CPU time: the
per-iteration figures are the solving thread's CPU time, and the cold start's
CPU time is summed over its threads. On a shared machine the wall-clock times
grow with the load (the load average is reported); the CPU times much less.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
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
BUDGET_ITERATIONS = (1, 2, 5, 10)
BUDGET_SIZES = (100, 375, 750)
# The targets of issue 10, by figure (shown beside the figures; nothing fails).
TARGETS = {
    "cold_s": {"pressure": 0.3, "torque": 3.0},
    "cold_cost": {"pressure": 8.2301, "torque": 9.5003},
    "ms_per_iteration_750": 0.5,
    "warm_ms": 10.0,
    "one_iteration_750_ms": 1.0,
}


def moved_targets(params):
    """The default throw with both target angles moved by 0.01 rad."""
    p = params.planner
    return apply_overrides(params, {"task.via_theta": p["task.via_theta"] + 0.01,
                                    "task.final_theta": p["task.final_theta"] + 0.01})


def _timed(call):
    """(result, wall s, CPU s of the process) of ``call()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = call()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def cold_start(params, mode: str, runs: int) -> dict:
    runs_ = [_timed(lambda: plan_throw(params, mode)) for _ in range(runs)]
    times = [wall for _, wall, _ in runs_]
    plan = runs_[-1][0]
    its = plan.iterations
    per_phase = {k: 1e3 * v / its for k, v in plan.timings.items()}
    return {"median_s": statistics.median(times), "min_s": min(times),
            "cpu_median_s": statistics.median(cpu for _, _, cpu in runs_), "iterations": its,
            "rollouts_per_iteration": plan.rollouts / its, "cost": plan.solution.cost,
            "status": plan.solution.status, "chosen": plan.chosen,
            "ms_per_iteration": 1e3 * statistics.median(times) / its,
            "phase_ms_per_iteration": per_phase, "plan": plan}


def warm_replan(params, mode: str, plan, runs: int) -> dict:
    moved = moved_targets(params)
    runs_ = [_timed(lambda: plan_throw(moved, mode, warm_start=plan.solution))
             for _ in range(runs)]
    replan = runs_[-1][0]
    return {"median_s": statistics.median(wall for _, wall, _ in runs_),
            "cpu_median_s": statistics.median(cpu for _, _, cpu in runs_),
            "iterations": replan.iterations, "rollouts": replan.rollouts,
            "cost": replan.solution.cost, "status": replan.solution.status}


def budget(params, mode: str, plan, runs: int) -> dict:
    """What a fixed iteration budget buys a re-planner warm-started from ``plan``."""
    moved = moved_targets(params)
    problem = make_problem(throw_spec(moved, mode))
    options = ilqg.Options.from_params(moved)
    solver = ilqg.Solver(problem, options)
    solver.start(warm_start=plan.solution)
    costs = {0: solver.cost}
    done = 0
    for target in BUDGET_ITERATIONS:
        solution = solver.run(max_iterations=target - done)
        done = target
        costs[target] = solution.cost
    per_iteration = {}
    horizon = params.planner["task.horizon"]
    for n in BUDGET_SIZES:  # the plan's controls resampled to n steps, held
        spec = throw_spec(moved, mode, dt=horizon / n)
        u = plan.u[(np.arange(n) * plan.horizon) // n]
        per_iteration[n] = _ms_per_iteration(make_problem(spec), u, options, 10, runs)
    return {"cost_after_iterations": costs, "ms_per_iteration": per_iteration}


def _ms_per_iteration(problem, warm_start, options, iterations: int, runs: int) -> float:
    """Median over ``runs`` of the CPU time per iteration of ``iterations``
    iterations that may not stop early, from a solution (its policy) or controls."""
    endless = dataclasses.replace(options, max_iterations=iterations, tolerance=0.0,
                                  gradient_tolerance=0.0)
    times = []
    workspace = ilqg.Workspace(problem.horizon)
    for _ in range(runs):
        started = time.thread_time()
        if isinstance(warm_start, ilqg.Solution):
            solution = ilqg.solve(problem, None, endless, warm_start=warm_start,
                                  workspace=workspace)
        else:
            solution = ilqg.solve(problem, warm_start, endless, workspace=workspace)
        times.append(1e3 * (time.thread_time() - started) / max(solution.iterations, 1))
    return statistics.median(times)


def scaling(params, mode: str, runs: int, iterations: int = 30) -> dict:
    """ms per iteration of a fixed number of iterations from zero controls."""
    horizon = params.planner["task.horizon"]
    options = ilqg.Options.from_params(params)
    out = {}
    for n in SIZES:
        spec = throw_spec(params, mode, dt=horizon / n)
        out[n] = _ms_per_iteration(make_problem(spec), np.zeros((spec.horizon, 2)), options,
                                   iterations, runs)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="repetitions per measurement")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    params = load_params()
    warm = make_problem(throw_spec(params, "pressure"))
    ilqg.solve(warm, np.zeros((warm.horizon, 2)),  # compile (or load) the kernels
               ilqg.Options(max_iterations=2, tolerance=0.0, gradient_tolerance=0.0))
    report = {"load_average": os.getloadavg(), "cpus": len(os.sched_getaffinity(0))}
    for mode in COST_MODES:
        print(f"[{mode}] cold start x{args.runs} ...", file=sys.stderr, flush=True)
        cold = cold_start(params, mode, args.runs)
        plan = cold.pop("plan")
        report[mode] = {"cold": cold,
                        "warm": warm_replan(params, mode, plan, args.runs),
                        "budget": budget(params, mode, plan, args.runs),
                        "scaling_ms_per_iteration": scaling(params, mode, args.runs)}
    report["load_average_after"] = os.getloadavg()
    print(format_report(report, args.runs))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


def format_report(report: dict, runs: int) -> str:
    modes = [m for m in COST_MODES if m in report]
    lines = [f"{'':44}" + "".join(f"{m:>12}" for m in modes) + f"{'target':>18}", "-" * 86]

    def row(label, get, target=""):
        lines.append(f"{label:44}" + "".join(f"{get(report[m]):>12}" for m in modes)
                     + f"{target:>18}")

    def per_mode(key, unit=""):
        return " / ".join(f"{TARGETS[key][m]:g}" for m in modes) + unit

    row(f"cold start, median of {runs} [s]", lambda r: f"{r['cold']['median_s']:.3f}",
        "<= " + per_mode("cold_s"))
    row("  CPU time, all threads [s]", lambda r: f"{r['cold']['cpu_median_s']:.3f}")
    row("cold start cost J", lambda r: f"{r['cold']['cost']:.4f}",
        "<= " + per_mode("cold_cost"))
    row("cold start status", lambda r: r["cold"]["status"])
    row("cold start iterations (all starts)", lambda r: f"{r['cold']['iterations']}")
    row("  rollouts per iteration", lambda r: f"{r['cold']['rollouts_per_iteration']:.2f}")
    row("  wall ms / iteration (all threads)", lambda r: f"{r['cold']['ms_per_iteration']:.3f}")
    for phase in ("backward", "forward"):
        row(f"  ms / iteration in {phase} passes",
            lambda r, p=phase: f"{r['cold']['phase_ms_per_iteration'][p]:.3f}")
    row("warm re-plan, targets +0.01 rad [ms]", lambda r: f"{1e3 * r['warm']['median_s']:.1f}",
        f"<= {TARGETS['warm_ms']:g}")
    row("  CPU time [ms]", lambda r: f"{1e3 * r['warm']['cpu_median_s']:.1f}")
    row("  iterations, rollouts", lambda r: f"{r['warm']['iterations']}, "
        f"{r['warm']['rollouts']}")
    row("  cost J (moved targets)", lambda r: f"{r['warm']['cost']:.4f}")
    for k in (0, *BUDGET_ITERATIONS):
        row(f"budget: J after {k} warm iterations",
            lambda r, k=k: f"{r['budget']['cost_after_iterations'][k]:.4f}")
    for n in BUDGET_SIZES:
        target = f"<= {TARGETS['one_iteration_750_ms']:g}" if n == 750 else ""
        row(f"budget: CPU ms / warm iteration, N = {n}",
            lambda r, n=n: f"{r['budget']['ms_per_iteration'][n]:.3f}", target)
    for n in SIZES:
        target = f"<= {TARGETS['ms_per_iteration_750']:g}" if n == 750 else "linear in N"
        row(f"CPU ms / iteration at N = {n} (from zero)",
            lambda r, n=n: f"{r['scaling_ms_per_iteration'][n]:.3f}", target)
    lines.append(f"load average {report['load_average'][0]:.1f} before, "
                 f"{report['load_average_after'][0]:.1f} after, on {report['cpus']} CPUs")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
