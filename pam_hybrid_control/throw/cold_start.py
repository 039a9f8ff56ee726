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
  Between the stages the valve is raised wherever the pressure has sunk deeper
  into the dead zone than a few widths of the next stage's softplus
  (:func:`ready_valve`): there the muscle gives no force and no gradient, and
  after the lift it gives a sliver of force (a fraction of eps_F, which the next
  stage's motor plan absorbs) and a gradient again. Without it, a narrower width
  finds the muscle dead wherever the last stage let the pressure sink, and the
  cold start lands in one of many poorer minima (J = 9.5 to 14 instead of 9.27
  to 9.39 in torque mode).

Which families run in which mode is a parameter (``solver.starts.<mode>``);
every candidate and its cost are reported in the plan's ``strategy``.

Independent solves (the families, the precharge levels, the best bursts) run on
all CPUs in threads (the kernels release the GIL); each is a pure function of
its inputs and the candidates are ranked in a fixed order, so the plan is the
same whatever the scheduling. ``cancel`` (a threading.Event) and ``deadline``
stop every solve within one iteration; the plan then says ``cancelled`` or
``deadline`` and holds the best candidate found so far.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import Params
from pam_hybrid_control.model.arm import (
    P_REF,
    PRESSURE,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    affine_force,
    pam_torque_series,
    plant_force_law,
)
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.throw.cost import COST_TERM_NAMES, MODE_TORQUE, cost_terms
from pam_hybrid_control.throw.problem import ThrowSpec, linearize, make_problem, throw_spec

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
    ready_margin: float = 2.0  # softplus widths below the threshold a ready valve keeps
    # A ranking solve still above (1 + cut_margin) times the best ranked cost after
    # cut_after iterations stops there: its burst will not be among the best.
    cut_after: int = 5
    cut_margin: float = 1.0

    def limited(self, max_iterations: int) -> Strategy:
        """The strategy with at most ``max_iterations`` per solve."""
        return dataclasses.replace(self, **{
            name: dataclasses.replace(getattr(self, name), max_iterations=max_iterations)
            for name in ("options", "stage_options", "ranking_options")})

    @classmethod
    def from_params(cls, params: Params, mode: str, dt: float) -> Strategy:
        return cls.from_values(params.planner, mode, dt)

    @classmethod
    def from_values(cls, p: Mapping[str, Any], mode: str, dt: float) -> Strategy:
        """From validated planner parameters (flat dotted names), for ``mode`` and the
        control period ``dt`` [s]."""
        options = ilqg.Options.from_values(p)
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
    rollouts: int = 0  # closed-loop rollouts of every solve (line-search trials included)
    # cost.w_range it was planned with, when raised to keep it inside the arm's hard stops
    # (:mod:`~pam_hybrid_control.throw.stops`); None: the configured one
    range_weight: float | None = None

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
        _, a, b = linearize(self.spec, self.u)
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
            "range_weight": self.range_weight,
            "horizon": n,
            "period_s": self.period,
            "timings_s": self.timings,
        }


def plan_throw(params: Params, mode: str | None = None, progress: Progress | None = None,
               warm_start: np.ndarray | ilqg.Solution | None = None,
               spec: ThrowSpec | None = None, cancel: threading.Event | None = None,
               deadline: float | None = None, max_iterations: int | None = None) -> Plan:
    """Plan the throw of ``params`` in ``mode`` (default ``task.mode``).

    With ``warm_start`` (controls (N, 2), or a previous solution whose policy is
    followed about its trajectory) a single solve starts from it (a re-plan);
    otherwise the cold-start strategy of the module doc runs. ``cancel`` (set
    from any thread), ``deadline`` (a time.monotonic() value) and
    ``max_iterations`` (per solve) bound the work; a plan stopped by them has the
    status ``cancelled`` or ``deadline`` and the best candidate so far.
    """
    mode = mode or params.planner["task.mode"]
    spec = spec or throw_spec(params, mode)
    strategy = Strategy.from_params(params, mode, spec.data.dt)
    if max_iterations is not None:
        strategy = strategy.limited(max_iterations)
    return solve_plan(spec, strategy, mode, progress, warm_start, cancel, deadline)


def solve_plan(spec: ThrowSpec, strategy: Strategy, mode: str, progress: Progress | None = None,
               warm_start: np.ndarray | ilqg.Solution | None = None,
               cancel: threading.Event | None = None, deadline: float | None = None) -> Plan:
    """:func:`plan_throw` of the problem ``spec`` with the cold-start ``strategy``: every
    start family of ``strategy.starts`` solved, the cheapest kept (or one solve from
    ``warm_start``). ``spec`` may be the rest of a throw (``ThrowSpec.shifted``)."""
    started = time.perf_counter()
    run = _Run(spec, strategy, progress, cancel, deadline)
    if warm_start is not None:
        candidates = [_warm(run, warm_start)]
    else:
        families = _parallel([lambda f=f: START_FUNCTIONS[f](run) for f in strategy.starts])
        candidates = [c for family in families for c in family]
    best = min(candidates, key=lambda c: c.cost if np.isfinite(c.cost) else np.inf)
    solution = best.solution
    if run.stop_reason():
        status, reason = run.stop_reason()
        solution = dataclasses.replace(solution, status=status, reason=reason)
    return Plan(mode=mode, spec=spec, solution=solution, candidates=candidates,
                chosen=best.name, iterations=run.iterations,
                solve_time_s=time.perf_counter() - started, timings=run.timings,
                rollouts=run.rollouts)


# --------------------------------------------------------------------------
# Running the solves of one plan


_T = TypeVar("_T")


def _workers() -> int:
    """The CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        (os.cpu_count() or 1)


def _parallel(tasks: Sequence[Callable[[], _T]]) -> list[_T]:
    """Run independent tasks on all CPUs; the results in the order of ``tasks``."""
    workers = min(_workers(), len(tasks))
    if workers <= 1:
        return [task() for task in tasks]
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="plan") as pool:
        futures = [pool.submit(task) for task in tasks]
        return [future.result() for future in futures]


class _Run:
    """What the solves of one plan share: the problem, the strategy, the caller's
    budget and progress callback, and the tally (iterations, rollouts, time per
    phase) of every solve, from any thread."""

    def __init__(self, spec: ThrowSpec, strategy: Strategy, progress: Progress | None,
                 cancel: threading.Event | None, deadline: float | None) -> None:
        self.spec, self.strategy, self.progress = spec, strategy, progress
        self.cancel, self.deadline = cancel, deadline
        self.iterations = self.rollouts = 0
        self.timings = {"backward": 0.0, "forward": 0.0}
        self._lock = threading.Lock()
        self._local = threading.local()  # a workspace per thread

    def stop_reason(self) -> tuple[str, str] | None:
        """(status, reason) once the caller's budget is spent, else None."""
        if self.cancel is not None and self.cancel.is_set():
            return "cancelled", "cancelled by the caller"
        if self.deadline is not None and time.monotonic() >= self.deadline:
            return "deadline", "the deadline passed before the plan was complete"
        return None

    def solve(self, stage: str, problem: ilqg.Problem, options: ilqg.Options,
              u0: np.ndarray | None = None, warm_start: ilqg.Solution | None = None,
              cut_above: float = math.inf) -> ilqg.Solution:
        """One solve on this thread's workspace, within the plan's budget; with
        ``cut_above``, it stops after Strategy.cut_after iterations if its cost is
        still above that."""
        workspace = getattr(self._local, "workspace", None)
        if workspace is None or workspace.horizon != problem.horizon:
            workspace = self._local.workspace = ilqg.Workspace(problem.horizon)
        report = None
        if self.progress is not None:
            progress = self.progress
            report = lambda iteration, cost, _mu: progress(stage, iteration, cost)  # noqa: E731
        solver = ilqg.Solver(problem, options, workspace)
        solver.start(u0, warm_start)
        budget = {"deadline": self.deadline, "cancel": self.cancel, "progress": report}
        solution = solver.run(max_iterations=self.strategy.cut_after, **budget)
        if not (solution.status == "max_iterations" and solution.cost > cut_above):
            solution = solver.run(**budget)
        self._count(solution)
        return solution

    def _count(self, solution: ilqg.Solution) -> None:
        with self._lock:
            self.iterations += solution.iterations
            self.rollouts += solution.rollouts
            for key, value in solution.timings.items():
                self.timings[key] += value

    def final(self, name: str, u0: np.ndarray, iterations: int = 0) -> Candidate:
        """A candidate: ``u0`` solved in full at the plan's smoothing width."""
        problem = make_problem(self.spec, self.strategy.final_width)
        solution = self.solve(name, problem, self.strategy.options, u0)
        return Candidate(name, solution, iterations + solution.iterations)


def _warm(run: _Run, warm_start: np.ndarray | ilqg.Solution) -> Candidate:
    problem = make_problem(run.spec, run.strategy.final_width)
    if isinstance(warm_start, ilqg.Solution):
        solution = run.solve("warm_start", problem, run.strategy.options,
                             warm_start=warm_start)
        return Candidate("warm_start", solution, solution.iterations)
    u0 = np.clip(np.asarray(warm_start, float), run.spec.u_min, run.spec.u_max)
    return run.final("warm_start", u0)


# --------------------------------------------------------------------------
# The start families


def _motor_only(run: _Run) -> list[Candidate]:
    return [run.final("motor_only", np.zeros((run.spec.horizon, 2)))]


def _terminal_burst(run: _Run) -> list[Candidate]:
    """Rank valve bursts that end with the horizon, then solve the best in full."""
    spec, strategy = run.spec, run.strategy
    problem = make_problem(spec, strategy.final_width)
    n, p_max = spec.horizon, float(spec.u_max[0, P_REF])
    ranked = []
    u = np.zeros((n, 2))
    spent = 0
    best = math.inf
    for duration in strategy.burst_durations:
        if run.stop_reason():
            break
        valve = np.zeros(n)
        valve[n - int(round(duration / spec.data.dt)):] = p_max
        lower, upper = spec.u_min.copy(), spec.u_max.copy()
        lower[:, P_REF] = upper[:, P_REF] = u[:, P_REF] = valve
        motor_only = dataclasses.replace(problem, u_min=lower, u_max=upper)
        solution = run.solve(f"ranking burst {duration:.3f}s", motor_only,
                             strategy.ranking_options, u,
                             cut_above=(1.0 + strategy.cut_margin) * best)
        best = min(best, solution.cost)
        u = solution.u.copy()  # the next duration starts from this motor plan
        spent += solution.iterations
        ranked.append((solution.cost, duration, u.copy()))
    ranked.sort(key=lambda r: r[0])
    return _parallel([
        lambda rank=rank, duration=duration, u0=u0: run.final(
            f"terminal_burst_{duration:.3f}s", u0, spent if rank == 0 else 0)
        for rank, (_, duration, u0) in enumerate(ranked[:strategy.burst_candidates])])


def _precharge(run: _Run) -> list[Candidate]:
    """Constant valve levels below the threshold, each with continuation on eps_F."""
    return _parallel([lambda level=level: _precharge_level(run, level)
                      for level in run.strategy.precharge_levels])


def _precharge_level(run: _Run, level: float) -> Candidate:
    spec, strategy = run.spec, run.strategy
    u = np.zeros((spec.horizon, 2))
    u[:, P_REF] = level
    name = f"precharge_{level:.3f}MPa"
    spent = 0
    solution = None
    for width in strategy.continuation_widths:
        if run.stop_reason():
            break
        u = _ready(run, solution, width, u)
        solution = run.solve(f"{name} eps={width:g}N", make_problem(spec, width),
                             strategy.stage_options, u)
        u, spent = solution.u, spent + solution.iterations
    return run.final(name, _ready(run, solution, strategy.final_width, u), spent)


def _ready(run: _Run, solution: ilqg.Solution | None, width: float,
           u: np.ndarray) -> np.ndarray:
    """The start of the next stage (softplus ``width``): the last stage's controls
    with the valve ready (torque cost only: under the pressure cost air is paid for)."""
    if solution is None or run.spec.data.cost.mode != MODE_TORQUE:
        return u
    return ready_valve(solution.x, solution.u, width, run.strategy.ready_margin,
                       float(run.spec.u_max[0, P_REF]), run.spec.data)


@njit(cache=True, nogil=True)
def ready_valve(xs: np.ndarray, us: np.ndarray, width: float, margin: float,
                valve_max: float, data) -> np.ndarray:
    """The controls (N, 2) with the valve raised where the pressure is deeper in the
    dead zone than ``margin`` softplus widths: the pressure then follows
    max(P, P_threshold(theta) - margin * width / (dF/dP)) along the states
    (N+1, 3), as closely as the valve's lag allows (commands up to
    ``valve_max`` [MPa]), so that an idle muscle pulls with at most
    width log(1 + e^-margin) [N]. The motor commands are kept."""
    arm = data.arm
    out = us.copy()
    pressure = xs[0, PRESSURE]
    for k in range(us.shape[0]):
        force_0, d_pressure, _ = affine_force(0.0, xs[k + 1, THETA], arm)
        ready = -force_0 / d_pressure - margin * width / (d_pressure * arm.force_scale)
        target = max(xs[k + 1, PRESSURE], ready)
        if target > xs[k + 1, PRESSURE] or pressure != xs[k, PRESSURE]:
            # The command that brings the lag from `pressure` to `target` in one step.
            t_c = arm.tau_fill if target > pressure else arm.tau_vent
            decay = math.exp(-data.dt / t_c)
            out[k, P_REF] = min(max((target - decay * pressure) / (1.0 - decay), 0.0),
                                valve_max)
        t_c = arm.tau_fill if out[k, P_REF] > pressure else arm.tau_vent
        decay = math.exp(-data.dt / t_c)
        pressure = out[k, P_REF] + (pressure - out[k, P_REF]) * decay
    return out


# The start function of each family named in config.params.START_FAMILIES (the schema's
# choices of solver.starts.<mode>; a unit test checks that the two agree).
START_FUNCTIONS = {"motor_only": _motor_only, "terminal_burst": _terminal_burst,
                   "precharge": _precharge}
