"""``pam-hybrid``: plan throws offline, compare the cost modes, run the nodes.

    pam-hybrid plan --mode pressure [--params FILE] [--set key=value ...]
                    [--json] [--plot FILE.png] [--save FILE.npz|FILE.csv] [--quiet]
    pam-hybrid compare [--plot FILE.png] [--json] [--quiet]
    pam-hybrid throw [--mode MODE]       (needs the three nodes running)
    pam-hybrid demo                      (starts the nodes, throws in each mode)
    pam-hybrid experiment [--trials N] [--preset ...] [--mode ...] [--execution ...]
                          [--seed S] [--json] [--record-dir runs] [--planner-params FILE ...]
    pam-hybrid identify RECORD [RECORD ...] [--fit NAME ...] [--out FILE.yaml] [--json]
    pam-hybrid excite [--pulses N] [--torque-fraction F]   (needs the plant and monitor)

throw, demo, experiment and excite take ``--namespace NS`` and, last, ``--ros-args ...``
(remaps, ``-r __ns:=/NS``) as a node does: the client resolves every name in
them; demo and experiment start their nodes with the same arguments.

Bad input exits with status 2 and one line on stderr.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pam_hybrid_control.config.params import (
    COST_MODES,
    ParameterError,
    Params,
    coerce_override,
    load_params,
)
from pam_hybrid_control.recording.files import atomic_write_with
from pam_hybrid_control.tools.client import RosArgumentError, namespace_arguments
from pam_hybrid_msgs_py.wire import to_json

ROS_ARGS = "--ros-args"
ROS_COMMANDS = ("throw", "demo", "experiment", "excite")  # the commands that talk to nodes

# What the paper reports for its simulation (Fig. 4 and section V.A).
PAPER_FIGURES = {
    "pressure": {"sum_P_MPa": 25.15, "sum_abs_tau_m_Nm": 606.0,
                 "via_error": {"theta_dot": 0.0}, "final_error": {"theta_dot": 0.3}},
    "torque": {"sum_P_MPa": 53.57, "sum_abs_tau_m_Nm": 655.0,
               "via_error": {"theta_dot": 0.0}, "final_error": {"theta_dot": 0.0}},
}


class UsageError(Exception):
    """Bad command-line input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pam-hybrid", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--params", metavar="FILE", help="params file (default: the packaged "
                       "config/pam_hybrid.yaml)")
        p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                       help="override one parameter, e.g. --set model.tau_motor_max=10")
        p.add_argument("--json", action="store_true", help="print one JSON object, nothing else")
        p.add_argument("--plot", metavar="FILE.png", help="write a Fig. 4-like figure")
        p.add_argument("--quiet", action="store_true", help="no progress on stderr")

    plan = sub.add_parser("plan", help="plan one throw and print its summary")
    plan.add_argument("--mode", choices=COST_MODES, help="cost mode (default: task.mode)")
    common(plan)
    plan.add_argument("--save", metavar="FILE", help="save the plan as .npz or .csv")
    compare = sub.add_parser("compare", help="both modes side by side with the paper's figures")
    common(compare)
    throw = sub.add_parser("throw", help="request a throw from the running nodes")
    throw.add_argument("--mode", choices=COST_MODES, help="cost mode (default: the planner's)")
    throw.add_argument("--timeout", type=float, default=180.0, help="seconds to wait")
    demo = sub.add_parser("demo", help="start the nodes, throw in each mode, stop them")
    demo.add_argument("--record-dir", default="runs", help="where the records go")
    demo.add_argument("--params", metavar="FILE", help="params file for the nodes")
    experiment = sub.add_parser("experiment", help="the paper's hardware experiment in "
                                "simulation: execution modes x plant presets x cost modes")
    _experiment_arguments(experiment)
    identify = sub.add_parser("identify", help="fit the model to recorded throws and write a "
                              "planner params file")
    _identify_arguments(identify)
    excite = sub.add_parser("excite", help="stream a safe designed excitation to the plant, "
                            "recorded like a throw, for pam-hybrid identify")
    _excite_arguments(excite)
    for ros_command in (throw, demo, experiment, excite):
        ros_command.add_argument("--namespace", metavar="NS", help="the nodes' namespace, "
                                 "same as --ros-args -r __ns:=/NS (default: the root)")
    return parser


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(our arguments, the ROS arguments): each ``--ros-args`` block runs to a ``--`` or
    the end, as rcl reads it."""
    ours: list[str] = []
    ros: list[str] = []
    inside = False
    for arg in argv:
        if arg == ROS_ARGS:
            inside = True
        elif inside and arg == "--":
            inside = False
        else:
            (ros if inside else ours).append(arg)
    return ours, ros


def ros_arguments(args: argparse.Namespace) -> list[str]:
    """The ROS arguments of a node command: ``--namespace`` first, then ``--ros-args``."""
    return namespace_arguments(args.namespace) + args.ros_args


def _experiment_arguments(p: argparse.ArgumentParser) -> None:
    from pam_hybrid_control.tools.experiment import (
        DEFAULT_EXECUTIONS,
        DEFAULT_PRESETS,
        EXECUTIONS,
        PRESETS,
    )

    p.add_argument("--trials", type=int, default=1, help="throws per cell (default 1)")
    p.add_argument("--mode", nargs="+", choices=COST_MODES, default=list(COST_MODES),
                   help="cost modes (default: both)")
    p.add_argument("--preset", nargs="+", choices=PRESETS, default=list(DEFAULT_PRESETS),
                   help="plant mismatch presets (default: " + " ".join(DEFAULT_PRESETS) + ")")
    p.add_argument("--execution", nargs="+", choices=EXECUTIONS,
                   default=list(DEFAULT_EXECUTIONS),
                   help="execution modes (default: " + " ".join(DEFAULT_EXECUTIONS) + ")")
    p.add_argument("--seed", type=int, default=0, help="noise seed of trial 0; trial i uses "
                   "seed + i (default 0)")
    p.add_argument("--ff-gains", nargs="+", default=["paper"], metavar="GAIN",
                   help="gains of feedforward_scaled: 'paper' (K_p, K_m = 1.3, 1.4 in "
                   "pressure mode, 1.0, 1.0 in torque mode, as in the paper's Fig. 6; the "
                   "default), 'planner' (its execution.ff_gain_* parameters), or K_P K_M")
    p.add_argument("--extra-delay-ticks", type=int, metavar="N",
                   help="the plant's extra input delay in periods (default: its parameter)")
    p.add_argument("--json", action="store_true", help="print the table as a JSON list of "
                   "rows, nothing else")
    p.add_argument("--record-dir", default="runs", help="where the experiment folder goes")
    p.add_argument("--params", metavar="FILE", help="params file for the nodes")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per throw, "
                   "planning included (default 900)")
    p.add_argument("--retries", type=int, default=1, help="repeats of a throw that ends "
                   "incomplete, e.g. aborted when the plant stalls (default 1)")
    p.add_argument("--planner-params", nargs="+", default=[], metavar="FILE",
                   help="params files for the planner only, after --params (e.g. the model "
                   "pam-hybrid identify fitted); the plant keeps its own")
    p.add_argument("--no-oracle", action="store_true", help="skip the oracle plans (J*: the "
                   "planner with the plant's true parameters, offline, after the throws)")
    p.add_argument("--oracle-cache", metavar="DIR", help="where oracle plans are cached "
                   "(default: $XDG_CACHE_HOME/pam_hybrid/oracle)")


def _identify_arguments(p: argparse.ArgumentParser) -> None:
    from pam_hybrid_control.identification.parameters import DEFAULT_FIT, FITTABLE

    p.add_argument("records", nargs="+", metavar="RECORD", help="throw record folders, or "
                   "experiment folders (their throws' records)")
    p.add_argument("--fit", nargs="+", choices=list(FITTABLE), default=list(DEFAULT_FIT),
                   metavar="NAME", help="parameters to fit (default: " + " ".join(DEFAULT_FIT)
                   + "; also: coulomb_friction)")
    p.add_argument("--params", metavar="FILE", help="params file of the current model "
                   "(default: the packaged config/pam_hybrid.yaml)")
    p.add_argument("--planner-params", nargs="+", default=[], metavar="FILE",
                   help="planner params files on top of --params (the model the planner "
                   "plans with, e.g. an earlier fit)")
    p.add_argument("--preset", nargs="+", default=[], help="of an experiment folder: only "
                   "the throws on these plant presets")
    p.add_argument("--execution", nargs="+", default=[], help="of an experiment folder: only "
                   "the throws of these executions (e.g. feedforward)")
    p.add_argument("--mode", nargs="+", choices=COST_MODES, default=[], help="of an "
                   "experiment folder: only the throws of these cost modes")
    p.add_argument("--segment", type=float, default=0.5, metavar="S", help="length of the "
                   "multiple-shooting segments of the arm's fit [s] (default 0.5)")
    p.add_argument("--delay-ticks", type=int, default=0, metavar="N", help="the plant's "
                   "extra input delay the records were made with, in periods (default 0)")
    p.add_argument("--max-relative-ci", type=float, default=0.1, metavar="X",
                   help="a parameter whose 95 %% interval's relative half-width exceeds this "
                   "is not excited: kept, with a warning (default 0.1)")
    p.add_argument("--no-validation", action="store_true", help="skip the leave-one-out check")
    p.add_argument("--no-plots", action="store_true", help="no fit_<record>.png figures")
    p.add_argument("--out", metavar="FILE.yaml", help="also write the planner params file here")
    p.add_argument("--record-dir", default="runs", help="where the identify folder goes")
    p.add_argument("--json", action="store_true", help="print one JSON object, nothing else")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _excite_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pulses", type=int, default=2, help="muscle pulses (default 2)")
    p.add_argument("--torque-fraction", type=float, default=0.5, metavar="F",
                   help="motor amplitude as a fraction of its limit (default 0.5)")
    p.add_argument("--pulse-excess", type=float, default=0.02, metavar="MPA",
                   help="how far the pulses end above the muscle's threshold [MPa] "
                   "(default 0.02; shortened until safe)")
    p.add_argument("--seed", type=int, default=0, help="seed of the motor sequence")
    p.add_argument("--params", metavar="FILE", help="params file of the current model")
    p.add_argument("--planner-params", nargs="+", default=[], metavar="FILE",
                   help="planner params files on top (design for the fitted model)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the "
                   "nodes and for the record")
    p.add_argument("--retries", type=int, default=2, help="repeats of an excitation whose "
                   "record is incomplete or has degraded timing, e.g. late commands on a "
                   "loaded machine (default 2)")
    p.add_argument("--json", action="store_true", help="print the monitor's summary as JSON")


def main(argv: Sequence[str] | None = None) -> int:
    try:
        ours, ros_args = split_ros_args(sys.argv[1:] if argv is None else argv)
        args = build_parser().parse_args(ours)
        if ros_args and args.command not in ROS_COMMANDS:
            raise UsageError(f"{ROS_ARGS} is for {', '.join(ROS_COMMANDS)}, not {args.command}")
        args.ros_args = ros_args
        return _COMMANDS[args.command](args)
    except (UsageError, ParameterError, RosArgumentError) as err:
        print(f"pam-hybrid: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"pam-hybrid: error: {err.strerror or err}: {err.filename or ''}".rstrip(": "),
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def load_cli_params(args: argparse.Namespace) -> Params:
    """The params file plus ``--set`` overrides, validated."""
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set expects KEY=VALUE, got {item!r}")
        overrides[key.strip()] = coerce_override(value)
    return load_params(args.params, overrides)


class ProgressPrinter:
    """Iterations and cost on stderr, at most a few lines per second."""

    def __init__(self, label: str, interval: float = 0.5) -> None:
        self.label, self.interval, self.last = label, interval, 0.0

    def __call__(self, stage: str, iteration: int, cost: float) -> None:
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last = now
            print(f"[{self.label}] {stage}: iteration {iteration}, J = {cost:.4f}",
                  file=sys.stderr, flush=True)


def _plan(params: Params, mode: str, quiet: bool):
    from pam_hybrid_control.throw.stops import (  # the compiled kernels load here, not for --help
        plan_inside_stops,
        stops_message,
    )

    progress = None if quiet else ProgressPrinter(mode)
    plan, passed = plan_inside_stops(params, mode, progress)
    if passed is not None and not quiet:
        print(f"[{mode}] {stops_message(passed, plan)}", file=sys.stderr, flush=True)
    return plan


def cmd_plan(args: argparse.Namespace) -> int:
    params = load_cli_params(args)
    mode = args.mode or params.planner["task.mode"]
    _check_output(args.plot, (".png",))
    _check_output(args.save, (".npz", ".csv"))
    plan = _plan(params, mode, args.quiet or args.json)
    summary = plan.summary()
    if args.plot:
        from pam_hybrid_control.analysis.plotting import plot_plans
        plot_plans([plan], args.plot, f"Planned throw, {mode} mode")
    if args.save:
        save_plan(plan, Path(args.save))
    if args.json:
        print(to_json(summary))
    else:
        print(format_summary(summary))
    return 0 if plan.converged else 1


def cmd_compare(args: argparse.Namespace) -> int:
    params = load_cli_params(args)
    _check_output(args.plot, (".png",))
    plans = {mode: _plan(params, mode, args.quiet or args.json) for mode in COST_MODES}
    summaries = {mode: plan.summary() for mode, plan in plans.items()}
    if args.plot:
        from pam_hybrid_control.analysis.plotting import plot_plans
        plot_plans(list(plans.values()), args.plot, "Pressure cost (proposed) vs torque cost")
    if args.json:
        print(to_json({**summaries, "paper": PAPER_FIGURES}))
    else:
        print(format_comparison(summaries))
    return 0 if all(p.converged for p in plans.values()) else 1


def cmd_throw(args: argparse.Namespace) -> int:
    from pam_hybrid_control.tools.demo import request_throw
    return request_throw(args.mode, args.timeout, ros_arguments(args))


def cmd_demo(args: argparse.Namespace) -> int:
    from pam_hybrid_control.tools.demo import run_demo
    return run_demo(args.record_dir, args.params, ros_arguments(args))


def _ff_gains(values: list[str]) -> str | tuple[float, ...]:
    if len(values) == 1 and values[0] in ("paper", "planner"):
        return values[0]
    try:
        return tuple(float(v) for v in values)
    except ValueError:
        raise UsageError(f"--ff-gains: expected paper, planner or K_P K_M, got "
                         f"{' '.join(values)}") from None


def cmd_experiment(args: argparse.Namespace) -> int:
    from pam_hybrid_control.tools.experiment import (
        ExperimentConfig,
        planner_params_of,
        run_experiment,
    )

    config = ExperimentConfig(
        trials=args.trials, modes=tuple(args.mode), presets=tuple(args.preset),
        executions=tuple(args.execution), seed=args.seed, record_dir=args.record_dir,
        params_file=args.params, ff_gains=_ff_gains(args.ff_gains),
        extra_delay_ticks=args.extra_delay_ticks, timeout=args.timeout,
        retries=args.retries, ros_args=tuple(ros_arguments(args)),
        planner_params=tuple(args.planner_params), oracle=not args.no_oracle,
        oracle_cache=args.oracle_cache)
    try:
        config.validate()
    except ValueError as err:
        raise UsageError(str(err)) from None
    # A bad params file or overlay: one line, exit 2, before any node starts.
    planner_params_of(config)
    return run_experiment(config, as_json=args.json)


def cmd_identify(args: argparse.Namespace) -> int:
    from pam_hybrid_control.identification.fit import FitOptions
    from pam_hybrid_control.identification.records import RecordError
    from pam_hybrid_control.tools.identify import IdentifyConfig, run_identify

    if args.out:
        _check_output(args.out, (".yaml", ".yml"))
    config = IdentifyConfig(
        records=tuple(args.records), fit=tuple(args.fit), params_file=args.params,
        planner_params=tuple(args.planner_params), presets=tuple(args.preset),
        executions=tuple(args.execution), modes=tuple(args.mode),
        options=FitOptions(segment=args.segment, max_relative_ci=args.max_relative_ci,
                           delay_ticks=args.delay_ticks),
        validate=not args.no_validation, out=args.out, record_dir=args.record_dir,
        plots=not args.no_plots)
    try:
        config.options.validate()
        return run_identify(config, as_json=args.json, quiet=args.quiet or args.json)
    except (RecordError, ValueError) as err:
        if isinstance(err, ParameterError):
            raise
        raise UsageError(str(err)) from None


def cmd_excite(args: argparse.Namespace) -> int:
    from pam_hybrid_control.identification.excitation import ExcitationDesign
    from pam_hybrid_control.tools.excite import ExciteConfig, run_excite

    config = ExciteConfig(
        design=ExcitationDesign(pulses=args.pulses, torque_fraction=args.torque_fraction,
                                pulse_excess=args.pulse_excess, seed=args.seed),
        params_file=args.params, planner_params=tuple(args.planner_params),
        timeout=args.timeout, ros_args=tuple(ros_arguments(args)), retries=args.retries)
    try:
        if not 0 <= config.retries <= 10:
            raise ValueError(f"--retries must be in 0..10, got {config.retries}")
        config.design.validate()
        return run_excite(config, as_json=args.json)
    except ValueError as err:
        if isinstance(err, ParameterError):
            raise
        raise UsageError(str(err)) from None


_COMMANDS = {"plan": cmd_plan, "compare": cmd_compare, "throw": cmd_throw, "demo": cmd_demo,
             "experiment": cmd_experiment, "identify": cmd_identify, "excite": cmd_excite}


def _check_output(path: str | None, suffixes: tuple[str, ...]) -> None:
    if path is None:
        return
    target = Path(path)
    if target.suffix.lower() not in suffixes:
        raise UsageError(f"{path}: expected a file ending in {' or '.join(suffixes)}")
    if target.parent.exists() and not target.parent.is_dir():
        raise UsageError(f"{target.parent} is not a folder")


def save_plan(plan, path: Path) -> None:
    """The plan's trajectories as .npz (arrays + summary JSON) or .csv (one row per step)."""
    from pam_hybrid_control.model.arm import P_REF, PRESSURE, TAU_MOTOR, THETA, THETA_DOT

    t = np.arange(plan.horizon + 1) * plan.period
    u = np.vstack([plan.u, np.zeros((1, 2))])  # controls end at N-1; the row N holds zero
    if path.suffix.lower() == ".npz":
        atomic_write_with(path, lambda handle: np.savez(
            handle, t=t, x=plan.x, u=plan.u, gains=plan.gains, k_ff=plan.solution.k_ff,
            tau_p=plan.pam_torque(), summary=to_json(plan.summary())))
        return
    columns = np.column_stack([t, plan.x[:, THETA], plan.x[:, THETA_DOT], plan.x[:, PRESSURE],
                               u[:, P_REF], u[:, TAU_MOTOR], plan.pam_torque()])
    atomic_write_with(path, lambda handle: np.savetxt(
        handle, columns, delimiter=",", fmt="%.9g", comments="",
        header="t_s,theta_rad,theta_dot_rad_s,P_MPa,P_ref_MPa,tau_m_Nm,tau_p_Nm"))


def format_summary(s: dict[str, Any]) -> str:
    """A plan summary as readable lines."""
    terms = ", ".join(f"{k} {v:.4f}" for k, v in s["cost_terms"].items())
    via, fin = s["via_error"], s["final_error"]
    candidates = ", ".join(f"{c['name']} {c['cost']:.4f}" for c in s["strategy"]["candidates"])
    return "\n".join([
        f"mode            {s['mode']}",
        f"status          {s['status']} ({s['reason']})",
        f"iterations      {s['iterations']}",
        f"solve time      {s['solve_time_s']:.2f} s",
        f"cost J          {s['cost']:.4f}  ({terms})",
        f"sum P           {s['sum_P_MPa']:.2f} MPa   (sum P_ref {s['sum_P_ref_MPa']:.2f} MPa)",
        f"sum |tau_m|     {s['sum_abs_tau_m_Nm']:.1f} N m",
        f"max tau_p       {s['max_tau_p_Nm']:.2f} N m",
        f"via error       theta {via['theta']:+.5f} rad, theta_dot {via['theta_dot']:+.5f} rad/s",
        f"final error     theta {fin['theta']:+.5f} rad, theta_dot {fin['theta_dot']:+.5f} rad/s",
        f"strategy        chose {s['strategy']['chosen']} among: {candidates}",
    ])


def format_comparison(summaries: dict[str, dict[str, Any]]) -> str:
    """Both modes side by side with the paper's figures in a third column."""

    def cell(value: Any, fmt: str) -> str:
        return "-" if value is None else format(value, fmt)

    rows = [("status", "status", "s"), ("iterations", "iterations", "d"),
            ("solve time [s]", "solve_time_s", ".2f"), ("cost J", "cost", ".4f"),
            ("sum P [MPa]", "sum_P_MPa", ".2f"), ("sum P_ref [MPa]", "sum_P_ref_MPa", ".2f"),
            ("sum |tau_m| [N m]", "sum_abs_tau_m_Nm", ".1f"),
            ("max tau_p [N m]", "max_tau_p_Nm", ".2f")]
    header = f"{'':24}{'pressure':>14}{'torque':>14}{'paper (P / tau)':>20}"
    lines = [header, "-" * len(header)]
    for label, key, fmt in rows:
        paper = [PAPER_FIGURES[m].get(key) for m in COST_MODES]
        paper_text = " / ".join(cell(v, ".2f" if key != "sum_abs_tau_m_Nm" else ".0f")
                                for v in paper) if any(v is not None for v in paper) else ""
        lines.append(f"{label:24}" + "".join(f"{cell(summaries[m][key], fmt):>14}"
                                             for m in COST_MODES) + f"{paper_text:>20}")
    for when in ("via_error", "final_error"):
        for q, unit in (("theta", "rad"), ("theta_dot", "rad/s")):
            paper = [PAPER_FIGURES[m][when].get(q) for m in COST_MODES]
            paper_text = " / ".join(cell(v, ".1f") for v in paper) if paper[0] is not None else ""
            lines.append(f"{when.replace('_', ' ') + ' ' + q + ' [' + unit + ']':24}"
                         + "".join(f"{summaries[m][when][q]:>+14.5f}" for m in COST_MODES)
                         + f"{paper_text:>20}")
    ratio = summaries["pressure"]["sum_P_MPa"] / max(summaries["torque"]["sum_P_MPa"], 1e-12)
    lines.append(f"pressure mode uses {ratio:.2f} x the air of torque mode (paper: 0.47 x)")
    for m in COST_MODES:
        lines.append(f"{m} strategy: chose {summaries[m]['strategy']['chosen']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
