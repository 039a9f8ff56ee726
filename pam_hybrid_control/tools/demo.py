"""``pam-hybrid throw`` and ``pam-hybrid demo``: clients of the running nodes.

``throw`` asks the planner for a throw (resetting the simulated arm first) and
prints the monitor's summary of it. ``demo`` starts the plant, planner and
monitor as separate processes, waits until their services are discovered,
throws once in each cost mode, prints a table and where the records are, and
stops the nodes with SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from pam_hybrid_control.config.dds import DDS_VARIABLES, local_dds_environment
from pam_hybrid_control.tools.client import (
    DeferredInterrupt,
    ThrowClient,
    ThrowResult,
    init_ros,
)

PROCESS_MODULES = {"plant": "pam_hybrid_sim.plant_node",
                   "planner": "pam_hybrid_control.ros.planner_node",
                   "monitor": "pam_hybrid_control.ros.monitor_node"}


def ros_environment(domain: int | None = None) -> dict[str, str]:
    """This process's environment with DDS kept on the machine and off shared memory
    (:func:`~pam_hybrid_control.config.dds.local_dds_environment`), and a domain id."""
    env = dict(os.environ)
    env.update(local_dds_environment(env))
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    return env


EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a command stopped by Ctrl-C


def request_throw(mode: str | None, timeout: float, ros_args: Sequence[str] = ()) -> int:
    """``pam-hybrid throw``: one throw through the running nodes; prints the summary.
    ``ros_args`` (after ``--ros-args``) say where the nodes are (``-r __ns:=/arm1``)."""
    # Ctrl-C is ours (a KeyboardInterrupt at one of the client's steps), not rclpy's: its
    # handler would shut the context down before the planner could be told to cancel.
    init_ros(ros_args, signal_handlers=False)
    with DeferredInterrupt() as interrupt:
        client = ThrowClient(alive=interrupt.check)
        try:
            return run_throw(client, mode, timeout)
        finally:
            client.close()


def run_throw(client: Any, mode: str | None, timeout: float, progress: TextIO | None = None
              ) -> int:
    """One throw through ``client`` (a :class:`ThrowClient`): the planner's progress on
    ``progress`` (default stderr), the summary on stdout; 0, 1 on an error, or
    :data:`EXIT_INTERRUPTED` after Ctrl-C, having asked the planner to cancel."""
    line = ProgressLine(sys.stderr if progress is None else progress)
    client.on_progress = line.show
    try:
        client.wait_for_nodes(30.0)
        result = client.throw(mode, timeout)
    except (TimeoutError, RuntimeError) as err:
        line.end()
        print(f"pam-hybrid: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        line.end()
        print(f"pam-hybrid: interrupted; {cancel_outcome(client)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    line.end()
    print(format_throw(result))
    return 0


def cancel_outcome(client: Any) -> str:
    """Ask the planner to cancel; what came of it, as the end of one line."""
    name = client.service_name(client.cancel)
    try:
        answer = client.cancel_throw()
    except (TimeoutError, RuntimeError) as err:
        return f"the planner could not be told to cancel ({err})"
    if answer is None:
        return f"the planner could not be told to cancel (no service {name})"
    ok, message = answer
    if ok:
        return f"the planner cancelled the throw ({message or name})"
    return f"the planner did not cancel: {message or 'refused'}"


def _field(value: Any, fmt: str) -> str | None:
    """``value`` formatted, or None if it is missing or not a number (``fmt`` numeric)."""
    if value is None or value == "" or isinstance(value, bool):
        return None
    if fmt and not isinstance(value, int | float):
        return None
    try:
        return format(value, fmt)
    except ValueError:  # e.g. an iteration count sent as 12.0
        return None


def format_progress(event: dict[str, Any]) -> str:
    """A planner progress event as one line: ``planning: stage S, start F, iteration I,
    J = 8.2300, 3.4 s``, leaving out what the event does not carry."""
    parts = [(label + " " if label else "") + text + unit for label, key, fmt, unit in (
        ("stage", "stage", "", ""), ("start", "start", "", ""),
        ("iteration", "iteration", "d", ""), ("J =", "cost", ".4f", ""),
        ("", "elapsed_s", ".1f", " s"))
        if (text := _field(event.get(key), fmt)) is not None]
    return "planning: " + (", ".join(parts) or "...")


class ProgressLine:
    """Progress on one line of ``stream``: rewritten in place on a terminal, one line
    per update elsewhere (a log file keeps every update)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream, self.terminal, self.open = stream, stream.isatty(), False

    def show(self, event: dict[str, Any]) -> None:
        text = format_progress(event)
        if self.terminal:
            self.stream.write("\r" + text + "\x1b[K")  # back to the start, clear the rest
            self.open = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """Close the line, so that what follows starts on a line of its own."""
        if self.open:
            self.stream.write("\n")
            self.stream.flush()
            self.open = False


def _num(value: Any, fmt: str, scale: float = 1.0) -> str:
    """``value * scale`` formatted, or n/a for a figure the throw did not measure."""
    if value is None:
        return "n/a"
    return format(value if scale == 1.0 else value * scale, fmt)


def timing_text(summary: dict[str, Any]) -> str:
    """``timing ok`` | ``timing unknown`` | ``timing degraded (late_commands 3, ...)``:
    whether the throw ran on time, with the counts that say why not."""
    issues = summary.get("timing_issues") or {}
    counts = ", ".join(f"{name} {count}" for name, count in issues.items())
    return f"timing {summary.get('timing') or 'unknown'}" + (f" ({counts})" if counts else "")


def format_throw(result: ThrowResult) -> str:
    """A throw's plan and tracking as readable lines (n/a for what was not measured,
    e.g. every figure of a throw that ended before its first sample). The first line
    says whether the throw is complete and ran on time."""
    plan, s = result.plan, result.summary
    via, fin = s.get("via_error") or {}, s.get("final_error") or {}
    record = s.get("record_path") or f"not written ({s.get('record_error') or 'no record'})"
    return "\n".join([
        f"throw {s.get('throw_id')}: {s.get('mode')} mode, {s.get('execution')}, "
        f"{'complete' if s.get('complete') else 'INCOMPLETE'}, {timing_text(s)}",
        f"  plan: J = {_num(plan.get('cost'), '.4f')} ({plan.get('strategy')}), solved in "
        f"{_num(plan.get('solve_time_s'), '.1f')} s",
        f"  tracking: mean |e_theta| = {_num(s.get('mean_abs_error_theta_rad'), '.3f', 1e3)} "
        f"mrad, max {_num(s.get('max_abs_error_theta_rad'), '.3f', 1e3)} mrad over "
        f"{s.get('samples', 0)} samples",
        f"  via error (measured - target): theta {_num(via.get('theta'), '+.4f')} rad, "
        f"theta_dot {_num(via.get('theta_dot'), '+.4f')} rad/s",
        f"  final error: theta {_num(fin.get('theta'), '+.4f')} rad, "
        f"theta_dot {_num(fin.get('theta_dot'), '+.4f')} rad/s",
        f"  applied: sum P = {_num(s.get('sum_P_MPa'), '.2f')} MPa, sum |tau_m| = "
        f"{_num(s.get('sum_abs_tau_m_Nm'), '.1f')} N m, saturations "
        f"{_num(s.get('saturations'), 'd')}, command timeouts "
        f"{_num(s.get('command_timeouts'), 'd')}",
        f"  record: {record}",
    ])


def start_nodes(record_dir: str, params_file: str | None, env: dict[str, str],
                log_dir: Path, ros_args: Sequence[str] = (),
                node_params: dict[str, Sequence[str]] | None = None
                ) -> dict[str, subprocess.Popen]:
    """The three nodes as separate processes, output in ``log_dir``; ``ros_args`` go to
    each of them (a namespace, remaps) after their params files. ``node_params``:
    further params files for one node only ({"planner": [overlay, ...]}), after the
    shared one (a planner overlay must not reach the plant). Planner and monitor run
    on sim time when the params file's plant is a lockstep one (it publishes /clock)."""
    from pam_hybrid_control.config.params import load_params
    from pam_hybrid_msgs_py import MONITOR_NODE, PLANNER_NODE

    log_dir.mkdir(parents=True, exist_ok=True)
    sim_time = json.dumps(load_params(params_file).plant["clock.mode"] == "lockstep")
    # A node's own section in a params file beats `-p` (which ROS applies to all
    # nodes as /**), so the record folder and use_sim_time go in a second, later params
    # file; its keys match the nodes in any namespace.
    overlay = log_dir / "nodes_overlay.yaml"
    overlay.write_text(f"/**/{MONITOR_NODE}:\n  ros__parameters:\n"
                       f"    record_dir: {json.dumps(str(Path(record_dir).resolve()))}\n"
                       f"    use_sim_time: {sim_time}\n"
                       f"/**/{PLANNER_NODE}:\n  ros__parameters:\n"
                       f"    use_sim_time: {sim_time}\n")
    processes = {}
    for name, module in PROCESS_MODULES.items():
        args = [sys.executable, "-m", module, "--ros-args"]
        if params_file:
            args += ["--params-file", params_file]
        if name != "plant":
            args += ["--params-file", str(overlay)]
        for extra in (node_params or {}).get(name, ()):
            args += ["--params-file", str(Path(extra).resolve())]
        args += list(ros_args)
        log = open(log_dir / f"{name}.log", "w")
        processes[name] = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL)
        log.close()
    return processes


def check_alive(processes: dict[str, subprocess.Popen]) -> None:
    """Raise RuntimeError if one of the nodes started by :func:`start_nodes` has exited."""
    for name, process in processes.items():
        code = process.poll()
        if code is not None:
            raise RuntimeError(f"the {name} node exited (status {code}); see "
                               f"logs/{name}.log")


def stop_nodes(processes: dict[str, subprocess.Popen], timeout: float = 20.0) -> None:
    """SIGTERM, then wait; SIGKILL only what does not stop in time."""
    for process in processes.values():
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
    for process in processes.values():
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def share_ros_environment() -> dict[str, str]:
    """:func:`ros_environment` for the node processes, also in force for this process's
    client; call before :func:`~pam_hybrid_control.tools.client.init_ros`."""
    env = ros_environment()
    os.environ.update({k: env[k] for k in (*DDS_VARIABLES, "ROS_DOMAIN_ID")})
    return env


def run_demo(record_dir: str, params_file: str | None, ros_args: Sequence[str] = ()) -> int:
    """``pam-hybrid demo``: see the module doc. ``ros_args`` go to the nodes and to the
    client (e.g. ``-r __ns:=/arm1`` runs the whole demo in that namespace)."""
    from pam_hybrid_control.config.params import COST_MODES

    env = share_ros_environment()
    init_ros(ros_args)  # malformed ROS arguments end here, before any node starts
    log_dir = Path(record_dir) / "logs"
    print(f"starting plant, planner and monitor (ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, "
          f"logs in {log_dir}/)", flush=True)
    processes = start_nodes(record_dir, params_file, env, log_dir, ros_args)
    client = None
    results = {}
    try:
        client = ThrowClient(alive=lambda: check_alive(processes))
        client.wait_for_nodes(180.0)
        for mode in COST_MODES:
            print(f"throwing in {mode} mode (planning from a cold start) ...", flush=True)
            results[mode] = client.throw(mode, 600.0)
            print(format_throw(results[mode]), flush=True)
    except (TimeoutError, RuntimeError) as err:
        print(f"pam-hybrid demo: error: {err}", file=sys.stderr)
        return 1
    finally:
        if client is not None:
            client.close()
        stop_nodes(processes)
    print()
    print(format_demo_table(results))
    print(f"\nrecords: {', '.join(str(r.summary.get('record_path')) for r in results.values())}")
    return 0


def format_demo_table(results: dict[str, ThrowResult]) -> str:
    """The throws of each mode side by side (n/a for what was not measured)."""
    def plan(key: str, fmt: str) -> Callable[[ThrowResult], str]:
        return lambda r: _num(r.plan.get(key), fmt)

    def applied(key: str, fmt: str, scale: float = 1.0) -> Callable[[ThrowResult], str]:
        return lambda r: _num(r.summary.get(key), fmt, scale)

    def error(when: str, q: str) -> Callable[[ThrowResult], str]:
        return lambda r: _num((r.summary.get(when) or {}).get(q), "+.4f")

    rows = [
        ("plan cost J", plan("cost", ".4f")),
        ("planning time [s]", plan("solve_time_s", ".1f")),
        ("planned sum P [MPa]", plan("sum_P_MPa", ".2f")),
        ("applied sum P [MPa]", applied("sum_P_MPa", ".2f")),
        ("applied sum |tau_m| [N m]", applied("sum_abs_tau_m_Nm", ".1f")),
        ("mean |e_theta| [mrad]", applied("mean_abs_error_theta_rad", ".3f", 1e3)),
        ("max |e_theta| [mrad]", applied("max_abs_error_theta_rad", ".3f", 1e3)),
        ("via error theta [rad]", error("via_error", "theta")),
        ("via error theta_dot [rad/s]", error("via_error", "theta_dot")),
        ("final error theta [rad]", error("final_error", "theta")),
        ("final error theta_dot [rad/s]", error("final_error", "theta_dot")),
        ("complete", lambda r: str(r.summary.get("complete"))),
        ("timing", lambda r: str(r.summary.get("timing") or "unknown")),
    ]
    modes = list(results)
    lines = [f"{'':32}" + "".join(f"{m:>14}" for m in modes)]
    lines += [f"{label:32}" + "".join(f"{get(results[m]):>14}" for m in modes)
              for label, get in rows]
    # The counts do not fit a column: one line per throw that did not run on time.
    lines += [f"{mode}: {timing_text(r.summary)}" for mode, r in results.items()
              if r.summary.get("timing_issues")]
    return "\n".join(lines)
