"""Receding-horizon execution (``execution.mode: mpc``): re-plan the rest of a throw
from the measured state while it runs (pure Python, no ROS).

Every ``1 / rate_hz`` of throw time a re-plan solves the *shrinking-horizon* problem:
the same via and final targets at the same absolute times, from step ``s`` to N, from
the state predicted for step ``s`` (the latest measurement advanced with the model
over the commands sent or about to be sent: the delay-aware prediction of the
feedback law). The solve is warm-started from the plan in force shifted to ``s`` (a
closed-loop rollout around it, so a state off the plan is pulled back towards it),
with a fixed iteration budget and a deadline. The new controls, states and gains
replace those of the plan from step ``s`` on, at a tick boundary, before command
``s`` is released; between re-plans each command is corrected by the feedback law
around the plan in force.

A re-plan is *late* if command ``s`` was released before it finished, *failed* if the
solve ended without a finite trajectory, *rejected* if its cost is above the cost of
the plan in force from the same state (the warm start's own rollout); in each case
the plan in force stays, and the event is counted.

Against a systematic mismatch re-planning with the nominal model is not enough: every
re-plan believes the arm will reach the targets, and the real one keeps falling short
(docs/experiment.md). With ``execution.mpc.estimate`` the re-plans (and the delay
prediction) use an :class:`ArmEstimate` instead: inertia, viscous friction and
muscle force scale fitted, by regularised least squares, to the joint's measured
acceleration over the throw so far -- the three parameters a real arm gets wrong that
the equation of motion holds linearly. Periods whose muscle torque the filtered
pressure's uncertainty leaves open (near the dead zone's edge) are left out: a torque-mode
throw uses the muscle only there and in its final 20 ms burst, so its force scale is not
observable in time, and a wrong one misses the final velocity; it comes from
identification over recorded throws (``pam-hybrid identify``, docs/experiment.md).

Local re-plans descend from the plan in force, and on an arm far from the model that
plan can lie in a worse basin than the arm's best throw: on ``hardware_like`` torque
mode, even re-planning with the *true* parameters from the first period ended at twice
the oracle's cost on every noise seed. So once the estimate is in use and
``execution.mpc.cold_after`` steps have passed, one re-plan also solves the rest of the
throw from a cold start (the planner's own start families, :mod:`~pam_hybrid_control.
throw.cold_start`); the cold plan replaces the local one only if it costs less than
1 / COLD_GAIN of it (another basin, not a refinement) and leaves the movable range no
further than the local one or RANGE_TOLERANCE (the model has no hard stops; a plan that
pumps energy beyond them cannot be executed). It takes about a
second of wall time: only a stream that waits for its re-plans (a lockstep plant) runs
it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from pam_hybrid_control.execution.controller import Controller
from pam_hybrid_control.model.arm import ArmModel, pam_torque, plant_force_law
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_control.solver import ilqg
from pam_hybrid_control.throw.cold_start import Strategy, solve_plan
from pam_hybrid_control.throw.problem import ThrowSpec, make_problem

# The arm estimate's prior: as much weight as this many samples of a 0.05 N m torque
# residual per unit of relative parameter change, and its bounds (x the model's value).
PRIOR_SAMPLES, PRIOR_TORQUE = 25.0, 0.05
ESTIMATE_BOUNDS = (0.5, 2.0)
# Periods whose mean muscle torque lies in (0, this) [N m] are left out of the fit: at
# the dead zone's edge (where the pressure plan holds the valve ready) a little noise on
# the pressure switches the modelled torque on and off while the real one stays off.
# Periods across the edge (the torque on at one end, off at the other) are left out too:
# one RK4 step does not resolve the clamp's kink (a 2 % force error at the nominal
# throw's final vent, which cost it 47 % of its J).
EDGE_TORQUE = 1.0
# A fitted scale is used only if it lies this many standard errors and this far
# (relative) from 1: the nominal plant's fit is off by 5e-4 in force (the filtered
# pressure), and re-planning with that cost its throw 40 % of J (the final velocity).
SIGNIFICANCE, DEADBAND = 3.0, 0.01
STEP = 1e-4  # relative step of the fit's finite differences
# A period is left out of the fit if, within PRESSURE_BAND standard errors of the
# filtered pressure (the observer's, from the sensor's scatter), its muscle torque could
# differ by more than TORQUE_TOLERANCE [N m] or TORQUE_TOLERANCE_REL of itself: near the
# dead zone's edge it changes by ~2 N m per kPa, and the filtered pressure's error (0.2 kPa
# under 2 kPa of sensor noise) drifts slowly, so that the periods there err together.
PRESSURE_BAND, TORQUE_TOLERANCE, TORQUE_TOLERANCE_REL = 3.0, 0.2, 0.1
RECENTER = 25  # samples between re-linearisations of the fit
# A re-plan's cost may exceed the warm start's by this relative margin (rounding) and
# still count as no worse.
COST_SLACK = 1e-9
# rad a cold re-plan may leave the movable range by (the model has no hard stops; the
# plant's lie 0.05 rad outside). The hardware_like torque oracle touches -0.602 rad; the
# pressure-mode cold re-plans that pump energy beyond the lower stop reach -0.665.
RANGE_TOLERANCE = 0.02
# A cold re-plan replaces the local one only if it costs less than 1 / COLD_GAIN of it: a
# different basin (hardware_like torque: local ~2200 against cold ~1000), not a
# refinement that the young estimate's error can undo (mild: 1.0-1.6x cheaper, and taking
# those cost the mild throws more than they saved).
COLD_GAIN = 2.0
# An estimated input delay replaces the one in force only if its estimate's rms residual
# is below this fraction of the other's (the right delay fits the motion almost exactly:
# 1e-4 N m against 0.05 N m for a delay one period off, nominal arm).
DELAY_MARGIN = 0.25


@dataclass(frozen=True)
class MpcConfig:
    """The re-planning schedule and budget (``execution.mpc.*``; defaults live in
    config/pam_hybrid.yaml only)."""

    rate_hz: float  # re-plans per second of throw time
    max_iterations: int  # iLQG iterations per re-plan
    deadline: float  # s of wall time a re-plan may take before its commands apply
    min_steps: int  # no re-plan for fewer remaining steps than this
    estimate: bool  # re-plan with the online ArmEstimate
    estimate_after: int  # samples the estimate needs before it is used
    cold_after: int  # steps before the one cold re-plan (0: none); needs the estimate
    cold_precharge_levels_mpa: list[float]  # MPa, the cold re-plan's precharge starts
    hold_limit: float  # s of wall time a waiting stream waits for a due re-plan
    max_delay_ticks: int  # the largest input delay [periods] estimated (0: none)

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> MpcConfig:
        """From validated planner parameters: field f is ``execution.mpc.<f>``."""
        return cls(**{f.name: values[f"execution.mpc.{f.name}"] for f in fields(cls)})

    def every(self, period: float) -> int:
        """Steps between re-plans at control period ``period`` [s] (at least 1)."""
        return max(1, int(round(1.0 / (self.rate_hz * period))))

    def lookahead(self, period: float) -> int:
        """Steps between a re-plan's start and the step its commands apply from: the
        deadline rounded up to whole periods (at least 1)."""
        return max(1, math.ceil(self.deadline / period - 1e-9))


@dataclass
class MpcStats:
    """What the re-planning did during one throw; solve times in s of wall time."""

    started: int = 0
    accepted: int = 0
    late: int = 0
    failed: int = 0
    rejected: int = 0
    cold: int = 0  # cold re-plans run
    cold_taken: int = 0  # ... of which the cold plan was the one returned
    delay_ticks: int = 0  # the input delay in force at the end [periods]
    delay_changes: int = 0  # times the estimated delay changed
    solve_times: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the counts and the median / max of solve time and iterations."""
        times, iters = np.array(self.solve_times), np.array(self.iterations)
        return {"replans": self.started, "accepted": self.accepted, "late": self.late,
                "failed": self.failed, "rejected": self.rejected, "cold": self.cold,
                "cold_taken": self.cold_taken, "delay_ticks": self.delay_ticks,
                "delay_changes": self.delay_changes,
                "solve_time_s": {"median": float(np.median(times)) if times.size else None,
                                 "max": float(times.max()) if times.size else None},
                "iterations": {"median": float(np.median(iters)) if iters.size else None,
                               "max": int(iters.max()) if iters.size else None}}


@dataclass(frozen=True)
class Replan:
    """One finished re-plan: the rest of the throw from step ``step``."""

    step: int
    solution: ilqg.Solution  # horizon N - step
    warm_cost: float  # the plan in force, from the same predicted state
    solve_time: float  # s of wall time
    cold: bool = False  # the solution came from a cold start

    @property
    def problem(self) -> str:
        """Why the plan in force should stay ("" if this one may replace it)."""
        sol = self.solution
        if sol.status == "failed" or not np.isfinite(sol.cost) \
                or not np.all(np.isfinite(sol.u)):
            return f"failed: {sol.reason}"
        if sol.cost > self.warm_cost * (1.0 + COST_SLACK) + COST_SLACK:
            return f"rejected: cost {sol.cost:.6g} above the plan in force's {self.warm_cost:.6g}"
        return ""


class ArmEstimate:
    """Inertia, viscous friction and PAM force scale of the real arm, relative to the
    model's ``arm``, from consecutive measured samples (pure, O(1) per sample).

    The equation of motion ``I a = s tau_p(P, theta) + tau_m - b theta_dot - c(theta_dot)
    + g sin(theta)`` holds (I, s, b) almost linearly over one period. Each period gives
    one row of the linear regression of the relative deviations d (I = (1 + d_I)
    I_model, ...): the measured velocity at its end minus the model's own step from the
    measured state at its start, against that step's sensitivities to d (finite
    differences), in N m. The prior pulls d towards 0 (PRIOR_SAMPLES, PRIOR_TORQUE); the
    scales are bounded to ESTIMATE_BOUNDS.

    The fit is very sensitive to the pressure's noise: give it the observer's pressure
    (:mod:`pam_hybrid_control.execution.observer`; on `mild`, 2 kPa of noise, the raw
    pressure gave a force scale of 0.76 for the true 0.95). Periods at the dead zone's
    edge (0 < tau_p < EDGE_TORQUE) or across it are left out.
    """

    def __init__(self, arm: ArmModel, period: float) -> None:
        self.arm, self.period = arm, period
        self._law = plant_force_law(arm)
        # The fit is of the relative deviations d (scale = 1 + d); the prior: d = 0.
        self._normal = np.eye(3) * PRIOR_SAMPLES * PRIOR_TORQUE ** 2
        self._rhs = np.zeros(3)
        self._target_squares = 0.0
        self._linearisation = self._linearised(np.zeros(3))
        self.samples = 0
        self._last: tuple[int, np.ndarray, tuple[float, float]] | None = None

    def add(self, step: int, x: np.ndarray, u: np.ndarray, pressure_std: float = 0.0) -> None:
        """The measured state x (3,) at ``step`` and the command u = (P_ref [MPa], tau_m
        [N m]) applied from it on; a row is added when the previous step's sample is
        known. ``pressure_std`` [MPa]: the standard error of x's pressure (the observer's
        :attr:`~pam_hybrid_control.execution.observer.PressureObserver.uncertainty`)."""
        x = np.array(x, float)
        if not np.all(np.isfinite(x)):
            self._last = None
            return
        last = self._last
        if last is not None and last[0] == step - 1:
            self._add_row(last, x, pressure_std)
        self._last = (step, x, (float(u[0]), float(u[1])))

    def _add_row(self, last: tuple[int, np.ndarray, tuple[float, float]],
                 x: np.ndarray, pressure_std: float) -> None:
        arm, (_, x0, u0) = self.arm, last
        lower, upper = arm.theta_lower, arm.theta_upper
        if not (lower <= x0[0] <= upper and lower <= x[0] <= upper):
            return  # at a hard stop the equation of motion does not hold
        tau_p0 = pam_torque(x0[2], x0[0], arm, self._law)[0]
        tau_p1 = pam_torque(x[2], x[0], arm, self._law)[0]
        if 0.0 < 0.5 * (tau_p0 + tau_p1) < EDGE_TORQUE or (tau_p0 > 0.0) != (tau_p1 > 0.0):
            return  # at the dead zone's edge, or across it (the clamp's kink)
        if pressure_std > 0.0 and max(self._torque_spread(x0, tau_p0, pressure_std),
                                      self._torque_spread(x, tau_p1, pressure_std)) > 0.0:
            return  # the pressure's uncertainty leaves the muscle torque uncertain
        # The model's own step from x0 and its sensitivity to each relative deviation
        # (finite differences of the same step): the discretisation cancels, so a right
        # model fits exactly (d = 0).
        u = np.array(u0)
        center, varied = self._linearisation
        velocity = rk4_step(x0, u, self.period, varied[0], self._law)[1]
        row = np.empty(3)
        for i in range(3):
            row[i] = (rk4_step(x0, u, self.period, varied[i + 1], self._law)[1]
                      - velocity) / STEP
        scale = arm.inertia / self.period  # rows and residual in N m
        row *= scale
        # Linearised about the current estimate (Gauss-Newton, re-centred every
        # RECENTER samples): the step is not linear in the inertia.
        residual = scale * (x[1] - velocity) + row @ center
        self._normal += np.outer(row, row)
        self._rhs += row * residual
        self._target_squares += residual * residual
        self.samples += 1
        if self.samples % RECENTER == 0:
            self._linearisation = self._linearised(self.relative() - 1.0)

    def _torque_spread(self, x: np.ndarray, tau_p: float, pressure_std: float) -> float:
        """By how much [N m] the muscle torque at x (tau_p there) may differ, within
        PRESSURE_BAND standard errors of its pressure, beyond what the fit tolerates
        (TORQUE_TOLERANCE, or TORQUE_TOLERANCE_REL of tau_p): > 0 leaves the period out."""
        band = PRESSURE_BAND * pressure_std
        low, high = (pam_torque(x[2] + dp, x[0], self.arm, self._law)[0] for dp in (-band, band))
        return 0.5 * (high - low) - max(TORQUE_TOLERANCE, TORQUE_TOLERANCE_REL * abs(tau_p))

    def _linearised(self, d: np.ndarray) -> tuple[np.ndarray, tuple[ArmModel, ...]]:
        """The arm at deviations d, and with each deviation raised by STEP."""
        def arm_at(d_i: float, d_s: float, d_b: float) -> ArmModel:
            arm = self.arm
            return arm._replace(inertia=arm.inertia * (1 + d_i),
                                force_scale=arm.force_scale * (1 + d_s),
                                friction=arm.friction * (1 + d_b))
        arms = [arm_at(*d)]
        for i in range(3):
            raised = d.copy()
            raised[i] += STEP
            arms.append(arm_at(*raised))
        return d.copy(), tuple(arms)

    def relative(self) -> np.ndarray:
        """(inertia, force, friction) scales against the model's, bounded."""
        return np.clip(1.0 + np.linalg.solve(self._normal, self._rhs), *ESTIMATE_BOUNDS)

    def _fit(self) -> tuple[np.ndarray, float]:
        """The fitted deviations d (3,) and the residual's mean square [N^2 m^2]."""
        d = np.linalg.solve(self._normal, self._rhs)
        residual = self._target_squares - 2.0 * d @ self._rhs + d @ self._normal @ d
        return d, max(residual, 0.0) / max(self.samples - 3, 1)

    def residual_rms(self) -> float:
        """How well the fitted arm explains the rows so far: the rms residual [N m]."""
        return math.sqrt(self._fit()[1])

    def significant(self) -> np.ndarray:
        """:meth:`relative`, with each scale that lies within SIGNIFICANCE standard
        errors or DEADBAND of the model's (1) set to 1: a model that is right stays as
        it is."""
        d, mean_square = self._fit()
        std = np.sqrt(mean_square * np.diag(np.linalg.inv(self._normal)))
        keep = np.abs(d) > np.maximum(SIGNIFICANCE * std, DEADBAND)
        return np.where(keep, np.clip(1.0 + d, *ESTIMATE_BOUNDS), 1.0)

    def model(self) -> ArmModel:
        """The model's arm with the significantly estimated inertia, friction and force
        scale (see :meth:`significant`)."""
        inertia, force, friction = self.significant()
        arm = self.arm
        return arm._replace(inertia=arm.inertia * inertia, friction=arm.friction * friction,
                            force_scale=arm.force_scale * force)


def solve_rest(spec: ThrowSpec, warm_start: ilqg.Solution, step: int, x_start: np.ndarray,
               options: ilqg.Options, max_iterations: int, deadline: float | None = None,
               cancel: threading.Event | None = None) -> Replan:
    """Re-plan the throw ``spec`` from step ``step`` and state ``x_start`` (3,),
    warm-started from ``warm_start`` (the plan in force, already shifted to ``step``:
    closed loop around it or open loop, whichever rollout costs less); at most
    ``max_iterations`` iterations and until ``deadline`` (time.monotonic())."""
    began = time.monotonic()
    problem = make_problem(spec.shifted(step, x_start))
    # Two warm starts, the cheaper kept: closed loop around the plan in force (pulls a
    # state off the plan back towards it) and its controls open loop. The plan's own
    # gains can blow a closed-loop rollout up (their P_ref gains reach 1e4 MPa/rad at
    # the dead zone's edge): on one mild torque throw the closed-loop start cost 1.3e7,
    # and the local re-plans from it drove the arm into its hard stop.
    closed, opened = ilqg.Solver(problem, options), ilqg.Solver(problem, options)
    closed.start(warm_start=warm_start)
    opened.start(u_init=warm_start.u)
    solver = closed if closed.cost <= opened.cost else opened
    warm_cost = solver.cost
    solution = solver.run(max_iterations=max_iterations, deadline=deadline, cancel=cancel)
    return Replan(step, solution, warm_cost, time.monotonic() - began)


def solve_rest_cold(spec: ThrowSpec, warm_start: ilqg.Solution, step: int,
                    x_start: np.ndarray, options: ilqg.Options, max_iterations: int,
                    strategy: Strategy, mode: str, cancel: threading.Event | None = None
                    ) -> Replan:
    """:func:`solve_rest`, and the rest of the throw from a cold start (``strategy``'s
    start families); the cold plan is returned if it :func:`cold_wins`."""
    began = time.monotonic()
    local = solve_rest(spec, warm_start, step, x_start, options, max_iterations, None, cancel)
    cold = solve_plan(spec.shifted(step, x_start), strategy, mode, cancel=cancel).solution
    spent = time.monotonic() - began
    if cold_wins(spec, local.solution, cold):
        return Replan(step, cold, local.warm_cost, spent, cold=True)
    return Replan(step, local.solution, local.warm_cost, spent, cold=False)


def cold_wins(spec: ThrowSpec, local: ilqg.Solution, cold: ilqg.Solution) -> bool:
    """The cold re-plan replaces the local one: finite, :data:`COLD_GAIN` times cheaper,
    and leaving the movable range no further than the local one does or
    :data:`RANGE_TOLERANCE`."""
    if not (np.isfinite(cold.cost) and np.all(np.isfinite(cold.x))):
        return False
    allowed = max(range_overrun(spec, local.x), RANGE_TOLERANCE)
    return cold.cost * COLD_GAIN < local.cost and range_overrun(spec, cold.x) <= allowed


def range_overrun(spec: ThrowSpec, x: np.ndarray) -> float:
    """How far [rad] the angles of x (N+1, 3) leave the movable range (0 inside)."""
    c = spec.data.cost
    return float(max(0.0, c.theta_lower - x[:, 0].min(), x[:, 0].max() - c.theta_upper))


class RecedingHorizon:
    """The plan in force of one mpc throw, and its re-plans.

    ``plan``: the throw's full-horizon solution (x (N+1, 3), u (N, 2), gains
    (N, 2, 3)); the controller streams it (its x_plan / u_plan / gains are this
    object's arrays, updated in place at each accepted re-plan).
    """

    def __init__(self, spec: ThrowSpec, plan: ilqg.Solution, controller: Controller,
                 options: ilqg.Options, config: MpcConfig,
                 cold: tuple[Strategy, str] | None = None) -> None:
        self.spec, self.options, self.config = spec, options, config
        # (strategy, mode) of the one cold re-plan; None: none (or already run)
        self.cold = cold if config.cold_after > 0 and config.estimate else None
        self.controller = controller
        self.plan = ilqg.Solution(plan.x.copy(), plan.u.copy(), plan.k_ff.copy(),
                                  plan.gains.copy(), plan.cost, [plan.cost], 0, plan.status,
                                  plan.reason)
        controller.x_plan, controller.u_plan = self.plan.x, self.plan.u
        controller.gains = self.plan.gains
        self.stats = MpcStats()
        self.accepted_steps: list[int] = []
        # One estimate per candidate input delay (0 .. max_delay_ticks periods): the
        # rows of each take the commands as that delay would apply them.
        self.estimates = [ArmEstimate(spec.data.arm, spec.data.dt)
                          for _ in range(config.max_delay_ticks + 1)]
        self.estimated_arm: ArmModel | None = None  # in use by the re-plans, once ready
        period = spec.data.dt
        self.every, self.lookahead = config.every(period), config.lookahead(period)

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def estimate(self) -> ArmEstimate:
        """The arm estimate under the input delay in force."""
        return self.estimates[self.controller.delay]

    def applies_at(self, next_index: int) -> int:
        """The step the stream's next command ``next_index`` applies at (the input
        delay in force added)."""
        return next_index + self.controller.delay

    def replan_step(self, next_step: int, last_step: int = -1) -> int | None:
        """The step a re-plan started now should apply from, when the stream's next
        command applies at ``next_step`` (:meth:`applies_at`) and the latest re-plan was
        for ``last_step``: the first multiple of ``every`` after both that is at most
        ``lookahead`` steps ahead (a re-plan starts ``lookahead`` steps before its step);
        None if none is due now or too few steps would remain."""
        step = max(next_step + 1, last_step + 1)
        step = -(-step // self.every) * self.every
        if step - next_step > self.lookahead or self.horizon - step < self.config.min_steps:
            return None
        return step

    def start_state(self, step: int, measured: tuple[int, np.ndarray] | None
                    ) -> np.ndarray | None:
        """The state predicted for ``step`` from ``measured`` = (j, x_j): the model over
        the commands sent and the plan's after them (None without a finite measurement)."""
        if measured is None or not np.all(np.isfinite(measured[1])):
            return None
        j, x = measured
        j = min(max(j, 0), step)
        return self.controller.predict(x, j, step)

    def request(self, step: int, x_start: np.ndarray) -> Callable[..., Replan]:
        """A re-plan from ``step`` (counted as started), as a call ``(deadline=None,
        cancel=None) -> Replan`` that may run in another thread: the model and the
        warm start are taken now, so that what the stream does meanwhile (the estimate,
        an install) cannot change it."""
        self.stats.started += 1
        spec, warm = self._model_spec(), ilqg.shift(self.plan, step)
        options, budget = self.options, self.config.max_iterations
        if self._cold_due(step):
            (strategy, mode), self.cold = self.cold, None
            self.stats.cold += 1

            def run_cold(deadline: float | None = None,
                         cancel: threading.Event | None = None) -> Replan:
                return solve_rest_cold(spec, warm, step, x_start, options, budget, strategy,
                                       mode, cancel)
            return run_cold

        def run(deadline: float | None = None, cancel: threading.Event | None = None
                ) -> Replan:
            return solve_rest(spec, warm, step, x_start, options, budget, deadline, cancel)
        return run

    def _cold_due(self, step: int) -> bool:
        """The cold re-plan is due: not run yet, ``cold_after`` steps passed and the
        estimate in use departs from the model."""
        return (self.cold is not None and step >= self.config.cold_after
                and self.estimated_arm is not None
                and bool(np.any(self.estimate.significant() != 1.0)))

    def observe(self, step: int, x: np.ndarray, pressure_std: float = 0.0) -> None:
        """A measured state x (3,) at ``step`` (its pressure's standard error
        ``pressure_std`` [MPa]), for the arm estimates (with the command each candidate
        delay applies from that step). Call from the stream, in step order."""
        config = self.config
        if not (config.estimate or config.max_delay_ticks) or not 0 <= step < self.horizon:
            return
        for delay, estimate in enumerate(self.estimates):
            estimate.add(step, x, self.controller.applied(step, delay), pressure_std)
        if self.estimate.samples < config.estimate_after:
            return
        self._choose_delay()
        if config.estimate:
            arm = self.estimate.model()
            data = self.spec.data
            self.estimated_arm = arm
            self.controller.step = lambda x, u: rk4_step(x, u, data.dt, arm, data.force)

    def _choose_delay(self) -> None:
        """Put in force the candidate delay whose estimate explains the motion best,
        if it does so DELAY_MARGIN times better than the one in force."""
        rms = [estimate.residual_rms() for estimate in self.estimates]
        best, current = int(np.argmin(rms)), self.controller.delay
        if best != current and rms[best] < DELAY_MARGIN * rms[current]:
            self.controller.delay = self.stats.delay_ticks = best
            self.stats.delay_changes += 1

    def _model_spec(self) -> ThrowSpec:
        arm = self.estimated_arm
        if arm is None:
            return self.spec
        return self.spec._replace(data=self.spec.data._replace(arm=arm))

    def install(self, replan: Replan, next_index: int) -> str:
        """Put ``replan`` in force if it may still apply (the command for its step not
        yet released, given the stream's ``next_index``); "" if installed, else why not
        (counted)."""
        stats = self.stats
        stats.solve_times.append(replan.solve_time)
        stats.iterations.append(replan.solution.iterations)
        if self.applies_at(next_index) > replan.step:
            stats.late += 1
            return (f"late: the command for step {replan.step} was released before the "
                    "re-plan finished")
        problem = replan.problem
        if problem:
            if problem.startswith("failed"):
                stats.failed += 1
            else:
                stats.rejected += 1
            return problem
        s, sol = replan.step, replan.solution
        self.plan.x[s:], self.plan.u[s:] = sol.x, sol.u
        self.plan.k_ff[s:], self.plan.gains[s:] = sol.k_ff, sol.gains
        self.plan.cost = sol.cost
        stats.accepted += 1
        stats.cold_taken += replan.cold
        self.accepted_steps.append(s)
        return ""


class Replanner:
    """Runs the re-plans of a :class:`RecedingHorizon` beside the stream, one at a time,
    in a worker thread of its own (the solver's kernels release the GIL).

    The stream calls :meth:`before_command` before it computes each command and
    :meth:`after_release` after each tick. ``hold``: a lockstep plant's time stands
    still while it waits for the commands, so the stream waits (at most
    ``execution.mpc.hold_limit`` s of wall time, which must stay below the plant's
    ``clock.wait_timeout``) for a re-plan due at its step, and the re-plans have no
    wall-clock deadline: the throw then does not depend on the machine's load.
    Otherwise (a plant on the wall clock) the stream never waits: a re-plan that is not
    done when its step is released is late, and the cold re-plan is not run.
    """

    def __init__(self, horizon: RecedingHorizon, hold: bool, on_accepted: Any = None) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.horizon, self.hold = horizon, hold
        self.hold_limit = horizon.config.hold_limit
        if not hold:
            horizon.cold = None  # a cold solve (~1 s) can never be in time for its step
        self.on_accepted = on_accepted  # called with each Replan put in force
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpc")
        self._running: tuple[int, Any] | None = None  # (step, Future[Replan])
        self._cancel = threading.Event()
        self._last_step = -1  # the latest step a re-plan was started for
        self._observed = -1
        self.last_problem = ""  # why the latest finished re-plan was not put in force

    def before_command(self, k: int) -> None:
        """Command ``k`` is about to be computed: put a finished re-plan in force (or,
        holding, the one due at ``k`` once it finishes)."""
        if self._running is None:
            return
        step, future = self._running
        if not future.done() and self.hold and step <= self.horizon.applies_at(k):
            try:
                future.result(timeout=self.hold_limit)
            except Exception:  # noqa: BLE001 - judged below, from the future itself
                pass
        if future.done():
            self._running = None
            self._finish(future, k)

    def _finish(self, future: Any, next_index: int) -> None:
        try:
            replan = future.result()
        except Exception as err:  # noqa: BLE001 - a failed solve keeps the plan in force
            self.horizon.stats.failed += 1
            self.last_problem = f"failed: {type(err).__name__}: {err}"
            return
        self.last_problem = self.horizon.install(replan, next_index)
        if not self.last_problem and self.on_accepted is not None:
            self.on_accepted(replan)

    def after_release(self, next_index: int, measured: tuple[int, np.ndarray] | None,
                      pressure_std: float = 0.0) -> None:
        """The stream's next command is ``next_index`` and the latest measurement is
        ``measured`` (step, x; its pressure's standard error ``pressure_std`` [MPa]):
        feed the estimate; start the next re-plan if one is due."""
        rh = self.horizon
        if measured is not None and measured[0] > self._observed:
            self._observed = measured[0]
            rh.observe(*measured, pressure_std)
        if self._running is not None:
            return
        step = rh.replan_step(rh.applies_at(next_index), self._last_step)
        if step is None:
            return
        x_start = rh.start_state(step, measured)
        if x_start is None:
            return
        self._last_step = step
        deadline = None if self.hold else time.monotonic() + rh.config.deadline
        self._running = (step, self._pool.submit(rh.request(step, x_start), deadline,
                                                 self._cancel))

    def close(self) -> None:
        """Stop a running re-plan and the worker (its result is discarded)."""
        self._cancel.set()
        self._pool.shutdown(wait=False, cancel_futures=True)
