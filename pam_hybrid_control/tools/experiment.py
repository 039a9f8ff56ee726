"""``pam-hybrid experiment``: the paper's hardware experiment (its Fig. 6) replayed in simulation.

The paper executed its plans feed-forward on the real arm and saw 0.05 rad
(pressure mode) and 0.07 rad (torque mode) mean tracking error from model
mismatch. This runner starts the plant, planner and monitor as ``pam-hybrid
demo`` does and throws, through the real nodes and their parameter services,
every cell of the matrix

    execution {feedforward, feedforward_scaled, feedback, mpc} x plant preset
    {nominal, hardware_like} x cost mode {pressure, torque}

(``--preset`` also takes ``mild``), ``trials`` times each (trial ``i`` runs with
the plant's noise seed ``seed + i`` in every cell, so cells compare on the same
noise). The cost mode is the outer loop: the planner caches its plan, so each mode
is planned once and the other throws of that mode reuse it. ``feedback_plain`` (feedback without the
delay-aware prediction) can be added with ``--execution``; ``--planner-params FILE``
gives the planner (only) an overlay, e.g. the model ``pam-hybrid identify`` fitted.

Yardsticks: every throw's realized cost J_exec (the plan's cost on what the plant
did, :func:`~pam_hybrid_control.identification.yardsticks.realized_cost`) beside the
plan's J, and per cost mode and preset the oracle's J*: the planner run once,
offline, with the plant's true parameters (the model with the preset's mismatch),
after the nodes have stopped; cached on disk under a key of everything it depends on.

Everything goes into one record folder ``<record_dir>/<UTC>_experiment/``,
written as ``.<name>.tmp/`` and renamed at the end (it appears complete or not
at all):

    table.csv / table.md   one row per cell: means over the trials
    trials.csv             one row per throw
    experiment.json        the configuration, the rows, the trials and the oracle plans
    tracking.png           reference vs measured angle per execution, one panel per
                           cost mode x preset (Fig. 6-like), error underneath
    throws/                the monitor's record of every throw
    logs/                  the nodes' output

The pure parts (aggregation, formatting, files, figure) need no ROS and are
tested on their own; :func:`run_experiment` is the part that runs the nodes.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pam_hybrid_control.config.params import (
    COST_MODES,
    MISMATCH_PRESETS,
    Params,
    apply_overrides,
    load_params,
)
from pam_hybrid_control.recording.files import atomic_write, atomic_write_with, fsync_dir
from pam_hybrid_control.recording.record import record_name
from pam_hybrid_msgs_py.wire import PLANNER_NODE, PLANT_NODE, json_safe, to_json

EXECUTIONS = ("feedforward", "feedforward_scaled", "feedback", "feedback_plain", "mpc")
DEFAULT_EXECUTIONS = ("feedforward", "feedforward_scaled", "feedback")
PRESETS = MISMATCH_PRESETS
DEFAULT_PRESETS = ("nominal", "hardware_like")
# The paper's hardware result (Fig. 6): mean |e_theta| feed-forward, and the
# hand-tuned gains it used (K_p on the pressure, K_m on the motor torque).
PAPER_MEAN_ERROR_RAD = {"pressure": 0.05, "torque": 0.07}
PAPER_FF_GAINS = {"pressure": (1.3, 1.4), "torque": (1.0, 1.0)}
SEED_MAX = 2**31 - 1  # the plant's seed parameter range
# Below this feed-forward error (a plan followed to within the pipeline's jitter)
# a ratio to it says nothing: left empty.
RATIO_FLOOR_RAD = 1e-3
FOLDER_SUFFIX = ".tmp"  # not the monitor's ".partial": its salvage must not touch ours

# The planner's execution counters (``execution_stats`` of its finished event, which
# the monitor copies into the summary) under the names of the table.
_EXECUTION_STATS = {"feedback_saturations": "saturations",
                    "stale_fallbacks": "stale_measurements"}
# Per-throw numbers averaged over trials (nested: via/final errors).
_NUMERIC = ("mean_abs_error_theta_rad", "max_abs_error_theta_rad", "sum_P_MPa",
            "sum_abs_tau_m_Nm", "saturations", "feedback_saturations", "stale_fallbacks",
            "command_timeouts", "plan_cost", "realized_cost", "mpc_replans", "mpc_accepted",
            "mpc_solve_ms_median")
_ERRORS = (("via_error", "theta"), ("via_error", "theta_dot"), ("final_error", "theta"),
           ("final_error", "theta_dot"))


# ---------------------------------------------------------------------------- configuration

@dataclass
class ExperimentConfig:
    """What to run. ``ff_gains``: the gains (K_p, K_m) of ``feedforward_scaled``:
    ``"paper"`` the paper's per cost mode (:data:`PAPER_FF_GAINS`), ``"planner"``
    the planner's own ``execution.ff_gain_*``, or a pair for both modes."""

    trials: int = 1
    modes: tuple[str, ...] = COST_MODES
    presets: tuple[str, ...] = DEFAULT_PRESETS
    executions: tuple[str, ...] = DEFAULT_EXECUTIONS
    seed: int = 0
    record_dir: str = "runs"
    params_file: str | None = None
    ff_gains: str | tuple[float, float] = "paper"
    extra_delay_ticks: int | None = None
    timeout: float = 900.0  # s, per throw (planning included)
    retries: int = 1  # repeats of a throw that ends incomplete (e.g. aborted: plant stalled)
    ros_args: tuple[str, ...] = ()  # for the nodes and the client (a namespace, remaps)
    planner_params: tuple[str, ...] = ()  # overlay files for the planner only
    oracle: bool = True  # plan with the plant's true parameters for J*
    oracle_cache: str | None = None  # folder of the oracle plans (default: the user's cache)

    def validate(self) -> None:
        """Raise ValueError (one line) for a configuration that cannot run."""
        if self.trials < 1:
            raise ValueError(f"--trials must be at least 1, got {self.trials}")
        if not 0 <= self.seed or self.seed + self.trials - 1 > SEED_MAX:
            raise ValueError(f"--seed must be in 0..{SEED_MAX - self.trials + 1} for "
                             f"{self.trials} trial(s), got {self.seed}")
        for name, values, allowed in (("--mode", self.modes, COST_MODES),
                                      ("--preset", self.presets, PRESETS),
                                      ("--execution", self.executions, EXECUTIONS)):
            if not values:
                raise ValueError(f"{name} needs at least one value")
            bad = [v for v in values if v not in allowed]
            if bad:
                raise ValueError(f"{name}: unknown {bad[0]!r} (choose from "
                                 f"{', '.join(allowed)})")
        if isinstance(self.ff_gains, str):
            if self.ff_gains not in ("paper", "planner"):
                raise ValueError(f"--ff-gains: expected paper, planner or K_P K_M, got "
                                 f"{self.ff_gains!r}")
        elif len(self.ff_gains) != 2 or any(not math.isfinite(g) or g < 0.0
                                            for g in self.ff_gains):
            raise ValueError(f"--ff-gains must be two finite gains >= 0, got "
                             f"{' '.join(map(str, self.ff_gains))}")
        if self.extra_delay_ticks is not None and not 0 <= self.extra_delay_ticks <= 1000:
            raise ValueError(f"--extra-delay-ticks must be in 0..1000, got "
                             f"{self.extra_delay_ticks}")
        if not 0 <= self.retries <= 10:
            raise ValueError(f"--retries must be in 0..10, got {self.retries}")
        if not self.timeout > 0.0:
            raise ValueError(f"--timeout must be positive, got {self.timeout}")

    def cells(self) -> list[tuple[str, str, str]]:
        """(mode, preset, execution) in run order: the cost mode outermost, so that
        the planner's cached plan serves every throw of a mode."""
        return [(m, p, e) for m in _unique(self.modes) for p in _unique(self.presets)
                for e in _unique(self.executions)]


def _unique(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def planner_settings(execution: str) -> dict[str, Any]:
    """The planner parameters that select ``execution``."""
    if execution == "feedback":
        return {"execution.mode": "feedback", "execution.feedback_prediction": True}
    if execution == "feedback_plain":
        return {"execution.mode": "feedback", "execution.feedback_prediction": False}
    return {"execution.mode": execution}


def ff_gain_settings(ff_gains: str | tuple[float, float], mode: str) -> dict[str, float]:
    """The planner's ``execution.ff_gain_*`` for ``mode`` ({} = leave the planner's)."""
    if ff_gains == "planner":
        return {}
    kp, km = PAPER_FF_GAINS[mode] if ff_gains == "paper" else ff_gains
    return {"execution.ff_gain_pressure": float(kp), "execution.ff_gain_motor": float(km)}


# ------------------------------------------------------------------------ trials and rows

def trial_result(mode: str, preset: str, execution: str, trial: int, seed: int,
                 summary: dict[str, Any], answer: dict[str, Any] | None = None,
                 finished: dict[str, Any] | None = None,
                 record: str | None = None) -> dict[str, Any]:
    """One throw's numbers: the monitor's ``summary`` plus what only the planner
    knows (``answer`` of plan_throw, its ``finished`` event): JSON-safe."""
    answer, finished = answer or {}, finished or {}
    result: dict[str, Any] = {
        "mode": mode, "execution": execution, "preset": preset, "trial": trial, "seed": seed,
        "throw_id": summary.get("throw_id"),
        "execution_reported": summary.get("execution"),
        "cached_plan": answer.get("cached"),
        "complete": bool(summary.get("complete")),
        "incomplete_reason": summary.get("incomplete_reason"),
    }
    for key in ("mean_abs_error_theta_rad", "max_abs_error_theta_rad", "sum_P_MPa",
                "sum_abs_tau_m_Nm", "saturations", "command_timeouts"):
        result[key] = summary.get(key)
    for when in ("via_error", "final_error"):
        err = summary.get(when) or {}
        result[when] = {"theta": err.get("theta"), "theta_dot": err.get("theta_dot")}
    stats = summary.get("execution_stats") or finished.get("execution_stats") or {}
    for key, name in _EXECUTION_STATS.items():
        result[key] = stats.get(name)
    mpc = stats.get("mpc")
    if isinstance(mpc, dict):  # the re-plans: done, accepted, late, failed, rejected, times
        result["mpc"] = mpc
        result["mpc_replans"], result["mpc_accepted"] = mpc.get("replans"), mpc.get("accepted")
        result["mpc_solve_ms_median"] = _milliseconds((mpc.get("solve_time_s") or {})
                                                      .get("median"))
    result["record"] = record if record is not None else summary.get("record_path")
    result["targets"] = _targets(summary)
    result["plan_cost"] = answer.get("cost")
    return json_safe(result)


def _milliseconds(seconds: Any) -> float | None:
    return None if seconds is None else 1e3 * float(seconds)


def refused_result(mode: str, preset: str, execution: str, trial: int, seed: int,
                   answer: dict[str, Any]) -> dict[str, Any]:
    """A throw the planner refused (``answer``: its reply): incomplete, with the plan's
    own predicted target errors (the miss it refused for) and cost."""
    result = trial_result(mode, preset, execution, trial, seed,
                          {"complete": False, "incomplete_reason":
                           f"refused: {answer.get('error', 'no reason given')}"}, answer)
    result["refused"] = True
    for when in ("via_error", "final_error"):
        planned = answer.get(when) or {}
        result[f"planned_{when}"] = {"theta": planned.get("theta"),
                                     "theta_dot": planned.get("theta_dot")}
    return json_safe(result)


def realized_cost_of(record_path: str | None, spec: Any) -> dict[str, Any]:
    """``realized_cost`` (J_exec of the throw in ``record_path`` under the plan's cost,
    ``spec`` its ThrowSpec), its terms, or None and why."""
    from pam_hybrid_control.identification.records import RecordError, load_record
    from pam_hybrid_control.identification.yardsticks import realized_cost

    if not record_path:
        return {"realized_cost": None, "realized_cost_error": "no record"}
    try:
        realized = realized_cost(load_record(record_path), spec.data)
    except (RecordError, ValueError) as err:
        return {"realized_cost": None, "realized_cost_error": str(err)}
    return {"realized_cost": realized["cost"], "realized_cost_terms": realized["cost_terms"]}


def _targets(summary: dict[str, Any]) -> dict[str, list[float]] | None:
    """The task's via and final targets as {"via": [t_s, theta_rad], "final": [...]}."""
    try:
        period, targets = float(summary["period"]), summary["targets"]
        return {"via": [summary["via_index"] * period, float(targets["via"]["theta"])],
                "final": [summary["horizon"] * period, float(targets["final"]["theta"])]}
    except (KeyError, TypeError, ValueError):
        return None


def _mean(values: Iterable[Any]) -> float | None:
    present = [float(v) for v in values if v is not None]
    return sum(present) / len(present) if present else None


def _std(values: Iterable[Any]) -> float | None:
    present = [float(v) for v in values if v is not None]
    if len(present) < 2:
        return None
    m = sum(present) / len(present)
    return math.sqrt(sum((v - m) ** 2 for v in present) / (len(present) - 1))


def aggregate(trials: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (mode, execution, preset), in first-seen order: the means over
    its complete trials (None where no trial measured it), their count, the sample
    standard deviation of the mean error, and the mean error relative to the
    feed-forward row of the same mode and preset (if that one is at least
    :data:`RATIO_FLOOR_RAD`)."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for t in trials:
        groups.setdefault((t["mode"], t["execution"], t["preset"]), []).append(t)
    rows = []
    for (mode, execution, preset), everything in groups.items():
        # An incomplete throw's numbers cover part of it only: left out of the means
        # (and counted) unless no trial of the cell is complete.
        group = [t for t in everything if t.get("complete")] or everything
        row: dict[str, Any] = {"mode": mode, "execution": execution, "preset": preset,
                               "trials": len(group),
                               "incomplete_trials": sum(not t.get("complete")
                                                        for t in everything)}
        for key in _NUMERIC:
            row[key] = _mean(t.get(key) for t in group)
        row["mean_abs_error_theta_std_rad"] = _std(t.get("mean_abs_error_theta_rad")
                                                   for t in group)
        for when, q in _ERRORS:
            row.setdefault(when, {})[q] = _mean((t.get(when) or {}).get(q) for t in group)
        row["complete"] = all(t.get("complete") for t in everything)
        row["refused_trials"] = sum(bool(t.get("refused")) for t in everything)
        refused = [t for t in everything if t.get("refused")]
        if refused:
            row["planned_via_error"] = refused[0].get("planned_via_error")
            row["planned_final_error"] = refused[0].get("planned_final_error")
        row["ff_gains"] = group[0].get("ff_gains")
        row["seeds"] = [t.get("seed") for t in everything]
        row["records"] = [t.get("record") for t in everything]
        rows.append(row)
    feedforward = {(r["mode"], r["preset"]): r["mean_abs_error_theta_rad"]
                   for r in rows if r["execution"] == "feedforward"}
    for row in rows:
        base, value = feedforward.get((row["mode"], row["preset"])), \
            row["mean_abs_error_theta_rad"]
        row["error_ratio_to_feedforward"] = (
            value / base if base is not None and base >= RATIO_FLOOR_RAD and value is not None
            else None)
        row["paper_mean_abs_error_theta_rad"] = PAPER_MEAN_ERROR_RAD.get(row["mode"])
        row.setdefault("oracle_cost", None)
        row.setdefault("realized_to_oracle", None)
    return rows


def attach_oracles(rows: Sequence[dict[str, Any]],
                   oracles: Sequence[dict[str, Any]]) -> None:
    """Give each row its (mode, preset)'s oracle cost J* and the ratio J_exec / J*."""
    costs = {(o["mode"], o["preset"]): o.get("cost") for o in oracles}
    for row in rows:
        oracle = costs.get((row["mode"], row["preset"]))
        row["oracle_cost"] = oracle
        realized = row.get("realized_cost")
        row["realized_to_oracle"] = (realized / oracle if oracle and realized is not None
                                     else None)


# ---------------------------------------------------------------------------------- oracle

# What a plan depends on besides the parameters: the code of the model, cost and solver.
_PLANNING_CODE = ("model", "throw", "solver")


def _code_version() -> str:
    import hashlib

    import pam_hybrid_control

    root = Path(pam_hybrid_control.__file__).parent
    digest = hashlib.sha256()
    for package in _PLANNING_CODE:
        for path in sorted((root / package).glob("*.py")):
            digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:16]


def oracle_params(params: Params, preset: str) -> Params:
    """What the oracle plans with: ``params`` (the plant's model and the planner's task,
    cost and solver) with the model section set to the plant's truth under ``preset``."""
    from pam_hybrid_control.identification.yardsticks import true_params
    from pam_hybrid_sim.plant import plant_arm

    plant = dict(params.plant, **{"mismatch.preset": preset})
    return true_params(params, plant_arm(params.model, plant))


def oracle_cache_dir(configured: str | None) -> Path:
    """The oracle plans' cache: ``configured``, else $XDG_CACHE_HOME (~/.cache)/pam_hybrid."""
    if configured:
        return Path(configured)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pam_hybrid" / "oracle"


_ORACLE_FORMAT = 2  # of the cache entries (1: no in-stops re-plan)


def oracle_plan(params: Params, preset: str, mode: str, cache: Path | None,
                progress: Callable[[str], None] = lambda text: None) -> dict[str, Any]:
    """The oracle of ``mode`` on the plant ``preset``: the best throw that plant allows, its
    cost J* and target errors, planned offline (or read from ``cache``, keyed by the true
    model, the planner's task, cost and solver settings and the planning code).

    The planner plans with the true parameters; if that plan passes the plant's hard stops
    (which the model has not: it cannot be followed there), the yardstick is the best plan
    inside them (as the planner plans: :func:`~pam_hybrid_control.throw.stops.
    plan_inside_stops`), its J evaluated with the planner's own cost, as J_exec is; the
    first plan is kept as ``unconstrained``.
    """
    import hashlib

    from pam_hybrid_control.throw.stops import STOPS_RANGE_WEIGHTS, plan_inside_stops

    truth = oracle_params(params, preset)
    # How a plan is executed and when it is refused (the tolerances) do not change it.
    relevant = {k: v for k, v in truth.planner.items()
                if not k.startswith(("execution.", "task.tolerance_"))}
    key = hashlib.sha256(to_json([truth.model, relevant, mode, _code_version(),
                                  STOPS_RANGE_WEIGHTS], sort_keys=True).encode()).hexdigest()[:24]
    path = cache / f"{key}.json" if cache is not None else None
    if path is not None and path.is_file():
        try:
            cached = json.loads(path.read_text())
            if cached.get("format") == _ORACLE_FORMAT:  # else an older entry: plan again
                return {**cached, "preset": preset, "cached": True}
        except ValueError:
            pass  # a damaged entry is planned again
    progress(f"oracle: planning {mode} mode with the true parameters of {preset} ...")
    judge = _OracleJudge.of(truth, mode)
    plan, passed = plan_inside_stops(truth, mode)
    result = {"format": _ORACLE_FORMAT, "mode": mode, "preset": preset, "key": key,
              "model": {k: v for k, v in truth.model.items() if k.startswith("model.")},
              **_oracle_candidate(plan, judge), "range_weight": plan.range_weight}
    if passed is not None:
        unconstrained = _oracle_candidate(passed, judge)
        progress(f"oracle: {mode} mode on {preset}: J = {unconstrained['cost']:.4f}, but the "
                 f"plan reaches {unconstrained['theta_range'][0]:+.3f} .. "
                 f"{unconstrained['theta_range'][1]:+.3f} rad, past the plant's hard stops "
                 f"at {result['stops'][0]:+.3f} / {result['stops'][1]:+.3f} rad")
        result["unconstrained"] = {k: unconstrained[k] for k in (
            "cost", "via_error", "final_error", "theta_range", "solve_time_s")}
    progress(f"oracle: {mode} mode on {preset}: J* = {result['cost']:.4f}, final e_theta "
             f"{result['final_error']['theta'] * 1e3:+.1f} mrad ({result['solve_time_s']:.0f} s)"
             + ("" if result["range_weight"] is None else
                f", inside the stops with cost.w_range {result['range_weight']:g}")
             + ("" if result["inside_stops"] else
                "; WARNING: no plan found inside the plant's hard stops: this J* is not "
                "achievable on the plant"))
    if path is not None:
        atomic_write(path, to_json(result, indent=1) + "\n")
    return {**result, "cached": False}


@dataclass(frozen=True)
class _OracleJudge:
    """What an oracle candidate is judged by: the planner's own cost with the true model
    (the throw data of :func:`~pam_hybrid_control.throw.problem.throw_spec`) and the
    plant's hard stops [rad] (:class:`~pam_hybrid_sim.plant.PlantConfig`'s)."""

    data: Any
    stops: tuple[float, float]

    @classmethod
    def of(cls, truth: Params, mode: str) -> _OracleJudge:
        from pam_hybrid_control.throw.problem import throw_spec
        from pam_hybrid_sim.plant import PlantConfig

        config = PlantConfig.from_sections(truth.model, truth.plant)
        return cls(throw_spec(truth, mode).data, (config.theta_lower, config.theta_upper))


def _oracle_candidate(plan: Any, judge: _OracleJudge) -> dict[str, Any]:
    """An oracle ``plan`` (a :class:`~pam_hybrid_control.throw.cold_start.Plan`) judged
    by ``judge`` (the true model's cost and the plant's stops)."""
    from pam_hybrid_control.throw.cost import COST_TERM_NAMES, cost_terms

    summary = plan.summary()
    terms = cost_terms(plan.x, plan.u, judge.data)
    theta = plan.x[:, 0]
    low, high = judge.stops
    return {"cost": float(sum(terms)),
            "cost_terms": {name: float(v) for name, v in zip(COST_TERM_NAMES, terms,
                                                             strict=True)},
            **{k: summary[k] for k in ("via_error", "final_error", "converged", "status",
                                       "solve_time_s", "sum_P_MPa", "sum_abs_tau_m_Nm")},
            "strategy": summary["strategy"]["chosen"],
            "theta_range": [float(theta.min()), float(theta.max())],
            "stops": [low, high],
            "inside_stops": bool(low <= theta.min() and theta.max() <= high)}


# ----------------------------------------------------------------------------- formatting

@dataclass(frozen=True)
class Column:
    """A table column: CSV name, Markdown header, how to read and show it, and a
    short two-line header for the terminal."""

    csv: str
    header: str
    get: Callable[[dict[str, Any]], Any]
    show: Callable[[Any], str]
    short: str = ""


def _num(fmt: str, scale: float = 1.0) -> Callable[[Any], str]:
    return lambda v: "" if v is None else format(v * scale, fmt)


def _counter(v: Any) -> str:
    if v is None:
        return ""
    return str(int(v)) if float(v).is_integer() else f"{v:.1f}"


def _gains(gains: Sequence[float] | None) -> str:
    return "" if not gains else f"{gains[0]:g} / {gains[1]:g}"


def _mean_with_std(row: dict[str, Any]) -> str:
    mean, std = row.get("mean_abs_error_theta_rad"), row.get("mean_abs_error_theta_std_rad")
    if mean is None:
        return ""
    return f"{mean * 1e3:.2f}" + (f" ± {std * 1e3:.2f}" if std is not None else "")


TABLE_COLUMNS = (
    Column("mode", "mode", lambda r: r["mode"], str),
    Column("execution", "execution", lambda r: r["execution"], str),
    Column("preset", "preset", lambda r: r["preset"], str),
    Column("ff_gains", "K_p / K_m", lambda r: _gains(r.get("ff_gains")), str,
           short="K_p/K_m"),
    Column("trials", "trials", lambda r: r["trials"], str),
    Column("incomplete_trials", "incomplete", lambda r: r.get("incomplete_trials"), _counter),
    Column("mean_abs_error_theta_rad", "mean abs e_theta [mrad]",
           lambda r: r["mean_abs_error_theta_rad"], _num(".2f", 1e3),
           short="mean |e|\n[mrad]"),
    Column("mean_abs_error_theta_std_rad", "std [mrad]",
           lambda r: r.get("mean_abs_error_theta_std_rad"), _num(".1f", 1e3)),
    Column("error_ratio_to_feedforward", "/ feedforward",
           lambda r: r.get("error_ratio_to_feedforward"), _num(".2f"),
           short="vs\nff"),
    Column("max_abs_error_theta_rad", "max abs e_theta [mrad]",
           lambda r: r["max_abs_error_theta_rad"], _num(".1f", 1e3),
           short="max |e|\n[mrad]"),
    Column("via_error_theta_rad", "via e_theta [mrad]",
           lambda r: r["via_error"]["theta"], _num("+.1f", 1e3),
           short="via e\n[mrad]"),
    Column("via_error_theta_dot_rad_s", "via e_theta_dot [rad/s]",
           lambda r: r["via_error"]["theta_dot"], _num("+.3f"),
           short="via de\n[rad/s]"),
    Column("final_error_theta_rad", "final e_theta [mrad]",
           lambda r: r["final_error"]["theta"], _num("+.1f", 1e3),
           short="final e\n[mrad]"),
    Column("final_error_theta_dot_rad_s", "final e_theta_dot [rad/s]",
           lambda r: r["final_error"]["theta_dot"], _num("+.3f"),
           short="final de\n[rad/s]"),
    Column("sum_P_MPa", "sum P [MPa]", lambda r: r["sum_P_MPa"], _num(".2f"),
           short="sum P\n[MPa]"),
    Column("sum_abs_tau_m_Nm", "sum abs tau_m [N m]", lambda r: r["sum_abs_tau_m_Nm"],
           _num(".1f"),
           short="sum|tau_m|\n[N m]"),
    Column("plan_cost", "J plan", lambda r: r.get("plan_cost"), _num(".2f"),
           short="J\nplan"),
    Column("realized_cost", "J_exec", lambda r: r.get("realized_cost"), _num(".2f"),
           short="J_exec"),
    Column("oracle_cost", "J*", lambda r: r.get("oracle_cost"), _num(".2f"), short="J*"),
    Column("realized_to_oracle", "J_exec / J*", lambda r: r.get("realized_to_oracle"),
           _num(".3f"), short="J_exec\n/ J*"),
    Column("saturations", "plant saturations", lambda r: r["saturations"], _counter,
           short="plant\nsat."),
    Column("feedback_saturations", "command saturations",
           lambda r: r.get("feedback_saturations"), _counter,
           short="cmd\nsat."),
    Column("stale_fallbacks", "stale fallbacks", lambda r: r.get("stale_fallbacks"),
           _counter,
           short="stale\nticks"),
    Column("command_timeouts", "command timeouts", lambda r: r.get("command_timeouts"),
           _counter),
    Column("mpc_accepted", "re-plans accepted", lambda r: r.get("mpc_accepted"), _counter,
           short="re-plans\naccepted"),
    Column("mpc_replans", "re-plans", lambda r: r.get("mpc_replans"), _counter,
           short="re-plans"),
    Column("mpc_solve_ms_median", "re-plan median [ms]", lambda r: r.get("mpc_solve_ms_median"),
           _num(".1f"), short="re-plan\n[ms]"),
    Column("refused_trials", "refused", lambda r: r.get("refused_trials"), _counter),
    Column("complete", "complete", lambda r: r["complete"], lambda v: "yes" if v else "NO",
           short="done"),
)


def refusal_notes(rows: Sequence[dict[str, Any]]) -> list[str]:
    """One line per refused cell: the miss the planner predicted for its best plan."""
    notes = []
    for row in rows:
        if not row.get("refused_trials"):
            continue
        via, final = row.get("planned_via_error") or {}, row.get("planned_final_error") or {}

        def miss(err: dict[str, Any]) -> str:
            if err.get("theta") is None or err.get("theta_dot") is None:
                return "n/a"
            return f"{err['theta'] * 1e3:+.1f} mrad, {err['theta_dot']:+.3f} rad/s"

        notes.append(f"{row['mode']} / {row['preset']}: refused, the plan (J = "
                     + ("n/a" if row.get("plan_cost") is None else f"{row['plan_cost']:.2f}")
                     + f") misses the via target by {miss(via)} and the final one by "
                     + f"{miss(final)}")
    return notes

TRIAL_COLUMNS = (
    Column("mode", "", lambda t: t["mode"], str),
    Column("execution", "", lambda t: t["execution"], str),
    Column("preset", "", lambda t: t["preset"], str),
    Column("trial", "", lambda t: t["trial"], str),
    Column("seed", "", lambda t: t["seed"], str),
    Column("throw_id", "", lambda t: t.get("throw_id"), str),
    Column("cached_plan", "", lambda t: t.get("cached_plan"), str),
    *(c for c in TABLE_COLUMNS if c.csv not in ("mode", "execution", "preset", "trials",
                                               "ff_gains",
                                               "incomplete_trials",
                                               "mean_abs_error_theta_std_rad",
                                               "error_ratio_to_feedforward", "complete",
                                               "oracle_cost", "realized_to_oracle",
                                               "refused_trials")),
    Column("complete", "", lambda t: t["complete"], str),
    Column("attempts", "", lambda t: t.get("attempts"), str),
    Column("record", "", lambda t: t.get("record"), str),
)


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # full precision, round-trips
    return value


def table_csv(rows: Sequence[dict[str, Any]], columns: Sequence[Column] = TABLE_COLUMNS) -> str:
    """The rows as CSV (SI units, full precision; empty cell = not measured)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([c.csv for c in columns])
    for row in rows:
        writer.writerow([_csv_value(c.get(row)) for c in columns])
    return out.getvalue()


def table_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a GitHub Markdown table (mrad for angles), with the paper's
    feed-forward hardware errors underneath."""
    columns = [c for c in TABLE_COLUMNS
               if c.csv not in ("mean_abs_error_theta_std_rad", "incomplete_trials")]
    lines = ["| " + " | ".join(c.header.replace("abs e_theta", "\\|e_θ\\|")
                               .replace("e_theta_dot", "e_θ̇").replace("e_theta", "e_θ")
                               .replace("abs tau_m", "\\|τ_m\\|") for c in columns) + " |",
             "|" + "|".join("---" if c.show is str else "---:" for c in columns) + "|"]
    for row in rows:
        cells = [_mean_with_std(row) if c.csv == "mean_abs_error_theta_rad" else c.show(c.get(row))
                 for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    paper = ", ".join(f"{mode} mode {PAPER_MEAN_ERROR_RAD[mode] * 1e3:.0f} mrad "
                      f"(K_p = {PAPER_FF_GAINS[mode][0]}, K_m = {PAPER_FF_GAINS[mode][1]})"
                      for mode in COST_MODES)
    lines.append("")
    lines += [f"{note}." for note in refusal_notes(rows)]
    lines.append(f"Paper (hardware, feed-forward, Fig. 6): mean |e_θ| {paper}.")
    return "\n".join(lines) + "\n"


def oracle_markdown(oracles: Sequence[dict[str, Any]]) -> str:
    """The oracle plans (the planner with the plant's true parameters) as a Markdown
    table: J*, its target errors (angles in mrad), its angle range and whether that
    stays inside the plant's hard stops (else J* is not achievable; with the range weight
    it took and the first plan's J when that passed them), convergence."""
    lines = ["| mode | preset | J* | via e_θ [mrad] | via e_θ̇ [rad/s] | final e_θ [mrad] | "
             "final e_θ̇ [rad/s] | θ range [rad] | inside the stops | converged |",
             "|---|---|---:|---:|---:|---:|---:|---|---|---|"]
    for o in oracles:
        via, final = o["via_error"], o["final_error"]
        low, high = o.get("theta_range") or (math.nan, math.nan)
        lines.append(f"| {o['mode']} | {o['preset']} | {o['cost']:.2f} | "
                     f"{via['theta'] * 1e3:+.1f} | {via['theta_dot']:+.3f} | "
                     f"{final['theta'] * 1e3:+.1f} | {final['theta_dot']:+.3f} | "
                     f"{low:+.3f} .. {high:+.3f} | {_inside_text(o)} | "
                     f"{'yes' if o.get('converged') else 'no'} |")
    return "\n".join(lines) + "\n"


def _inside_text(oracle: dict[str, Any]) -> str:
    if not oracle.get("inside_stops"):
        return "NO"
    free = oracle.get("unconstrained")
    if free is None:
        return "yes"
    low, high = free["theta_range"]
    return (f"yes, with `cost.w_range` {oracle['range_weight']:g} (without: J {free['cost']:.2f}, "
            f"θ {low:+.3f} .. {high:+.3f} rad)")


def table_text(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as an aligned plain-text table for the terminal."""
    columns = [c for c in TABLE_COLUMNS if c.csv not in (
        "mean_abs_error_theta_std_rad", "incomplete_trials", "command_timeouts")]
    headers = [c.short or c.header for c in columns]
    cells = [[(_mean_with_std(r) if c.csv == "mean_abs_error_theta_rad" else c.show(c.get(r)))
              or "-" for c in columns] for r in rows]
    split = [h.split("\n") for h in headers]
    depth = max(len(s) for s in split)
    widths = [max([len(x) for x in s] + [len(row[i]) for row in cells])
              for i, s in enumerate(split)]
    lines = []
    for level in range(depth):
        parts = []
        for i, s in enumerate(split):
            text = s[level] if level < len(s) else ""
            parts.append(text.ljust(widths[i]) if columns[i].show is str
                         else text.rjust(widths[i]))
        lines.append("  ".join(parts).rstrip())
    lines.append("  ".join("-" * w for w in widths))
    for row in cells:
        lines.append("  ".join(v.ljust(widths[i]) if columns[i].show is str
                               else v.rjust(widths[i]) for i, v in enumerate(row)).rstrip())
    lines += refusal_notes(rows)
    lines.append("paper (hardware, feed-forward): mean |e_theta| "
                 + ", ".join(f"{m} {PAPER_MEAN_ERROR_RAD[m]:.2f} rad" for m in COST_MODES))
    return "\n".join(lines)


def json_rows(rows: Sequence[dict[str, Any]]) -> str:
    """``--json``: the rows as one strict JSON list."""
    return to_json(list(rows))


# --------------------------------------------------------------------------------- figure

EXECUTION_STYLES = {"feedforward": ("tab:blue", "-"), "feedforward_scaled": ("tab:green", "--"),
                    "feedback": ("tab:purple", "-"), "feedback_plain": ("tab:orange", ":"),
                    "mpc": ("tab:brown", "-")}  # red is the reference's, as in the paper


def read_tracking_csv(path: str | os.PathLike[str]) -> dict[str, list[float]]:
    """The columns of a monitor's tracking.csv as float lists (empty cell = NaN)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns: dict[str, list[float]] = {name: [] for name in reader.fieldnames or ()}
        for row in reader:
            for name, value in row.items():
                if name in columns:
                    columns[name].append(float(value) if value not in ("", None) else math.nan)
    for needed in ("t_s", "theta_planned_rad", "theta_measured_rad"):
        if needed not in columns:
            raise ValueError(f"{path}: no column {needed!r}")
    return columns


def plot_experiment(series: dict[tuple[str, str], dict[str, dict[str, list[float]]]],
                    path: str | os.PathLike[str], title: str = "",
                    targets: dict[str, dict[str, list[float]]] | None = None) -> Path:
    """The Fig. 6-like figure: for every (cost mode, preset) a panel of the
    reference angle (red, as in the paper) and the measured angle of each
    execution, with the tracking error e_theta [mrad] in a strip underneath.
    ``series[(mode, preset)][execution]`` holds tracking.csv columns
    (:func:`read_tracking_csv`); ``targets[mode]`` the task's via and final
    targets ({"via": [t_s, theta_rad], "final": [...]}), drawn as triangles.
    Writes a PNG at ``path`` and returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    modes = _unique(m for m, _ in series)
    presets = _unique(p for _, p in series)
    if not modes:
        raise ValueError("nothing to plot")
    fig = plt.figure(figsize=(6.0 * len(presets), 4.6 * len(modes)), layout="constrained")
    grid = fig.add_gridspec(2 * len(modes), len(presets),
                            height_ratios=[3, 1.3] * len(modes))
    for i, mode in enumerate(modes):
        for j, preset in enumerate(presets):
            ax = fig.add_subplot(grid[2 * i, j])
            err_ax = fig.add_subplot(grid[2 * i + 1, j], sharex=ax)
            runs = series.get((mode, preset), {})
            reference_drawn = False
            for execution, columns in runs.items():
                t = np.asarray(columns["t_s"])
                ref = np.asarray(columns["theta_planned_rad"])
                measured = np.asarray(columns["theta_measured_rad"])
                if not reference_drawn:
                    ax.plot(t, ref, color="tab:red", lw=2.2, label="reference (plan)")
                    reference_drawn = True
                color, style = EXECUTION_STYLES.get(execution, (None, "-"))
                error = measured - ref
                seen = np.isfinite(error)
                mean = "n/a"
                if seen.any():
                    value = float(np.mean(np.abs(error[seen]))) * 1e3
                    mean = f"{value:.1f} mrad" if value >= 10.0 else f"{value:.2f} mrad"
                gaps = "" if seen.all() else f", {np.count_nonzero(~seen)} samples missing"
                ax.plot(t, measured, color=color, ls=style, lw=1.2,
                        label=f"{execution} (mean |e| {mean}{gaps})")
                err_ax.plot(t, error * 1e3, color=color, ls=style, lw=1.0)
            task = (targets or {}).get(mode) or {}
            for name, marker in (("via", "k^"), ("final", "kv")):
                if task.get(name):
                    ax.plot([task[name][0]], [task[name][1]], marker, ms=7,
                            label=f"{name} target")
            ax.set_title(f"{mode} mode, {preset} plant")
            ax.set_ylabel("angle θ [rad]")
            ax.grid(alpha=0.3)
            ax.tick_params(labelbottom=False)
            if runs:
                ax.legend(fontsize=7.5, loc="upper left", framealpha=0.85)
            else:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
            err_ax.axhline(0.0, color="k", lw=0.6)
            err_ax.set_ylabel("e_θ [mrad]")
            err_ax.grid(alpha=0.3)
            if i == len(modes) - 1:
                err_ax.set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    try:
        return atomic_write_with(path, lambda handle: fig.savefig(handle, dpi=110, format="png"))
    finally:
        plt.close(fig)


def figure_series(trials: Sequence[dict[str, Any]], folder: Path
                  ) -> dict[tuple[str, str], dict[str, dict[str, list[float]]]]:
    """The first complete trial of every cell (its tracking.csv under ``folder``) as
    :func:`plot_experiment` input; cells without a readable record are left out."""
    series: dict[tuple[str, str], dict[str, dict[str, list[float]]]] = {}
    chosen: dict[tuple[str, str, str], dict[str, Any]] = {}
    for t in trials:
        key = (t["mode"], t["preset"], t["execution"])
        if t.get("record") and (key not in chosen or (t["complete"]
                                                      and not chosen[key]["complete"])):
            chosen[key] = t
    for (mode, preset, execution), t in chosen.items():
        try:
            columns = read_tracking_csv(folder / t["record"] / "tracking.csv")
        except (OSError, ValueError):
            continue
        series.setdefault((mode, preset), {})[execution] = columns
    return series


# ------------------------------------------------------------------------- record folder

class ExperimentFolder:
    """``<record_dir>/<UTC>_experiment/``, built as ``.<name>.tmp/`` and renamed
    when :meth:`finalise` is called."""

    def __init__(self, record_dir: str | os.PathLike[str], name: str | None = None) -> None:
        self.root = Path(record_dir)
        self.name = name or record_name("experiment")
        self.final = self.root / self.name
        self.path = self.root / f".{self.name}{FOLDER_SUFFIX}"
        if self.final.exists() or self.path.exists():
            raise FileExistsError(f"{self.final} exists already")
        self.path.mkdir(parents=True)

    def write(self, name: str, data: str | bytes) -> Path:
        """Write one file into the folder (atomically, fsynced)."""
        return atomic_write(self.path / name, data)

    def relative(self, path: str | os.PathLike[str] | None) -> str | None:
        """``path`` relative to the folder (a record the monitor wrote inside it)."""
        if path is None:
            return None
        try:
            return str(Path(path).resolve().relative_to(self.path.resolve()))
        except ValueError:
            return str(path)

    def finalise(self) -> Path:
        """Rename the folder to its final name (one atomic rename) and return it."""
        self.path.rename(self.final)
        fsync_dir(self.root)
        return self.final

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def write_results(folder: ExperimentFolder, config: ExperimentConfig,
                  trials: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any]],
                  error: str | None = None, wall_time_s: float | None = None,
                  oracles: Sequence[dict[str, Any]] = ()) -> None:
    """table.csv, table.md, trials.csv, experiment.json and tracking.png (if any
    record can be read) into ``folder``; ``wall_time_s``: how long the run took."""
    folder.write("table.csv", table_csv(rows))
    md = table_markdown(rows)
    if error:
        md = f"**Incomplete: {error}**\n\n" + md
    if oracles:
        md += ("\nOracle (planned offline with the plant's true parameters):\n\n"
               + oracle_markdown(oracles))
    folder.write("table.md", md)
    folder.write("trials.csv", table_csv(trials, TRIAL_COLUMNS))
    folder.write("experiment.json", to_json({
        "config": asdict(config), "error": error, "wall_time_s": wall_time_s,
        "rows": list(rows), "trials": list(trials), "oracles": list(oracles),
        "paper_mean_abs_error_theta_rad": PAPER_MEAN_ERROR_RAD,
        "paper_ff_gains": PAPER_FF_GAINS}, indent=1) + "\n")
    series = figure_series(trials, folder.path)
    if series:
        targets = {t["mode"]: t["targets"] for t in trials if t.get("targets")}
        plot_experiment(series, folder.path / "tracking.png",
                        "Reference vs measured angle per execution mode (cf. the paper's Fig. 6)",
                        targets)


# ------------------------------------------------------------------------- the live runner

def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class _Runner:
    """The matrix through the live nodes (a :class:`~.client.ThrowClient`).
    ``specs[mode]``: the throw the planner plans (its cost is J_exec's)."""

    def __init__(self, client: Any, config: ExperimentConfig, folder: ExperimentFolder,
                 specs: dict[str, Any]) -> None:
        self.client, self.config, self.folder, self.specs = client, config, folder, specs
        self.trials: list[dict[str, Any]] = []
        # The planner's refusal per cost mode: its plan does not depend on the preset or
        # the execution (it keeps no refused plan, so asking again would plan again).
        self.refusals: dict[str, dict[str, Any]] = {}

    def run(self) -> None:
        config, client = self.config, self.client
        cells = config.cells()
        total = len(cells) * config.trials
        if config.extra_delay_ticks is not None:
            client.set_parameters(PLANT_NODE, {"extra_delay_ticks": config.extra_delay_ticks})
        current: dict[str, Any] = {}
        done = 0
        for mode, preset, execution in cells:
            planner = {"task.mode": mode, **planner_settings(execution),
                       **ff_gain_settings(config.ff_gains, mode)}
            changed = {k: v for k, v in planner.items() if current.get(k) != v}
            if changed:  # only what changes: a set task.mode must not cost a re-plan
                client.set_parameters(PLANNER_NODE, changed)
                current.update(changed)
            if current.get("mismatch.preset") != preset:
                client.set_parameters(PLANT_NODE, {"mismatch.preset": preset})
                current["mismatch.preset"] = preset
            for trial in range(config.trials):
                seed = config.seed + trial
                done += 1
                label = (f"[{done}/{total}] {mode} mode, {preset}, {execution}, trial "
                         f"{trial + 1}/{config.trials} (seed {seed})")
                _progress(f"{label} ...")
                if mode in self.refusals:
                    self.trials.append(refused_result(mode, preset, execution, trial, seed,
                                                      self.refusals[mode]))
                    _progress(f"  refused (as the {mode}-mode plan before): "
                              f"{self.refusals[mode].get('error')}")
                    continue
                client.set_parameters(PLANT_NODE, {"seed": seed})
                self.trials.append(self._trial(mode, preset, execution, trial, seed,
                                               planner["execution.mode"]))

    def _trial(self, mode: str, preset: str, execution: str, trial: int, seed: int,
               execution_mode: str) -> dict[str, Any]:
        from pam_hybrid_control.tools.client import ThrowRefused

        config, client = self.config, self.client
        for attempt in range(1, config.retries + 2):
            started = time.monotonic()
            try:
                # The arm's reset inside re-seeds the plant's noise.
                thrown = client.throw(None, config.timeout)
            except ThrowRefused as refusal:
                self.refusals[mode] = refusal.answer
                _progress(f"  refused: {refusal.answer.get('error')}")
                return refused_result(mode, preset, execution, trial, seed, refusal.answer)
            answer = thrown.plan
            result = trial_result(mode, preset, execution, trial, seed, thrown.summary,
                                  answer, thrown.finished,
                                  self.folder.relative(thrown.summary.get("record_path")))
            if result["complete"]:  # a throw cut short did not run the plan: no J_exec
                result.update(json_safe(realized_cost_of(thrown.summary.get("record_path"),
                                                         self.specs[mode])))
            result["attempts"] = attempt
            gains = ff_gain_settings(config.ff_gains, mode)
            if execution == "feedforward_scaled" and gains:
                result["ff_gains"] = [gains["execution.ff_gain_pressure"],
                                      gains["execution.ff_gain_motor"]]
            if result["complete"] or attempt > config.retries:
                break
            # An incomplete throw says nothing about the execution mode (on a loaded
            # machine the plant can stall and the planner aborts): again, with the
            # same seed; the trials table keeps the attempt count.
            _progress(f"  incomplete ({result['incomplete_reason']}); again")
        if result["execution_reported"] not in (None, execution_mode):
            _progress(f"  warning: the monitor reports execution "
                      f"{result['execution_reported']!r}")
        mean, realized = result["mean_abs_error_theta_rad"], result.get("realized_cost")
        _progress(f"  {'cached plan' if answer.get('cached') else 'planned'}, "
                  f"{time.monotonic() - started:.1f} s: mean |e_theta| = "
                  + ("n/a" if mean is None else f"{mean * 1e3:.1f} mrad")
                  + ("" if realized is None else
                     f", J_exec = {realized:.2f} (plan J = {answer.get('cost', math.nan):.2f})")
                  + ("" if result["complete"] else
                     f" INCOMPLETE ({result['incomplete_reason']})"))
        return result


def planner_params_of(config: ExperimentConfig) -> Params:
    """What the planner runs with: the params file plus the planner overlays."""
    from pam_hybrid_control.identification.planner_file import with_planner_overlays

    return with_planner_overlays(load_params(config.params_file), config.planner_params)


def oracle_base(config: ExperimentConfig) -> Params:
    """The oracle's parameters before the truth goes in: the plant's model (the params
    file's) with the planner's task, cost and solver (the overlays' non-model keys)."""
    from pam_hybrid_control.identification.planner_file import read_planner_overlay

    params = load_params(config.params_file)
    for path in config.planner_params:
        planner_only = {k: v for k, v in read_planner_overlay(path).items()
                        if not k.startswith(("model.", "start."))}
        params = apply_overrides(params, planner_only)
    return params


def run_oracles(config: ExperimentConfig) -> list[dict[str, Any]]:
    """The oracle of every (cost mode, preset) of ``config`` (planned or cached)."""
    base = oracle_base(config)
    cache = oracle_cache_dir(config.oracle_cache)
    return [oracle_plan(base, preset, mode, cache, _progress)
            for mode in _unique(config.modes) for preset in _unique(config.presets)]


class _Terminated(Exception):
    """SIGTERM received."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated("SIGTERM")


def run_experiment(config: ExperimentConfig, as_json: bool = False) -> int:
    """``pam-hybrid experiment``: run the matrix, write the folder, print the table
    (or, with ``as_json``, only the JSON rows) on stdout. 0 if every throw was
    complete, 1 otherwise or on an error (what was measured is still written).
    Raises RosArgumentError (nothing started) for ROS arguments rcl cannot parse."""
    from pam_hybrid_control.tools.client import ThrowClient, init_ros
    from pam_hybrid_control.tools.demo import (
        check_alive,
        share_ros_environment,
        start_nodes,
        stop_nodes,
    )

    config.validate()
    started = time.monotonic()
    planner_params = planner_params_of(config)  # a bad overlay fails before anything starts
    from pam_hybrid_control.throw.problem import throw_spec

    specs = {mode: throw_spec(planner_params, mode) for mode in _unique(config.modes)}
    env = share_ros_environment()
    # Our own SIGTERM handling (not rclpy's, which would only invalidate the context
    # under a waiting call): the nodes are stopped and the folder written either way.
    init_ros(config.ros_args, signal_handlers=False)
    folder = ExperimentFolder(config.record_dir)
    _progress(f"experiment: {len(config.cells())} cells x {config.trials} trial(s); starting "
              f"plant, planner and monitor (ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, logs in "
              f"{folder.final / 'logs'}/)")
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    processes = start_nodes(str(folder.path / "throws"), config.params_file, env,
                            folder.path / "logs", config.ros_args,
                            {"planner": config.planner_params})
    client = runner = None
    error = None
    try:
        client = ThrowClient(alive=lambda: check_alive(processes))
        client.wait_for_nodes(180.0)
        runner = _Runner(client, config, folder, specs)
        runner.run()
    except (TimeoutError, RuntimeError) as err:
        error = str(err)
    except (KeyboardInterrupt, _Terminated) as err:
        error = f"stopped ({type(err).__name__ if isinstance(err, KeyboardInterrupt) else err})"
    finally:
        try:
            if client is not None:
                client.close()
        finally:
            stop_nodes(processes)
    trials = runner.trials if runner is not None else []
    rows = aggregate(trials)
    wall_time_s = time.monotonic() - started  # nodes' start and stop included
    oracles: list[dict[str, Any]] = []
    try:
        if config.oracle and trials and not error:
            # With the nodes stopped: the oracle plans take the machine for a while.
            oracles = run_oracles(config)
            attach_oracles(rows, oracles)
    except (KeyboardInterrupt, _Terminated) as err:
        error = f"stopped while planning the oracles ({type(err).__name__})"
    finally:
        signal.signal(signal.SIGTERM, previous)
    write_results(folder, config, trials, rows, error, wall_time_s=wall_time_s,
                  oracles=oracles)
    final = folder.finalise()
    if error:
        print(f"pam-hybrid experiment: error: {error} (what was measured is in {final})",
              file=sys.stderr)
    ending = f"experiment record: {final}\nexperiment wall time: {wall_time_s:.1f} s"
    if as_json:
        print(json_rows(rows))
        _progress(ending)
    else:
        if rows:
            print(table_text(rows))
        print(f"\n{ending}")
    if error:
        return 1
    incomplete = [t for t in trials if not t["complete"]]
    if incomplete:
        print(f"pam-hybrid experiment: {len(incomplete)} throw(s) incomplete, e.g. "
              f"{incomplete[0]['mode']}/{incomplete[0]['preset']}/"
              f"{incomplete[0]['execution']}: {incomplete[0]['incomplete_reason']}",
              file=sys.stderr)
        return 1
    return 0
