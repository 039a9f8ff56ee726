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
import time
from pathlib import Path
from typing import Any

PROCESS_MODULES = {"plant": "pam_hybrid_sim.plant_node",
                   "planner": "pam_hybrid_control.ros.planner_node",
                   "monitor": "pam_hybrid_control.ros.monitor_node"}


def ros_environment(domain: int | None = None) -> dict[str, str]:
    """This process's environment with DDS kept on the machine, and a domain id."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    return env


class ThrowClient:
    """An rclpy node that talks to the planner, plant and monitor services."""

    def __init__(self) -> None:
        import rclpy
        from rcl_interfaces.srv import SetParameters

        from pam_hybrid_msgs_py import LAST_SUMMARY, PLAN_THROW, RESET

        if not rclpy.ok():
            rclpy.init()
        self._rclpy = rclpy
        self.node = rclpy.create_node("pam_hybrid_client")
        self.plan_throw = self.node.create_client(PLAN_THROW.type, PLAN_THROW.full_name)
        self.reset = self.node.create_client(RESET.type, RESET.full_name)
        self.last_summary = self.node.create_client(LAST_SUMMARY.type, LAST_SUMMARY.full_name)
        self.set_planner_params = self.node.create_client(
            SetParameters, f"/{PLAN_THROW.node}/set_parameters")
        self._param_clients: dict[str, Any] = {PLAN_THROW.node: self.set_planner_params}

    def wait_for_nodes(self, timeout: float) -> None:
        """Block until every service is discovered (raises TimeoutError)."""
        deadline = time.monotonic() + timeout
        for client in (self.plan_throw, self.reset, self.last_summary, self.set_planner_params):
            while not client.wait_for_service(timeout_sec=0.5):
                if time.monotonic() > deadline:
                    raise TimeoutError(f"service {client.srv_name} not found within {timeout:g} s;"
                                       " are the nodes running on this ROS_DOMAIN_ID?")

    def call(self, client: Any, request: Any, timeout: float) -> Any:
        future = client.call_async(request)
        self._rclpy.spin_until_future_complete(self.node, future, timeout_sec=timeout)
        if not future.done():
            raise TimeoutError(f"no answer from {client.srv_name} within {timeout:g} s")
        return future.result()

    def trigger(self, client: Any, timeout: float) -> tuple[bool, str]:
        response = self.call(client, client.srv_type.Request(), timeout)
        return response.success, response.message

    def set_mode(self, mode: str, timeout: float = 10.0) -> None:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=mode)
        request = SetParameters.Request(parameters=[Parameter(name="task.mode", value=value)])
        result = self.call(self.set_planner_params, request, timeout).results[0]
        if not result.successful:
            raise RuntimeError(f"the planner refused task.mode={mode}: {result.reason}")

    def set_parameters(self, node_name: str, values: dict[str, Any],
                       timeout: float = 10.0) -> None:
        """Set ``values`` ({name: bool/int/float/str/list}) on ``node_name`` through its
        ``set_parameters`` service, all in one request (raises RuntimeError naming the
        parameters the node refused, TimeoutError if it does not answer)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self._param_clients.get(node_name)
        if client is None:
            client = self.node.create_client(SetParameters, f"/{node_name}/set_parameters")
            self._param_clients[node_name] = client
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {client.srv_name} not found within {timeout:g} s")
        request = SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()
                        for name, value in values.items()])
        results = self.call(client, request, timeout).results
        refused = [f"{name}={value!r} ({result.reason or 'refused'})"
                   for (name, value), result in zip(values.items(), results, strict=True)
                   if not result.successful]
        if refused:
            raise RuntimeError(f"{node_name} refused " + "; ".join(refused))

    def throw(self, mode: str | None, timeout: float) -> dict[str, Any]:
        """Reset the arm, request a throw, wait for the monitor's record of it."""
        if mode:
            self.set_mode(mode)
        ok, message = self.trigger(self.reset, 10.0)
        if not ok:
            raise RuntimeError(f"reset refused: {message}")
        ok, message = self.trigger(self.plan_throw, timeout)
        if not ok:
            raise RuntimeError(f"throw refused: {message}")
        plan = json.loads(message)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ok, text = self.trigger(self.last_summary, 10.0)
            if ok:
                summary = json.loads(text)
                if summary.get("throw_id") == plan["throw_id"] and summary.get("record_path"):
                    return {"plan": plan, "summary": summary}
            self._rclpy.spin_once(self.node, timeout_sec=0.2)  # let the throw run
        raise TimeoutError(f"the monitor did not report throw {plan['throw_id']} in time")

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.try_shutdown()


def request_throw(mode: str | None, timeout: float) -> int:
    """``pam-hybrid throw``: one throw through the running nodes; prints the summary."""
    client = ThrowClient()
    try:
        client.wait_for_nodes(30.0)
        result = client.throw(mode, timeout)
    except (TimeoutError, RuntimeError) as err:
        print(f"pam-hybrid: error: {err}", file=sys.stderr)
        return 1
    finally:
        client.close()
    print(format_throw(result))
    return 0


def format_throw(result: dict[str, Any]) -> str:
    plan, s = result["plan"], result["summary"]
    via, fin = s["via_error"], s["final_error"]

    def num(value: Any, fmt: str) -> str:
        return "n/a" if value is None else format(value, fmt)

    return "\n".join([
        f"throw {s['throw_id']}: {s['mode']} mode, {s['execution']}, "
        f"{'complete' if s['complete'] else 'INCOMPLETE'}",
        f"  plan: J = {plan['cost']:.4f} ({plan['strategy']}), solved in "
        f"{plan['solve_time_s']:.1f} s",
        f"  tracking: mean |e_theta| = {s['mean_abs_error_theta_rad'] * 1e3:.3f} mrad, "
        f"max {s['max_abs_error_theta_rad'] * 1e3:.3f} mrad over {s['samples']} samples",
        f"  via error (measured - target): theta {num(via['theta'], '+.4f')} rad, "
        f"theta_dot {num(via['theta_dot'], '+.4f')} rad/s",
        f"  final error: theta {num(fin['theta'], '+.4f')} rad, "
        f"theta_dot {num(fin['theta_dot'], '+.4f')} rad/s",
        f"  applied: sum P = {s['sum_P_MPa']:.2f} MPa, sum |tau_m| = "
        f"{s['sum_abs_tau_m_Nm']:.1f} N m, saturations {s['saturations']}, "
        f"command timeouts {s['command_timeouts']}",
        f"  record: {s['record_path']}",
    ])


def start_nodes(record_dir: str, params_file: str | None, env: dict[str, str],
                log_dir: Path) -> dict[str, subprocess.Popen]:
    """The three nodes as separate processes, output in ``log_dir``."""
    from pam_hybrid_msgs_py import MONITOR_NODE

    log_dir.mkdir(parents=True, exist_ok=True)
    # A node's own section in a params file beats `-p` (which ROS applies to all
    # nodes as /**), so the record folder goes in a second, later params file.
    overlay = log_dir / "monitor_overlay.yaml"
    overlay.write_text(f"{MONITOR_NODE}:\n  ros__parameters:\n"
                       f"    record_dir: {json.dumps(str(Path(record_dir).resolve()))}\n")
    processes = {}
    for name, module in PROCESS_MODULES.items():
        args = [sys.executable, "-m", module, "--ros-args"]
        if params_file:
            args += ["--params-file", params_file]
        if name == "monitor":
            args += ["--params-file", str(overlay)]
        log = open(log_dir / f"{name}.log", "w")
        processes[name] = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL)
        log.close()
    return processes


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


def run_demo(record_dir: str, params_file: str | None) -> int:
    """``pam-hybrid demo``: see the module doc."""
    from pam_hybrid_control.config.params import COST_MODES

    env = ros_environment()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    log_dir = Path(record_dir) / "logs"
    print(f"starting plant, planner and monitor (ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, "
          f"logs in {log_dir}/)", flush=True)
    processes = start_nodes(record_dir, params_file, env, log_dir)
    client = None
    results = {}
    try:
        client = ThrowClient()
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
    print(f"\nrecords: {', '.join(r['summary']['record_path'] for r in results.values())}")
    return 0


def format_demo_table(results: dict[str, dict[str, Any]]) -> str:
    rows = [
        ("plan cost J", lambda r: f"{r['plan']['cost']:.4f}"),
        ("planning time [s]", lambda r: f"{r['plan']['solve_time_s']:.1f}"),
        ("planned sum P [MPa]", lambda r: f"{r['plan']['sum_P_MPa']:.2f}"),
        ("applied sum P [MPa]", lambda r: f"{r['summary']['sum_P_MPa']:.2f}"),
        ("applied sum |tau_m| [N m]", lambda r: f"{r['summary']['sum_abs_tau_m_Nm']:.1f}"),
        ("mean |e_theta| [mrad]",
         lambda r: f"{r['summary']['mean_abs_error_theta_rad'] * 1e3:.3f}"),
        ("max |e_theta| [mrad]", lambda r: f"{r['summary']['max_abs_error_theta_rad'] * 1e3:.3f}"),
        ("via error theta [rad]", lambda r: _fmt(r["summary"]["via_error"]["theta"])),
        ("via error theta_dot [rad/s]", lambda r: _fmt(r["summary"]["via_error"]["theta_dot"])),
        ("final error theta [rad]", lambda r: _fmt(r["summary"]["final_error"]["theta"])),
        ("final error theta_dot [rad/s]",
         lambda r: _fmt(r["summary"]["final_error"]["theta_dot"])),
        ("complete", lambda r: str(r["summary"]["complete"])),
    ]
    modes = list(results)
    lines = [f"{'':32}" + "".join(f"{m:>14}" for m in modes)]
    lines += [f"{label:32}" + "".join(f"{get(results[m]):>14}" for m in modes)
              for label, get in rows]
    return "\n".join(lines)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.4f}"
