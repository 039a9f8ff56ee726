"""Parameters: the schema, the loader of ``config/pam_hybrid.yaml`` and validation.

The YAML file is the one home of every default; this module holds only what a
value must satisfy (type, unit, range). The offline tools load the file with
:func:`load_params`; the ROS nodes declare the same names with descriptors
built from :data:`SCHEMA` and validate updates with :func:`validate_section`,
so a value is judged the same way wherever it enters.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from pam_hybrid_msgs_py.wire import MONITOR_NODE, PLANNER_NODE, PLANT_NODE

ALL_NODES = "/**"  # the params-file key of the section every node reads (model.*, start.*)
NODE_KEYS = (ALL_NODES, PLANNER_NODE, PLANT_NODE, MONITOR_NODE)
COST_MODES = ("pressure", "torque")
START_FAMILIES = ("motor_only", "terminal_burst", "precharge")
EXECUTION_MODES = ("feedforward", "feedforward_scaled", "feedback", "mpc")
MISMATCH_PRESETS = ("nominal", "mild", "hardware_like")  # the plant's named presets
CLOCK_MODES = ("lockstep", "wall")  # the plant's clock.mode
# The longest throw a planner may be asked for (task.horizon) [s]; the plant refuses
# commands stamped further ahead than this.
MAX_HORIZON = 60.0


class ParameterError(ValueError):
    """A parameter is unknown, missing, of the wrong type or out of range."""


@dataclass(frozen=True)
class Spec:
    """What one parameter must be. ``low``/``high`` bound numbers (inclusive
    unless ``open_low``/``open_high``); ``choices`` restricts strings."""

    kind: type
    unit: str
    description: str
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    choices: tuple[str, ...] = ()
    length: int = 0  # for lists: the required length, 0 = any non-empty
    item: type = float  # for lists: float or str

    def allowed(self) -> str:
        """Human-readable statement of the allowed values."""
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.kind is list:
            count = str(self.length) if self.length else "one or more"
            if self.item is str:
                return f"a list of {count} of " + ", ".join(self.choices)
            bounds = "" if self.low is None else f" >= {self.low:g}" if not self.open_low \
                else f" > {self.low:g}"
            return f"a list of {count} finite numbers{bounds} [{self.unit}]"
        if self.kind is bool:
            return "true or false"
        parts = [{float: "a finite number", int: "an integer", str: "a string"}[self.kind]]
        if self.low is not None:
            parts.append(f"{'>' if self.open_low else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"{'<' if self.open_high else '<='} {self.high:g}")
        return " ".join(parts) + (f" [{self.unit}]" if self.unit else "")


def _pos(unit: str, text: str, high: float | None = None) -> Spec:
    return Spec(float, unit, text, low=0.0, open_low=True, high=high)


def _nonneg(unit: str, text: str) -> Spec:
    return Spec(float, unit, text, low=0.0)


def _num(unit: str, text: str, low: float | None = None, high: float | None = None) -> Spec:
    return Spec(float, unit, text, low=low, high=high)


def _weights() -> dict[str, Spec]:
    return {
        "w_via_theta": _nonneg("1/rad^2", "weight on the via-point angle error"),
        "w_via_theta_dot": _nonneg("s^2/rad^2", "weight on the via-point velocity error"),
        "w_final_theta": _nonneg("1/rad^2", "weight on the final angle error"),
        "w_final_theta_dot": _nonneg("s^2/rad^2", "weight on the final velocity error"),
        "w_pam": _nonneg("1/(unit^2 s)", "weight on the PAM effort (P^2 or tau_p^2)"),
        "w_motor": _nonneg("1/(N^2 m^2 s)", "weight on tau_m^2"),
    }


def _mismatch() -> dict[str, Spec]:
    return {
        # A physical range: a scale that rounds the inertia to 0 (5e-324 is > 0) killed
        # the plant at its next tick (division by the inertia).
        "inertia_scale": _num("", "plant inertia = scale * model.inertia", low=0.01,
                              high=100.0),
        "friction_scale": _nonneg("", "plant viscous friction = scale * model.friction"),
        "force_scale": _nonneg("", "plant PAM force = scale * the model's (model.force_scale)"),
        "pressure_noise_pa": _nonneg("Pa", "std of Gaussian noise on the measured pressure "
                                     "(physics uses the true pressure)"),
        "static_friction": _nonneg("N m", "Coulomb friction torque of the plant's joint, "
                                   "added to model.coulomb_friction"),
    }


# Every node's own: keep the process's pages resident (pam_hybrid_control.realtime).
_LOCK_MEMORY = Spec(bool, "", "lock the process's memory in RAM (mlockall), so that no page "
                    "fault pauses it")

MODEL_SCHEMA: dict[str, Spec] = {
    "model.mass": _pos("kg", "arm mass m"),
    "model.com_length": _pos("m", "centre-of-mass length l"),
    "model.inertia": _pos("kg m^2", "joint inertia I"),
    "model.friction": _nonneg("N m s/rad", "viscous joint friction mu"),
    "model.gravity": _nonneg("m/s^2", "gravity g"),
    "model.gravity_sign": _num("", "sign s of the gravity torque s m g l sin(theta)",
                               -1.0, 1.0),
    # At least 1 ms: a node's timers cannot keep a faster period (rclpy, one thread).
    "model.control_period": Spec(float, "s", "control and planning period dt", low=0.001,
                                 high=1.0),
    "model.pressure_low_mpa": _pos("MPa", "pressure P_l of the fitted curve f_l"),
    "model.pressure_high_mpa": _pos("MPa", "pressure P_u of the fitted curve f_u"),
    "model.force_low_coeffs": Spec(list, "N", "[a_l, b_l, c_l] of f_l(alpha)", length=3),
    "model.force_high_coeffs": Spec(list, "N", "[a_u, b_u, c_u] of f_u(alpha)", length=3),
    "model.tau_fill": _pos("s", "pressure time constant while filling"),
    "model.tau_vent": _pos("s", "pressure time constant while venting"),
    "model.pulley_radius": _pos("m", "pulley radius r"),
    "model.pam_length": _pos("m", "PAM natural length l_pam"),
    "model.theta_natural": _num("rad", "angle at which the PAM is at natural length"),
    "model.theta_lower": _num("rad", "lower end of the movable range"),
    "model.theta_upper": _num("rad", "upper end of the movable range"),
    "model.stop_margin": Spec(float, "rad", "the hard joint stops lie this far outside the "
                              "movable range", low=0.0, high=1.0),
    "model.p_ref_max_mpa": _pos("MPa", "valve command limit"),
    "model.tau_motor_max": _pos("N m", "motor torque limit |tau_m|"),
    "model.force_model": Spec(str, "", "force law", choices=("clamped", "paper_affine")),
    "model.force_scale": _pos("", "PAM force = scale * the fitted force"),
    "model.coulomb_friction": _nonneg("N m", "Coulomb (static) friction torque of the joint"),
    "start.theta": _num("rad", "start (rest) angle of a throw"),
    "start.theta_dot": _num("rad/s", "start velocity of a throw"),
    "start.pressure_mpa": _nonneg("MPa", "start PAM pressure of a throw"),
}

PLANNER_SCHEMA: dict[str, Spec] = {
    "lock_memory": _LOCK_MEMORY,
    "task.mode": Spec(str, "", "cost mode", choices=COST_MODES),
    "task.horizon": _pos("s", "horizon T_f", high=MAX_HORIZON),
    "task.via_time": _pos("s", "via-point time T_th"),
    "task.via_theta": _num("rad", "target angle at T_th"),
    "task.via_theta_dot": _num("rad/s", "target velocity at T_th"),
    "task.final_theta": _num("rad", "target angle at T_f"),
    "task.final_theta_dot": _num("rad/s", "target velocity at T_f"),
    **{f"cost.pressure.{k}": v for k, v in _weights().items()},
    **{f"cost.torque.{k}": v for k, v in _weights().items()},
    "cost.w_range": _nonneg("1/(rad^2 s)", "movable-range penalty weight"),
    "solver.smoothing_force": _pos("N", "softplus width eps_F of the planner's force"),
    "solver.max_iterations": Spec(int, "", "iLQG iterations per stage", low=1, high=100000),
    "solver.tolerance": _pos("", "relative cost change that ends a stage", high=1.0),
    "solver.gradient_tolerance": _pos("", "feed-forward step size that ends a stage"),
    "solver.stage_tolerance": _pos("", "relative cost change that ends an intermediate stage",
                                   high=1.0),
    "solver.ranking_tolerance": _pos("", "relative cost change that ends a burst ranking "
                                     "solve", high=1.0),
    "solver.starts.pressure": Spec(list, "", "cold-start families in pressure mode",
                                   item=str, choices=START_FAMILIES),
    "solver.starts.torque": Spec(list, "", "cold-start families in torque mode",
                                 item=str, choices=START_FAMILIES),
    "solver.continuation_widths": Spec(list, "N", "softplus widths of the precharge "
                                       "continuation, wide to narrow", low=0.0, open_low=True),
    "solver.precharge_levels_mpa": Spec(list, "MPa", "valve levels of the precharge starts",
                                        low=0.0),
    "solver.burst_min_duration": _pos("s", "shortest terminal burst tried"),
    "solver.burst_max_duration": _pos("s", "longest terminal burst tried"),
    "solver.burst_stride": Spec(int, "periods", "step between the burst durations tried",
                                low=1, high=1000),
    "solver.burst_candidates": Spec(int, "", "best bursts solved in full", low=1, high=100),
    "task.tolerance_theta": _pos("rad", "largest planned target angle error of a usable plan"),
    "task.tolerance_theta_dot": _pos("rad/s", "largest planned target velocity error of a "
                                     "usable plan"),
    "execution.lead_time": _nonneg("s", "how far ahead of its time a command is sent"),
    "execution.mode": Spec(str, "", "how a plan is executed", choices=EXECUTION_MODES),
    "execution.ff_gain_pressure": _nonneg("", "P_ref multiplier of feedforward_scaled"),
    "execution.ff_gain_motor": _nonneg("", "tau_m multiplier of feedforward_scaled"),
    "execution.feedback_prediction": Spec(bool, "", "feedback predicts the state over the "
                                          "command delay (false: plain iLQG gains)"),
    "execution.feedback_valve": Spec(bool, "", "feedback acts on P_ref too, not only on the "
                                     "motor"),
    "execution.feedback_gains": Spec(str, "", "tracking: TV-LQR gains that hold the plan; "
                                     "plan: the iLQG's own gains", choices=("tracking", "plan")),
    "execution.tracking.w_theta": _pos("1/(rad^2 s)", "tracking gains: angle deviation weight"),
    "execution.tracking.w_theta_dot": _nonneg("s/rad^2", "tracking gains: velocity deviation "
                                              "weight"),
    "execution.tracking.w_valve": _pos("1/(MPa^2 s)", "tracking gains: P_ref correction weight"),
    "execution.tracking.w_motor": _pos("1/(N^2 m^2 s)", "tracking gains: tau_m correction "
                                       "weight"),
    "execution.max_measurement_age": _pos("s", "older measurements make a feedback tick fall "
                                          "back to feed-forward"),
    "execution.pressure_filter_gain": _pos("", "weight of a pressure measurement in the "
                                           "pressure that feedback and mpc use (1: raw)",
                                           high=1.0),
    "execution.mpc.rate_hz": _pos("Hz", "mpc: re-plans per second of throw time", high=1000.0),
    "execution.mpc.max_iterations": Spec(int, "", "mpc: iLQG iterations per re-plan", low=1,
                                         high=1000),
    "execution.mpc.deadline": _pos("s", "mpc: wall time a re-plan may take; its commands "
                                   "apply this far (rounded up to periods) after it starts"),
    "execution.mpc.min_steps": Spec(int, "", "mpc: no re-plan for fewer remaining steps",
                                    low=1, high=100000),
    "execution.mpc.estimate": Spec(bool, "", "mpc: re-plan with inertia, friction and force "
                                   "scale estimated online"),
    "execution.mpc.estimate_after": Spec(int, "", "mpc: samples the online estimate needs "
                                         "before the re-plans use it", low=1, high=100000),
    "execution.mpc.cold_after": Spec(int, "steps", "mpc: the first re-plan from this step on "
                                     "with the estimate in use also starts cold (0: never; "
                                     "lockstep only)", low=0, high=100000),
    "execution.mpc.cold_precharge_levels_mpa": Spec(list, "MPa", "mpc: valve levels of the "
                                                    "cold re-plan's precharge starts", low=0.0),
    "execution.mpc.hold_limit": _pos("s", "mpc, lockstep: wall time the stream waits for a "
                                     "due re-plan (keep below the plant's clock.wait_timeout)"),
    "execution.mpc.max_delay_ticks": Spec(int, "periods", "mpc: the largest input delay "
                                          "estimated online and compensated (0: none)",
                                          low=0, high=25),
    "execution.start_delay": _nonneg("s", "from the end of planning to the first command's time"),
    "execution.measurement_timeout": _pos("s", "measurement silence that refuses or aborts "
                                          "a throw"),
    "execution.max_command_lag": _pos("s", "a command due this long ago when the stream "
                                      "gets to it aborts the throw (the planner fell behind)"),
    "execution.abort_deviation_theta": _nonneg("rad", "a measured angle this far from the plan "
                                               "aborts the throw (0: never)"),
    "execution.start_tolerance_theta": _pos("rad", "allowed angle offset from the start state"),
    "execution.start_tolerance_theta_dot": _pos("rad/s", "allowed velocity at the start"),
    "execution.start_tolerance_pressure_mpa": _pos("MPa", "allowed pressure offset at the "
                                                   "start"),
}

PLANT_SCHEMA: dict[str, Spec] = {
    "lock_memory": _LOCK_MEMORY,
    "substeps": Spec(int, "", "RK4 substeps per control period", low=1, high=1000),
    "command_timeout": _pos("s", "command silence that triggers the safe state"),
    "extra_delay_ticks": Spec(int, "ticks", "deliberate input delay", low=0, high=1000),
    "seed": Spec(int, "", "seed of the pressure-sensor noise (re-seeded at every reset)",
                 low=0, high=2**31 - 1),
    "clock.mode": Spec(str, "", "lockstep: the plant owns time (/clock) and waits for each "
                       "tick's commands during a throw; wall: it ticks on the wall clock "
                       "(fixed at start-up)", choices=CLOCK_MODES),
    "clock.real_time_factor": Spec(float, "", "lockstep, no throw streaming: plant seconds "
                                   "per wall second (0: as fast as possible)", low=0.0,
                                   high=1000.0),
    "clock.wait_timeout": _pos("s", "lockstep: wall time a throw's tick waits for its "
                               "commands before the safe state", high=60.0),
    "mismatch.preset": Spec(str, "", "the mismatch in force: a named preset, or custom "
                            "(the mismatch.* values)", choices=("custom", *MISMATCH_PRESETS)),
    **{f"{prefix}.{k}": v
       for prefix in ("mismatch", *(f"presets.{name}" for name in MISMATCH_PRESETS))
       for k, v in _mismatch().items()},
}

MONITOR_SCHEMA: dict[str, Spec] = {
    "lock_memory": _LOCK_MEMORY,
    "record_dir": Spec(str, "", "folder that receives one record folder per throw"),
    "end_margin": _pos("s", "how long after the plan's horizon to wait for the 'finished' "
                       "event and the last samples before closing a throw", high=60.0),
    "close_delay": _num("s", "trailing messages recorded after a throw has finished",
                        0.0, 10.0),
    "pre_roll": _num("s", "messages kept from before a throw's 'started' event (the plan, "
                     "commands sent ahead) and written into its record", 0.0, 60.0),
}

SCHEMA: dict[str, dict[str, Spec]] = {
    ALL_NODES: MODEL_SCHEMA,
    PLANNER_NODE: PLANNER_SCHEMA,
    PLANT_NODE: PLANT_SCHEMA,
    MONITOR_NODE: MONITOR_SCHEMA,
}


def default_params_path() -> Path:
    """The default ``pam_hybrid.yaml`` (:func:`package_file`)."""
    return package_file(Path("config") / "pam_hybrid.yaml")


def package_file(relative: Path) -> Path:
    """A data file of the package, ``relative`` to the repository root (``config/...``).

    In a source checkout (running from the tree, an editable pip install or
    colcon --symlink-install) the repository's file, so that edits there take
    effect; otherwise the installed copy in ``share/pam_hybrid`` of the package's
    ament prefix, of the prefix the package is installed in, or of ``sys.prefix``.
    If none exists, the repository path (reading it then fails with an error
    that names it).
    """
    import sys

    source_root = Path(str(resources.files("pam_hybrid_control"))).resolve().parent
    in_checkout = source_root / relative
    if in_checkout.is_file() and (source_root / "package.xml").is_file():
        return in_checkout
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("pam_hybrid")) / relative)
    except (ImportError, LookupError, OSError, ValueError):
        pass  # not in the ament index (or no AMENT_PREFIX_PATH): try the prefixes
    # <prefix>/lib/pythonX.Y/site-packages/pam_hybrid_control: the prefix it was
    # installed into (colcon's install/pam_hybrid, a venv), then the interpreter's.
    for prefix in (source_root.parent.parent.parent, Path(sys.prefix)):
        candidates.append(prefix / "share" / "pam_hybrid" / relative)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    return in_checkout


def flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested YAML mapping -> dotted names, as ROS 2 does for a params file."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


# A number as YAML 1.2 and rcl spell it: 3, -2.5, .5, 1e-6, 1.0E+5. PyYAML reads YAML 1.1,
# in which 1e-6 (no dot) is a string, and `ros2 param set` / `ros2 param load` (rclpy's
# get_parameter_value) send such a spelling on as a string parameter.
_NUMBER = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


def as_float(value: Any) -> float | None:
    """``value`` as a float if it is a number (not a bool) or a string spelling one, else
    None. Too large for a float: inf."""
    if isinstance(value, bool):
        return None
    if isinstance(value, str):
        if not _NUMBER.fullmatch(value):
            return None
    elif not isinstance(value, (int, float)):
        return None
    try:
        return float(value)
    except OverflowError:  # an integer beyond the float range
        return math.inf


def _as_list(value: Any) -> list[Any] | None:
    """A list or tuple as a list; a string holding a YAML flow list (what rclpy's
    get_parameter_value makes of a list it cannot type, e.g. ``[1e-05, 0.5]``) parsed."""
    if isinstance(value, str) and value.lstrip().startswith("["):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            return None
    return list(value) if isinstance(value, (list, tuple)) else None


def _complaint(name: str, spec: Spec) -> Callable[[str], ParameterError]:
    def bad(why: str) -> ParameterError:
        return ParameterError(f"parameter '{name}': {why}; allowed: {spec.allowed()}")
    return bad


def _item_spec(spec: Spec) -> Spec:
    """What each item of a list parameter must be."""
    return Spec(spec.item, spec.unit, "", low=spec.low, high=spec.high, open_low=spec.open_low,
                open_high=spec.open_high, choices=spec.choices)


def _why(err: ParameterError) -> str:
    """The reason of an item's error, without its name and allowed values."""
    return str(err).split(": ", 1)[1].split("; allowed")[0]


def typed_value(name: str, value: Any, spec: Spec) -> Any:
    """``value`` in the type of ``spec`` without judging its range: any number spelling
    (int, float, a string such as ``'1e-6'``) as a float, a tuple as a list. Raises
    ParameterError naming ``name`` if it cannot be of that type."""
    bad = _complaint(name, spec)
    if spec.kind is list:
        items = _as_list(value)
        if not items or (spec.length and len(items) != spec.length):
            raise bad(f"got {value!r}")
        try:
            return [typed_value(f"{name}[{i}]", v, _item_spec(spec)) for i, v in enumerate(items)]
        except ParameterError as err:
            raise bad(_why(err)) from None
    if spec.kind is float:
        number = as_float(value)
        if number is None:
            raise bad(f"expected a number, got {type(value).__name__} {value!r}")
        return number
    if spec.kind is bool:
        if not isinstance(value, bool):
            raise bad(f"expected true or false, got {value!r}")
        return value
    if spec.kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad(f"expected an integer, got {type(value).__name__} {value!r}")
        return value
    if not isinstance(value, str) or not value:
        raise bad(f"expected a non-empty string, got {value!r}")
    return value


def check_value(name: str, value: Any, spec: Spec) -> Any:
    """Return ``value`` in the spec's type (see :func:`typed_value`) if it is allowed, or
    raise ParameterError naming ``name``."""
    value = typed_value(name, value, spec)
    bad = _complaint(name, spec)
    if spec.kind is list:
        try:
            for i, v in enumerate(value):
                check_value(f"{name}[{i}]", v, _item_spec(spec))
        except ParameterError as err:
            raise bad(_why(err)) from None
        return value
    if spec.kind is bool:
        return value
    if spec.kind is str:
        if spec.choices and value not in spec.choices:
            raise bad(f"{value!r} is not a known value")
        return value
    if spec.kind is float and not math.isfinite(value):
        raise bad(f"{value} is not finite")
    if spec.low is not None and (value < spec.low or (spec.open_low and value == spec.low)):
        raise bad(f"{value:g} is out of range")
    if spec.high is not None and (value > spec.high or (spec.open_high and value == spec.high)):
        raise bad(f"{value:g} is out of range")
    return value


def _check_model(p: dict[str, Any]) -> None:
    if p["model.gravity_sign"] not in (-1.0, 1.0):
        raise ParameterError("parameter 'model.gravity_sign': must be -1 or +1")
    if p["model.pressure_high_mpa"] <= p["model.pressure_low_mpa"]:
        raise ParameterError("parameter 'model.pressure_high_mpa': must exceed "
                             "model.pressure_low_mpa (P_u > P_l)")
    if p["model.theta_upper"] <= p["model.theta_lower"]:
        raise ParameterError("parameter 'model.theta_upper': must exceed model.theta_lower")


def _check_planner(p: dict[str, Any], period: float) -> None:
    if p["solver.burst_max_duration"] < p["solver.burst_min_duration"]:
        raise ParameterError("parameter 'solver.burst_max_duration': must be at least "
                             "solver.burst_min_duration")
    if p["solver.burst_max_duration"] > p["task.horizon"]:
        raise ParameterError(f"parameter 'solver.burst_max_duration': "
                             f"{p['solver.burst_max_duration']:g} s is longer than the horizon "
                             f"(task.horizon = {p['task.horizon']:g} s)")
    horizon, via = p["task.horizon"], p["task.via_time"]
    if via >= horizon:
        raise ParameterError(f"parameter 'task.via_time': {via:g} s must lie inside the "
                             f"horizon (0, {horizon:g}) s of task.horizon")
    for name in ("task.horizon", "task.via_time"):
        steps = p[name] / period
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ParameterError(f"parameter '{name}': {p[name]:g} s is not a whole number "
                                 f"of control periods (model.control_period = {period:g} s)")
    if p["task.horizon"] / period > 100000:
        raise ParameterError("parameter 'task.horizon': more than 100000 control periods")


def validate_section(node_key: str, values: dict[str, Any],
                     model: dict[str, Any] | None = None) -> dict[str, Any]:
    """Check one node's section; returns the values coerced to their types.

    Raises ParameterError on an unknown or missing key, a wrong type, a
    non-finite or out-of-range value, or an inconsistent pair. ``model`` is the
    validated shared section, needed for cross-checks such as the horizon
    being a whole number of control periods.
    """
    schema = SCHEMA[node_key]
    unknown = sorted(set(values) - set(schema))
    if unknown:
        raise ParameterError(f"unknown parameter '{unknown[0]}' under '{node_key}'")
    missing = sorted(set(schema) - set(values))
    if missing:
        raise ParameterError(f"missing parameter '{missing[0]}' under '{node_key}'")
    checked = {name: check_value(name, values[name], schema[name]) for name in schema}
    if node_key == ALL_NODES:
        _check_model(checked)
    elif node_key == PLANNER_NODE:
        if model is None:
            raise TypeError("validate_section: the planner's section is checked against "
                            "the shared one; pass model=")
        _check_planner(checked, model["model.control_period"])
    return checked


@dataclass(frozen=True)
class Params:
    """A validated configuration: the shared model and each node's section,
    all as flat dotted-name dicts."""

    model: dict[str, Any]
    planner: dict[str, Any]
    plant: dict[str, Any]
    monitor: dict[str, Any]

    def model_dict(self) -> dict[str, Any]:
        """The ``model.*`` parameters without the prefix."""
        return {k.removeprefix("model."): v for k, v in self.model.items()
                if k.startswith("model.")}

    def section(self, node_key: str) -> dict[str, Any]:
        """The section of ``node_key`` (one of :data:`NODE_KEYS`; ``/**`` is ``model``)."""
        return getattr(self, _SECTION_FIELDS[node_key])

    def with_section(self, node_key: str, values: dict[str, Any]) -> Params:
        """A copy with the section of ``node_key`` replaced (not re-validated)."""
        return replace(self, **{_SECTION_FIELDS[node_key]: dict(values)})


# The field of :class:`Params` that holds each section.
_SECTION_FIELDS = {ALL_NODES: "model", PLANNER_NODE: "planner", PLANT_NODE: "plant",
                   MONITOR_NODE: "monitor"}


def _validate_all(sections: dict[str, dict[str, Any]]) -> Params:
    """Every node section validated, the shared one first (the others check against it)."""
    model = validate_section(ALL_NODES, sections[ALL_NODES])
    return Params(
        model=model,
        planner=validate_section(PLANNER_NODE, sections[PLANNER_NODE], model),
        plant=validate_section(PLANT_NODE, sections[PLANT_NODE], model),
        monitor=validate_section(MONITOR_NODE, sections[MONITOR_NODE], model),
    )


def parse_params(document: dict[str, Any]) -> Params:
    """Validate a parsed params-file mapping (see :func:`load_params`)."""
    if not isinstance(document, dict):
        raise ParameterError("the params file must be a mapping of node names")
    unknown = sorted(set(document) - set(NODE_KEYS), key=str)
    if unknown:
        raise ParameterError(f"unknown node key '{unknown[0]}'; expected "
                             + ", ".join(NODE_KEYS))
    sections = {}
    for key in NODE_KEYS:
        node = document.get(key)
        if not isinstance(node, dict) or not isinstance(node.get("ros__parameters"), dict):
            raise ParameterError(f"missing '{key}: {{ros__parameters: ...}}'")
        extra = sorted(set(node) - {"ros__parameters"})
        if extra:
            raise ParameterError(f"unknown key '{extra[0]}' under '{key}'")
        sections[key] = flatten(node["ros__parameters"])
    return _validate_all(sections)


def coerce_override(text: str) -> Any:
    """Parse the value of a ``--set key=value`` override as YAML (1.0, [1, 2], torque)."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ParameterError(f"cannot parse value {text!r}: {err}") from None


def apply_overrides(params: Params, overrides: dict[str, Any]) -> Params:
    """Return ``params`` with dotted-name overrides applied and re-validated.

    A name is looked up in the model section first, then the planner's, the
    plant's and the monitor's.
    """
    sections = {ALL_NODES: dict(params.model), PLANNER_NODE: dict(params.planner),
                PLANT_NODE: dict(params.plant), MONITOR_NODE: dict(params.monitor)}
    for name, value in overrides.items():
        for key in NODE_KEYS:
            if name in SCHEMA[key]:
                sections[key][name] = value
                break
        else:
            raise ParameterError(f"unknown parameter '{name}'")
    return _validate_all(sections)


def load_params(path: str | Path | None = None,
                overrides: dict[str, Any] | None = None) -> Params:
    """Load and validate a params file (default: the packaged one)."""
    path = Path(path) if path is not None else default_params_path()
    try:
        text = path.read_text()
    except OSError as err:
        raise ParameterError(f"cannot read params file {path}: {err.strerror}") from None
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ParameterError(f"{path} is not valid YAML: {err}") from None
    params = parse_params(document)
    return apply_overrides(params, overrides) if overrides else params
