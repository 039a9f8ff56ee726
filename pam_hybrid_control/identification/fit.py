"""Fit the model to records: the valve lag on the pressure, then the arm on the motion.

Two stages, because the model is block-triangular: the valve lag
``P_dot = (P_ref - P) / t_c`` does not depend on the arm, so the fill and vent time
constants are identifiable from the pressure channel alone, and the arm's
parameters from the angle and velocity once the pressure is known.

1. **Valve.** Each record's pressure is simulated open-loop from its start through
   the applied P_ref and compared with the measured (noisy) pressure. Besides
   ``tau_fill``/``tau_vent`` (when fitted) each record's start pressure is a free
   nuisance parameter: the sensor's noise on the first sample would otherwise pass
   for a venting muscle. The fitted pressure trajectory, noise-free, drives stage 2.
2. **Arm.** Multiple shooting: every record is cut into segments of
   ``segment`` seconds; each segment starts from the measured angle and velocity and
   the stage-1 pressure and is simulated through the applied commands; the
   residuals are the predicted minus measured angle and velocity. Short segments
   keep the problem nearly linear and well conditioned where one 3 s simulation
   would diverge from the measurement (a swinging arm) and bury the parameters in
   the end of the throw.

Both stages use scipy's ``least_squares`` on finite differences, in two passes:
a linear loss with nominal sensor scales, then the residuals scaled by each
channel's own level (1.4826 x their median absolute deviation at the first
optimum) under a robust ``soft_l1`` loss, so a channel's noise or a few outliers
weigh what they should. Positive parameters are fitted as the logarithm of their
ratio to the current model.

Confidence intervals are the 95 % intervals of the Gauss-Newton covariance
``s^2 (J^T J)^-1`` at the optimum (J the Jacobian of the scaled residuals, s^2 their
variance). A parameter whose interval is wider than ``max_relative_ci`` (relative
half-width; an absolute ``coulomb_ci`` for the Coulomb friction) is *not excited* by
the records: it keeps its current value, the others are fitted again without it,
and the result carries a warning naming the excitation that would pin it
(:data:`~.parameters.FITTABLE`). The intervals assume white residuals; serially
correlated model error makes them optimistic.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from pam_hybrid_control.identification.parameters import (
    ARM,
    DEFAULT_FIT,
    FITTABLE,
    VALVE,
    check_fit_names,
    with_values,
)
from pam_hybrid_control.identification.records import Record
from pam_hybrid_control.identification.simulate import (
    Integration,
    simulate,
    simulate_segments,
)
from pam_hybrid_control.model.arm import PRESSURE, THETA, THETA_DOT, ArmModel

Z95 = 1.959963984540054  # two-sided 95 % quantile of the normal distribution
# Nominal sensor scales of the first pass [rad, rad/s, MPa] and the floors of the
# measured residual levels of the second (a noise-free channel must not weigh ~inf).
NOMINAL_SCALE = {"theta": 1e-3, "theta_dot": 1e-2, "pressure": 1e-3}
SCALE_FLOOR = {"theta": 1e-5, "theta_dot": 1e-4, "pressure": 1e-5}
ROBUST_LOSS, ROBUST_F_SCALE = "soft_l1", 2.0
LOG_RATIO_BOUND = math.log(10.0)  # a fitted parameter stays within x/10 .. x10 of the model
SINGULAR = 1e-10  # relative singular value below which a direction is not identified
DIFF_STEP = 1e-6


@dataclass(frozen=True)
class FitOptions:
    """``segment`` [s]: length of the multiple-shooting segments of the arm stage;
    ``max_relative_ci``: the widest relative 95 % half-width of a parameter deemed
    excited; ``coulomb_ci`` [N m]: the same, absolute, for the Coulomb friction;
    ``delay_ticks``: the plant's extra input delay (periods) the records were made
    with (the commands then apply that much later than recorded)."""

    segment: float = 0.5
    max_relative_ci: float = 0.1
    coulomb_ci: float = 0.05
    delay_ticks: int = 0

    def validate(self) -> None:
        if not self.segment > 0.0:
            raise ValueError(f"--segment must be positive, got {self.segment}")
        if not self.max_relative_ci > 0.0 or not self.coulomb_ci > 0.0:
            raise ValueError("the confidence limits must be positive")
        if not 0 <= self.delay_ticks <= 1000:
            raise ValueError(f"--delay-ticks must be in 0..1000, got {self.delay_ticks}")


@dataclass
class Estimate:
    """One fitted parameter: ``value`` (what the fitted model uses), ``current`` (the
    model's before), the 95 % interval, whether the records pinned it, and, if not,
    ``fitted`` (the estimate it was not trusted with) and a warning."""

    name: str
    key: str
    unit: str
    value: float
    current: float
    ci95: tuple[float, float]
    excited: bool
    fitted: float
    warning: str | None = None

    @property
    def change(self) -> float:
        """Relative change against the current model (value / current - 1)."""
        return self.value / self.current - 1.0 if self.current else math.nan

    def as_dict(self) -> dict[str, Any]:
        return {"value": self.value, "ci95": list(self.ci95), "current": self.current,
                "change": self.change if self.current else None, "excited": self.excited,
                "fitted": self.fitted, "unit": self.unit, "warning": self.warning}


@dataclass
class Identification:
    """The result of :func:`identify`: estimates by ``--fit`` name, the model before
    and after, residuals (aggregate and per record), the held-out check."""

    estimates: dict[str, Estimate]
    before: ArmModel
    after: ArmModel
    residuals: dict[str, dict[str, float | None]]
    records: list[dict[str, Any]]
    validation: dict[str, Any] | None
    warnings: list[str]
    elapsed_s: float
    start_pressures: list[float] = field(default_factory=list)

    def parameters(self) -> dict[str, dict[str, Any]]:
        """{"<yaml key>": {"value": v, "ci95": [lo, hi], ...}} (``--json``)."""
        return {e.key: e.as_dict() for e in self.estimates.values()}

    def overrides(self) -> dict[str, float]:
        """The fitted model as YAML keys and values (every fitted parameter)."""
        return {e.key: e.value for e in self.estimates.values()}


# ------------------------------------------------------------------------- the stages

@dataclass
class _Stage:
    """One least-squares problem: z = [free parameters..., nuisance...]."""

    names: tuple[str, ...]  # the free model parameters, in FITTABLE order
    base: ArmModel  # their reference values (log ratios are relative to these)
    n_nuisance: int  # further coordinates the residuals read (start pressures)

    def arm(self, z: np.ndarray) -> ArmModel:
        values = {}
        for i, name in enumerate(self.names):
            reference = getattr(self.base, name)
            values[name] = reference * math.exp(z[i]) if FITTABLE[name].log else z[i]
        return with_values(self.base, values)

    def start(self, arm: ArmModel | None = None) -> np.ndarray:
        """z of ``arm``'s values (default: the base's)."""
        arm = arm or self.base
        return np.array([math.log(getattr(arm, n) / getattr(self.base, n)) if FITTABLE[n].log
                         else getattr(arm, n) for n in self.names])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        # Only the log ratios are bounded: a start on a bound (a Coulomb friction or a
        # start pressure of 0) stalls scipy's trf, so those are free and clamped after.
        low = [-LOG_RATIO_BOUND if FITTABLE[n].log else -np.inf for n in self.names]
        high = [LOG_RATIO_BOUND if FITTABLE[n].log else np.inf for n in self.names]
        return (np.array(low + [-np.inf] * self.n_nuisance),
                np.array(high + [np.inf] * self.n_nuisance))


Residuals = Callable[[np.ndarray, dict[str, float]], np.ndarray]


def _channel_levels(raw: dict[str, np.ndarray]) -> dict[str, float]:
    """1.4826 x the median absolute deviation of each channel's raw residuals."""
    levels = {}
    for channel, values in raw.items():
        finite = values[np.isfinite(values)]
        mad = float(np.median(np.abs(finite - np.median(finite)))) if finite.size else 0.0
        levels[channel] = max(1.4826 * mad, SCALE_FLOOR[channel])
    return levels


def _solve(stage: _Stage, raw: Callable[[np.ndarray], dict[str, np.ndarray]],
           z0: np.ndarray, robust: bool = True
           ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Two-pass least squares (module doc; ``robust`` false: the first pass only).
    Returns z, the Jacobian and cost of the last pass's scaled residuals, and the
    number of residuals."""
    bounds = stage.bounds()
    z0 = np.clip(z0, bounds[0], bounds[1])

    def scaled(z: np.ndarray, scale: dict[str, float]) -> np.ndarray:
        parts = raw(z)
        out = np.concatenate([parts[c] / scale[c] for c in parts])
        return np.where(np.isfinite(out), out, 1e6)  # a blown-up simulation is far off

    first = least_squares(scaled, z0, bounds=bounds, args=(NOMINAL_SCALE,), x_scale="jac",
                          diff_step=DIFF_STEP, max_nfev=300)
    if not robust:
        return first.x, first.jac, float(first.cost), int(first.fun.size)
    levels = _channel_levels(raw(first.x))
    second = least_squares(scaled, first.x, bounds=bounds, args=(levels,), loss=ROBUST_LOSS,
                           f_scale=ROBUST_F_SCALE, x_scale="jac", diff_step=DIFF_STEP,
                           max_nfev=300)
    return second.x, second.jac, float(second.cost), int(second.fun.size)


def _standard_errors(jac: np.ndarray, cost: float, m: int, n_free: int) -> np.ndarray:
    """Standard errors of the first ``n_free`` coordinates of z (inf: not identified)."""
    n = jac.shape[1]
    if n == 0 or m <= n:
        return np.full(n_free, np.inf)
    s2 = 2.0 * cost / (m - n)
    _, singular, vt = np.linalg.svd(jac, full_matrices=False)
    if singular.size == 0 or singular[0] == 0.0:
        return np.full(n_free, np.inf)
    weak = singular < SINGULAR * singular[0]
    inverse = np.where(weak, 0.0, 1.0 / np.where(weak, 1.0, singular) ** 2)
    variance = (vt.T ** 2) @ inverse * s2
    out = np.sqrt(variance[:n_free])
    # A parameter with a share in a direction the data do not see is not identified.
    null_share = (vt[weak, :n_free] ** 2).sum(axis=0) if weak.any() else np.zeros(n_free)
    out[null_share > 1e-6] = np.inf
    return out


def _physical(name: str, value: float) -> float:
    """A fitted value as the model may use it (a friction torque is not negative)."""
    return value if FITTABLE[name].log else max(0.0, value)


def _interval(name: str, value: float, z: float, sigma: float) -> tuple[float, float]:
    if not math.isfinite(sigma):
        return (0.0, math.inf)
    if FITTABLE[name].log:
        return (value * math.exp(-Z95 * sigma), value * math.exp(Z95 * sigma))
    return (max(0.0, value - Z95 * sigma), value + Z95 * sigma)


def _pinned(name: str, sigma: float, options: FitOptions) -> bool:
    if not math.isfinite(sigma):
        return False
    if FITTABLE[name].log:
        return math.expm1(Z95 * sigma) <= options.max_relative_ci
    return Z95 * sigma <= options.coulomb_ci


def _initial(names: tuple[str, ...], base: ArmModel, make_raw: Callable[[_Stage], Any],
             nuisance0: np.ndarray, options: FitOptions
             ) -> tuple[ArmModel, np.ndarray, tuple[str, ...]]:
    """One plain least-squares solve of ``names`` and the nuisance: a starting point,
    and which of ``names`` it pins (the joint fit need not try the others)."""
    stage = _Stage(names, base, len(nuisance0))
    z, jac, cost, m = _solve(stage, make_raw(stage), np.concatenate([stage.start(), nuisance0]),
                             robust=False)
    sigma = _standard_errors(jac, cost, m, len(names))
    pinned = tuple(n for i, n in enumerate(names) if _pinned(n, sigma[i], options))
    return stage.arm(z), z[len(names):], pinned


def _fit_stage(names: tuple[str, ...], base: ArmModel, start: ArmModel,
               make_raw: Callable[[_Stage], Any], nuisance0: np.ndarray,
               options: FitOptions, first: tuple[str, ...] | None = None
               ) -> tuple[dict[str, Estimate], ArmModel, np.ndarray]:
    """Fit ``names`` (from ``start``'s values) and the nuisance; drop those not excited
    and fit the rest again. ``first``: the names to try first (those a starting
    solve pinned); the others are judged on one fit with all of ``names``.
    Returns the estimates, the arm with the trusted values, the nuisance."""
    estimates: dict[str, Estimate] = {}
    screened = tuple(n for n in names if first is not None and n not in first)
    if screened:
        # The intervals of the parameters screened out, from one fit of everything.
        stage = _Stage(names, base, len(nuisance0))
        z, jac, cost, m = _solve(stage, make_raw(stage),
                                 np.concatenate([stage.start(start), nuisance0]), robust=False)
        sigma = _standard_errors(jac, cost, m, len(names))
        arm = stage.arm(z)
        for i, name in enumerate(names):
            if name in screened:
                value = _physical(name, float(getattr(arm, name)))
                estimates[name] = _not_excited(name, base, value,
                                               _interval(name, value, z[i], sigma[i]))
        names = tuple(n for n in names if n not in screened)
    free = names
    nuisance = nuisance0
    n_nuisance = len(nuisance0)
    arm = base
    first_pass: dict[str, tuple[float, tuple[float, float]]] = {}
    while True:
        stage = _Stage(free, base, n_nuisance)
        z, jac, cost, m = _solve(stage, make_raw(stage),
                                 np.concatenate([stage.start(start), nuisance]))
        sigma = _standard_errors(jac, cost, m, len(free))
        arm = stage.arm(z)
        nuisance = z[len(free):]
        dropped = []
        for i, name in enumerate(free):
            value = _physical(name, float(getattr(arm, name)))
            interval = _interval(name, value, z[i], sigma[i])
            first_pass.setdefault(name, (value, interval))
            if not _pinned(name, sigma[i], options):
                dropped.append(name)
            estimates[name] = Estimate(name, FITTABLE[name].key, FITTABLE[name].unit, value,
                                       float(getattr(base, name)), interval, True, value)
        if not dropped:
            break
        for name in dropped:
            estimates[name] = _not_excited(name, base, *first_pass[name])
        free = tuple(n for n in free if n not in dropped)
        if not free:
            stage = _Stage((), base, n_nuisance)
            z, *_ = _solve(stage, make_raw(stage), nuisance)
            nuisance, arm = z, base
            break
    return estimates, arm, nuisance


def _not_excited(name: str, base: ArmModel, fitted: float,
                 interval: tuple[float, float]) -> Estimate:
    """The estimate of a parameter the records do not pin: kept at its current value,
    with a warning naming the excitation that would pin it."""
    f = FITTABLE[name]
    current = float(getattr(base, name))
    return Estimate(name, f.key, f.unit, current, current, interval, False, fitted,
                    f"{f.key} is not excited by these records (95 % interval "
                    f"{_format_interval(interval, f.unit)}): kept at the current {current:.6g};"
                    f" to pin it, record {f.excitation}")


def _format_interval(interval: tuple[float, float], unit: str) -> str:
    lo, hi = interval
    text = f"[{lo:.4g}, {hi:.4g}]" if math.isfinite(hi) else "unbounded"
    return f"{text} {unit}".rstrip()


# -------------------------------------------------------------------- per-record work

@dataclass
class _Prepared:
    """A record with what the stages need: its commands as the plant applied them."""

    record: Record
    commands: np.ndarray  # (N, 2), delayed and clipped
    seen: np.ndarray  # (N+1,) bool, angle and velocity measured
    pressure_seen: np.ndarray  # (N+1,) bool

    @property
    def x0(self) -> np.ndarray:
        r = self.record
        return np.array([r.theta[0], r.theta_dot[0], 0.0])


def _prepare(record: Record, integration: Integration, delay_ticks: int) -> _Prepared:
    if abs(record.period - integration.period) > 1e-9:
        raise ValueError(f"record {record.name}: period {record.period:g} s, the model's "
                         f"model.control_period is {integration.period:g} s")
    commands = record.commands
    if delay_ticks:
        commands = np.vstack([np.zeros((delay_ticks, 2)), commands[:-delay_ticks]])
    seen = np.isfinite(record.theta) & np.isfinite(record.theta_dot)
    if not seen[0]:
        raise ValueError(f"record {record.name}: no measured start state (step 0)")
    return _Prepared(record, integration.clip(commands), seen, np.isfinite(record.pressure))


def _pressure_trajectory(arm: ArmModel, integration: Integration, prepared: _Prepared,
                         start_pressure: float) -> np.ndarray:
    x0 = prepared.x0
    x0[PRESSURE] = start_pressure
    return simulate(arm, integration, prepared.commands, x0)[:, PRESSURE]


def _segments(prepared: _Prepared, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment (start, end) steps: a start every ``length`` steps at a measured sample."""
    n = prepared.record.horizon
    starts, ends = [], []
    k = 0
    while k < n:
        while k < n and not prepared.seen[k]:
            k += 1
        if k >= n:
            break
        end = min(k + length, n)
        starts.append(k)
        ends.append(end)
        k = end
    return np.array(starts, np.int64), np.array(ends, np.int64)


def _arm_prediction(arm: ArmModel, integration: Integration, prepared: _Prepared,
                    pressure: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    r = prepared.record
    x_starts = np.column_stack([r.theta[starts], r.theta_dot[starts], pressure[starts]])
    return simulate_segments(arm, integration, prepared.commands, starts, ends, x_starts)


def _motion_residuals(predicted: np.ndarray, prepared: _Prepared) -> dict[str, np.ndarray]:
    r = prepared.record
    use = prepared.seen & np.isfinite(predicted[:, THETA])
    return {"theta": predicted[use, THETA] - r.theta[use],
            "theta_dot": predicted[use, THETA_DOT] - r.theta_dot[use]}


# ------------------------------------------------------------------------------- fit

@dataclass
class _Fit:
    estimates: dict[str, Estimate]
    arm: ArmModel
    start_pressures: np.ndarray


def _fit(prepared: Sequence[_Prepared], names: tuple[str, ...], arm0: ArmModel,
         integration: Integration, options: FitOptions) -> _Fit:
    """Staged starting points (valve on the pressure, then the arm on the motion), then
    the joint fit of everything on every channel, which decides what is excited."""
    valve_names = tuple(n for n in names if FITTABLE[n].stage == VALVE)
    arm_names = tuple(n for n in names if FITTABLE[n].stage == ARM)
    length = max(1, int(round(options.segment / integration.period)))
    cuts = [_segments(p, length) for p in prepared]

    memo: dict[tuple[float, ...], list[np.ndarray]] = {}

    def pressures_of(arm: ArmModel, start_pressures: np.ndarray) -> list[np.ndarray]:
        # The pressure depends on the valve only: the arm's finite differences reuse it.
        key = (arm.tau_fill, arm.tau_vent, *start_pressures)
        if key not in memo:
            if len(memo) > 64:
                memo.clear()
            memo[key] = [_pressure_trajectory(arm, integration, p, start_pressures[i])
                         for i, p in enumerate(prepared)]
        return memo[key]

    def pressure_residuals(pressures: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([pressure[p.pressure_seen] - p.record.pressure[p.pressure_seen]
                               for p, pressure in zip(prepared, pressures, strict=True)])

    def motion_residuals(arm: ArmModel, pressures: list[np.ndarray]) -> dict[str, np.ndarray]:
        parts = [_motion_residuals(_arm_prediction(arm, integration, p, pressures[i],
                                                   *cuts[i]), p)
                 for i, p in enumerate(prepared)]
        return {c: np.concatenate([part[c] for part in parts]) for c in ("theta", "theta_dot")}

    def valve_raw(stage: _Stage) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
        return lambda z: {"pressure": pressure_residuals(
            pressures_of(stage.arm(z), z[len(stage.names):]))}

    p0 = np.array([max(float(np.nan_to_num(p.record.pressure[0])), 0.0) for p in prepared])
    valve_arm, p0, valve_pinned = _initial(valve_names, arm0, valve_raw, p0, options)
    if not arm_names:
        estimates, arm, p0 = _fit_stage(valve_names, arm0, valve_arm, valve_raw, p0, options,
                                        valve_pinned)
        return _result(estimates, names, arm0, p0)
    fixed_pressures = pressures_of(valve_arm, p0)

    def arm_raw(stage: _Stage) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
        return lambda z: motion_residuals(stage.arm(z), fixed_pressures)

    start, _, arm_pinned = _initial(arm_names, valve_arm, arm_raw, np.empty(0), options)

    def joint_raw(stage: _Stage) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
        def raw(z: np.ndarray) -> dict[str, np.ndarray]:
            arm = stage.arm(z)
            pressures = pressures_of(arm, z[len(stage.names):])
            return {"pressure": pressure_residuals(pressures),
                    **motion_residuals(arm, pressures)}
        return raw

    estimates, _, p0 = _fit_stage(names, arm0, start, joint_raw, p0, options,
                                  valve_pinned + arm_pinned)
    return _result(estimates, names, arm0, p0)


def _result(estimates: dict[str, Estimate], names: tuple[str, ...], arm0: ArmModel,
            start_pressures: np.ndarray) -> _Fit:
    ordered = {n: estimates[n] for n in names}
    return _Fit(ordered, with_values(arm0, {n: e.value for n, e in ordered.items()}),
                start_pressures)


def _rms(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(finite ** 2))) if finite.size else None


def evaluate(arm: ArmModel, integration: Integration, prepared: _Prepared,
             start_pressure: float, segment: float) -> dict[str, float | None]:
    """How well ``arm`` predicts one record: RMS of the segment predictions' angle and
    velocity errors, of the open-loop pressure, and the open-loop angle error (mean
    and max |e_theta|) from the measured start."""
    pressure = _pressure_trajectory(arm, integration, prepared, start_pressure)
    length = max(1, int(round(segment / integration.period)))
    motion = _motion_residuals(_arm_prediction(arm, integration, prepared, pressure,
                                               *_segments(prepared, length)), prepared)
    x0 = prepared.x0
    x0[PRESSURE] = start_pressure
    open_loop = simulate(arm, integration, prepared.commands, x0)
    r = prepared.record
    e_theta = open_loop[prepared.seen, THETA] - r.theta[prepared.seen]
    e_pressure = pressure[prepared.pressure_seen] - r.pressure[prepared.pressure_seen]
    return {"theta_rad": _rms(motion["theta"]), "theta_dot_rad_s": _rms(motion["theta_dot"]),
            "pressure_mpa": _rms(e_pressure),
            "open_loop_mean_abs_error_theta_rad": float(np.mean(np.abs(e_theta))),
            "open_loop_max_abs_error_theta_rad": float(np.max(np.abs(e_theta)))}


def _pooled(per_record: Sequence[dict[str, float | None]],
            weights: Sequence[int]) -> dict[str, float | None]:
    """Per-record figures pooled: RMS over all samples, mean/max over the records."""
    out: dict[str, float | None] = {}
    for key in per_record[0]:
        values = [(r[key], w) for r, w in zip(per_record, weights, strict=True)
                  if r[key] is not None]
        if not values:
            out[key] = None
        elif key.startswith("open_loop_max"):
            out[key] = max(v for v, _ in values)
        elif key.startswith("open_loop_mean"):
            out[key] = sum(v * w for v, w in values) / sum(w for _, w in values)
        else:
            out[key] = math.sqrt(sum(v * v * w for v, w in values) / sum(w for _, w in values))
    return out


def _start_pressure(arm: ArmModel, integration: Integration, prepared: _Prepared,
                    options: FitOptions) -> float:
    """A held-out record's start pressure, fitted with the model held (a state, not a
    parameter)."""
    return float(_fit([prepared], (), arm, integration, options).start_pressures[0])


def _validation(prepared: Sequence[_Prepared], names: tuple[str, ...], arm0: ArmModel,
                integration: Integration, options: FitOptions) -> dict[str, Any]:
    """Leave one out: fit on the other records, predict the one left out."""
    folds = []
    for i, held in enumerate(prepared):
        others = [p for j, p in enumerate(prepared) if j != i]
        fold = _fit(others, names, arm0, integration, options)
        p0_before = _start_pressure(arm0, integration, held, options)
        p0_after = _start_pressure(fold.arm, integration, held, options)
        folds.append({
            "held_out": held.record.name,
            "fitted_on": [p.record.name for p in others],
            "parameters": {e.key: e.value for e in fold.estimates.values()},
            "before": evaluate(arm0, integration, held, p0_before, options.segment),
            "after": evaluate(fold.arm, integration, held, p0_after, options.segment),
        })
    return {"method": "leave-one-out", "folds": folds}


def identify(records: Sequence[Record], arm0: ArmModel, integration: Integration,
             names: Sequence[str] = DEFAULT_FIT, options: FitOptions | None = None,
             validate: bool = True) -> Identification:
    """Fit ``names`` (``--fit`` names) of ``arm0`` (the current model) to ``records``
    (see the module doc). With ``validate`` and two or more records, also the
    leave-one-out check."""
    options = options or FitOptions()
    options.validate()
    names = check_fit_names(names)
    if not records:
        raise ValueError("no records to identify from")
    started = time.perf_counter()
    prepared = [_prepare(r, integration, options.delay_ticks) for r in records]
    fit = _fit(prepared, names, arm0, integration, options)
    per_record = []
    for i, p in enumerate(prepared):
        p0_before = _start_pressure(arm0, integration, p, options)
        per_record.append({
            "name": p.record.name, "path": p.record.path, "mode": p.record.mode,
            "execution": p.record.execution, "duration_s": p.record.duration,
            "start_pressure_mpa": float(fit.start_pressures[i]),
            "start_pressure_current_mpa": p0_before,
            "before": evaluate(arm0, integration, p, p0_before, options.segment),
            "after": evaluate(fit.arm, integration, p, fit.start_pressures[i], options.segment),
        })
    weights = [int(p.seen.sum()) for p in prepared]
    residuals = {when: _pooled([r[when] for r in per_record], weights)
                 for when in ("before", "after")}
    validation = _validation(prepared, names, arm0, integration, options) \
        if validate and len(prepared) > 1 else None
    warnings = [e.warning for e in fit.estimates.values() if e.warning]
    return Identification(fit.estimates, arm0, fit.arm, residuals, per_record, validation,
                          warnings, time.perf_counter() - started,
                          [float(v) for v in fit.start_pressures])
