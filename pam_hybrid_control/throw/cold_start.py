"""Plan the throw from a cold start: deterministic multi-start iLQG.

Why starts are needed (docs/model.md): below a
threshold pressure of about 0.68 MPa the muscle gives no force, so from zero
controls a local solver sees no gradient towards the muscle and stays
motor-only (J ~ 400, targets missed with the 2 N m motor). The planner
therefore solves from a few deterministic starts and keeps the cheapest plan:

* ``motor_only``: zero controls; the answer when the muscle is not worth its
  air (e.g. a strong motor).
* ``terminal_burst``: full valve command during the last d seconds, for d on a
  grid. Air still in the muscle when the horizon ends is never paid for while
  venting, so a burst timed to end with the throw is the cheapest way to use
  the muscle under the pressure cost. Each d is ranked by re-optimising the
  motor with that valve command held fixed; the best few are then solved in
  full.
* ``precharge``: constant valve command at a level below the threshold, solved
  with continuation on the softplus width eps_F (wide to narrow, ending at the
  plan's eps_F). Under the torque cost, air below the threshold is free and
  keeps the muscle at the edge of its dead zone, where it can add torque fast.

Which families run in which mode is a parameter (``solver.starts.<mode>``);
every candidate and its cost are reported in the plan's ``strategy``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.model.arm import (
    P_REF,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    pam_torque_series,
    plant_force_law,
)
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.throw.cost import COST_TERM_NAMES, cost_terms
from pam_hybrid_control.throw.problem import (
    ThrowSpec,
    make_problem,
    throw_linearize,
    throw_spec,
)

Progress = Callable[[str, int, float], None]  # (stage, iteration, cost)


@dataclass(frozen=True)
class Strategy:
    """The cold-start settings (``solver.*`` parameters)."""

    starts: tuple[str, ...]
    final_width: float  # N
    continuation_widths: tuple[float, ...]  # N, wide to narrow, before final_width
    precharge_levels: tuple[float, ...]  # MPa
    burst_durations: tuple[float, ...]  # s
    burst_candidates: int
    options: ilqg.Options  # final solves
    stage_options: ilqg.Options  # continuation stages
    ranking_options: ilqg.Options  # ranking of the terminal bursts

    @classmethod
    def from_params(cls, params: Params, mode: str, dt: float) -> Strategy:
        p = params.planner
        options = ilqg.Options.from_params(params)
        stage = dataclasses.replace(options, tolerance=p["solver.stage_tolerance"])
        ranking = dataclasses.replace(options, tolerance=p["solver.ranking_tolerance"])
        lo, hi = p["solver.burst_min_duration"], p["solver.burst_max_duration"]
        stride = p["solver.burst_stride"]
        durations = tuple(dt * n for n in range(int(round(lo / dt)), int(round(hi / dt)) + 1,
                                                stride))
        return cls(
            starts=tuple(p[f"solver.starts.{mode}"]),
            final_width=p["solver.smoothing_force"],
            continuation_widths=tuple(p["solver.continuation_widths"]),
            precharge_levels=tuple(p["solver.precharge_levels_mpa"]),
            burst_durations=durations,
            burst_candidates=p["solver.burst_candidates"],
            options=options, stage_options=stage, ranking_options=ranking,
        )


@dataclass
class Candidate:
    """One start's outcome, solved at the plan's smoothing width."""

    name: str
    solution: ilqg.Solution
    iterations: int

    @property
    def cost(self) -> float:
        return self.solution.cost


@dataclass
class Plan:
    """A planned throw: states x (N+1, 3) [rad, rad/s, MPa], controls u (N, 2)
    [MPa, N m], feedback gains (N, 2, 3), and how it was found."""

    mode: str
    spec: ThrowSpec
    solution: ilqg.Solution
    candidates: list[Candidate]
    chosen: str
    iterations: int
    solve_time_s: float
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def x(self) -> np.ndarray:
        return self.solution.x

    @property
    def u(self) -> np.ndarray:
        return self.solution.u

    @property
    def gains(self) -> np.ndarray:
        return self.solution.gains

    @property
    def period(self) -> float:
        return self.spec.data.dt

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def converged(self) -> bool:
        return self.solution.converged and bool(np.isfinite(self.solution.cost))

    def pam_torque(self) -> np.ndarray:
        """tau_p [N m] along the planned states (N+1,), with the exact clamp."""
        arm = self.spec.data.arm
        return pam_torque_series(self.x[:, PRESSURE].copy(), self.x[:, THETA].copy(), arm,
                                 plant_force_law(arm))

    def tracking_gains(self, w_theta: float, w_theta_dot: float, w_valve: float,
                       w_motor: float) -> np.ndarray:
        """TV-LQR gains (N, 2, 3) that keep the arm on this plan: per step, a cost
        dt (w_theta e_theta^2 + w_theta_dot e_theta_dot^2 + w_valve dP_ref^2 +
        w_motor dtau_m^2) on the deviations, with the planner's own RK4 Jacobians.
        Unlike the iLQG gains, which only care about the targets, these hold the
        whole trajectory."""
        a, b, *_ = throw_linearize(self.x, self.u, self.spec.data)
        dt = self.period
        q = np.diag([w_theta, w_theta_dot, 0.0]) * dt
        r = np.diag([w_valve, w_motor]) * dt
        return ilqg.lqr_gains(a, b, q, r, q, self.u, self.spec.u_min, self.spec.u_max)

    def target_errors(self) -> dict[str, dict[str, float]]:
        """Planned minus target at the via point and the final time."""
        c, kv = self.spec.data.cost, self.spec.data.cost.via_index
        return {
            "via_error": {"theta": float(self.x[kv, THETA] - c.via_theta),
                          "theta_dot": float(self.x[kv, THETA_DOT] - c.via_theta_dot)},
            "final_error": {"theta": float(self.x[-1, THETA] - c.final_theta),
                            "theta_dot": float(self.x[-1, THETA_DOT] - c.final_theta_dot)},
        }

    def summary(self) -> dict[str, Any]:
        """The plan as a JSON-ready dict (the keys of ``pam-hybrid plan --json``)."""
        terms = cost_terms(self.x, self.u, self.spec.data)
        n = self.horizon
        return {
            "mode": self.mode,
            "status": self.solution.status,
            "reason": self.solution.reason,
            "converged": self.converged,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time_s,
            "cost": float(self.solution.cost),
            "cost_terms": {name: float(v) for name, v in zip(COST_TERM_NAMES, terms, strict=True)},
            "sum_P_MPa": float(np.sum(self.x[:n, PRESSURE])),
            "sum_P_ref_MPa": float(np.sum(self.u[:, P_REF])),
            "sum_abs_tau_m_Nm": float(np.sum(np.abs(self.u[:, TAU_MOTOR]))),
            "max_tau_p_Nm": float(np.max(self.pam_torque())),
            **self.target_errors(),
            "strategy": {
                "starts": [c.name for c in self.candidates],
                "chosen": self.chosen,
                "candidates": [{"name": c.name, "cost": float(c.cost),
                                "iterations": c.iterations} for c in self.candidates],
            },
            "horizon": n,
            "period_s": self.period,
            "timings_s": self.timings,
        }


def plan_throw(params: Params, mode: str | None = None, progress: Progress | None = None,
               warm_start: np.ndarray | None = None, spec: ThrowSpec | None = None) -> Plan:
    """Plan the throw of ``params`` in ``mode`` (default ``task.mode``).

    With ``warm_start`` controls (N, 2) a single solve starts from them (a
    re-plan); otherwise the cold-start strategy of the module doc runs.
    """
    mode = mode or params.planner["task.mode"]
    spec = spec or throw_spec(params, mode)
    strategy = Strategy.from_params(params, mode, spec.data.dt)
    started = time.perf_counter()
    tally = _Tally()
    if warm_start is not None:
        u0 = np.clip(np.asarray(warm_start, float), spec.u_min, spec.u_max)
        candidates = [_solve("warm_start", spec, u0, strategy, progress, tally)]
    else:
        candidates = []
        for family in strategy.starts:
            candidates += START_FUNCTIONS[family](spec, strategy, progress, tally)
    best = min(candidates, key=lambda c: c.cost if np.isfinite(c.cost) else np.inf)
    return Plan(mode=mode, spec=spec, solution=best.solution, candidates=candidates,
                chosen=best.name, iterations=tally.iterations,
                solve_time_s=time.perf_counter() - started, timings=tally.timings)


class _Tally:
    """Iterations and per-phase time of every solve of one plan."""

    def __init__(self) -> None:
        self.iterations = 0
        self.timings = {"derivatives": 0.0, "backward": 0.0, "forward": 0.0}

    def solve(self, problem: ilqg.Problem, u0: np.ndarray, options: ilqg.Options,
              progress: ilqg.Progress | None = None) -> ilqg.Solution:
        solution = ilqg.solve(problem, u0, options, progress)
        self.iterations += solution.iterations
        for key, value in solution.timings.items():
            self.timings[key] += value
        return solution


def _report(progress: Progress | None, stage: str) -> ilqg.Progress | None:
    if progress is None:
        return None
    return lambda iteration, cost, _mu: progress(stage, iteration, cost)


def _solve(name: str, spec: ThrowSpec, u0: np.ndarray, strategy: Strategy,
           progress: Progress | None, tally: _Tally, iterations: int = 0) -> Candidate:
    problem = make_problem(spec, strategy.final_width)
    solution = tally.solve(problem, u0, strategy.options, _report(progress, name))
    return Candidate(name, solution, iterations + solution.iterations)


def _motor_only(spec: ThrowSpec, strategy: Strategy, progress: Progress | None, tally: _Tally):
    return [_solve("motor_only", spec, np.zeros((spec.horizon, 2)), strategy, progress, tally)]


def _terminal_burst(spec: ThrowSpec, strategy: Strategy, progress: Progress | None,
                    tally: _Tally):
    """Rank valve bursts that end with the horizon, then solve the best in full."""
    problem = make_problem(spec, strategy.final_width)
    n, p_max = spec.horizon, float(spec.u_max[0, P_REF])
    ranked = []
    u = np.zeros((n, 2))
    spent = 0
    for duration in strategy.burst_durations:
        valve = np.zeros(n)
        valve[n - int(round(duration / spec.data.dt)):] = p_max
        lower, upper = spec.u_min.copy(), spec.u_max.copy()
        lower[:, P_REF] = upper[:, P_REF] = u[:, P_REF] = valve
        motor_only = dataclasses.replace(problem, u_min=lower, u_max=upper)
        solution = tally.solve(motor_only, u, strategy.ranking_options,
                               _report(progress, f"ranking burst {duration:.3f}s"))
        u = solution.u.copy()  # the next duration starts from this motor plan
        spent += solution.iterations
        ranked.append((solution.cost, duration, u.copy()))
    ranked.sort(key=lambda r: r[0])
    out = []
    for rank, (_, duration, u0) in enumerate(ranked[:strategy.burst_candidates]):
        out.append(_solve(f"terminal_burst_{duration:.3f}s", spec, u0, strategy, progress,
                          tally, spent if rank == 0 else 0))
    return out


def _precharge(spec: ThrowSpec, strategy: Strategy, progress: Progress | None,
               tally: _Tally):
    """Constant valve level below the threshold, continuation on eps_F."""
    out = []
    for level in strategy.precharge_levels:
        u = np.zeros((spec.horizon, 2))
        u[:, P_REF] = level
        spent = 0
        name = f"precharge_{level:.3f}MPa"
        for width in strategy.continuation_widths:
            stage = tally.solve(make_problem(spec, width), u, strategy.stage_options,
                                _report(progress, f"{name} eps={width:g}N"))
            u, spent = stage.u, spent + stage.iterations
        out.append(_solve(name, spec, u, strategy, progress, tally, spent))
    return out


# The start function of each family named in config.params.START_FAMILIES (the schema's
# choices of solver.starts.<mode>; a unit test checks that the two agree).
START_FUNCTIONS = {"motor_only": _motor_only, "terminal_burst": _terminal_burst,
                   "precharge": _precharge}

