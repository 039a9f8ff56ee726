"""The ``pam_plant`` node: the simulated arm on DDS (a thin wrapper of :class:`Plant`).

Subscribes the stamped commands (``pam/pressure_command`` in Pa,
``motor/torque_command`` in N m), ticks the plant at 1 / control_period with
its clock locked to the ROS clock (catching up whole ticks when a callback
runs late), publishes ``joint_states`` and ``pam/pressure`` every tick stamped
with the plant time, the counters on ``diagnostics`` at 2 Hz and on a change
(the safe state at once, other counters at most at 20 Hz), and serves
``~/reset``. Names, types, QoS and units come from :mod:`pam_hybrid_msgs_py`.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.parameters import declare_node_parameters
from pam_hybrid_control.ros.queue import take_delivered
from pam_hybrid_control.ros.runtime import run_node
from pam_hybrid_msgs_py import (
    DIAGNOSTICS,
    JOINT_STATES,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    RESET,
    SERVICE_QOS,
    MessageError,
    joint_state_msg,
    ns_from_time,
    pa_from_mpa,
    parse_motor_command,
    parse_pressure,
    pressure_msg,
)
from pam_hybrid_sim.plant import (
    NS_PER_S,
    Mismatch,
    Plant,
    PlantConfig,
    Sample,
    check_start_state,
    plant_arm,
)

DIAGNOSTICS_PERIOD = 0.5  # s, 2 Hz
# A counter change is published at once if it is the safe state (or a timeout), else at
# most this often: a flood of bad commands (1 kHz) would otherwise mean 1 kHz of
# diagnostics, which starved the plant's own ticks (it fell seconds behind).
DIAGNOSTICS_MIN_INTERVAL_NS = 50_000_000  # 20 Hz
# Catch-up bound: at most this many ticks per timer callback (so command callbacks get
# their turn); beyond the plant's CLOCK_JUMP_LAG_NS it skips time instead.
MAX_TICKS_PER_CALLBACK = 50
STREAM_DEPTH = 1000  # bound on the messages taken per topic before one tick


def _time_msg(stamp_ns: int) -> Time:
    """Exact builtin_interfaces/Time from integer ns (no float rounding)."""
    return Time(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)


class PlantNode(Node):
    """rclpy node ``pam_plant``."""

    NODE_NAME = PLANT_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(PLANT_NODE, **kwargs)
        self._store = declare_node_parameters(self, P.PLANT_NODE, extra_check=check_start_state)
        self._plant = Plant.from_sections(self._store.shared, self._store.section,
                                          now_ns=self._now_ns())
        self._store.on_change(self._on_parameters)
        self._pub_joint = self.create_publisher(JOINT_STATES.type, JOINT_STATES.name,
                                                JOINT_STATES.qos)
        self._pub_pressure = self.create_publisher(PAM_PRESSURE.type, PAM_PRESSURE.name,
                                                   PAM_PRESSURE.qos)
        self._pub_diag = self.create_publisher(DIAGNOSTICS.type, DIAGNOSTICS.name,
                                               DIAGNOSTICS.qos)
        self._command_subs = [
            self.create_subscription(PRESSURE_COMMAND.type, PRESSURE_COMMAND.name,
                                     self._on_pressure_command, PRESSURE_COMMAND.qos),
            self.create_subscription(MOTOR_COMMAND.type, MOTOR_COMMAND.name,
                                     self._on_motor_command, MOTOR_COMMAND.qos)]
        self.create_service(RESET.type, RESET.name, self._on_reset, qos_profile=SERVICE_QOS)
        self._timer = self.create_timer(self._plant.config.period, self._on_tick)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics)
        self._last_counters: dict[str, Any] = {}
        self._last_diagnostics_ns = 0
        self._anchored = False
        # Which process this is: a planner tells a restarted plant from a live one by it.
        self._instance = f"{os.getpid()}-{self._now_ns()}"
        self._max_lag_ns = 0  # worst lateness of a tick since the last reset
        self._publish_diagnostics()
        cfg = self._plant.config
        mismatch = asdict(Mismatch.from_section(self._store.section))
        self.get_logger().info(
            f"plant up: {1.0 / cfg.period:g} Hz, {cfg.substeps} RK4 substeps, timeout "
            f"{cfg.command_timeout:g} s, extra delay {cfg.extra_delay_ticks} ticks, mismatch "
            f"{self._store.get('mismatch.preset')}: "
            + ", ".join(f"{k} {v:g}" for k, v in mismatch.items()))

    @property
    def plant(self) -> Plant:
        return self._plant

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    # ------------------------------------------------------------- callbacks

    def _on_tick(self) -> None:
        now = self._now_ns()
        if not self._anchored:
            # Anchor at the first tick, not at construction: the executor may start
            # spinning a while after the node was built.
            self._plant.reanchor(now, jump=False)
            self._anchored = True
            return
        lag = now - self._plant.time_ns
        self._max_lag_ns = max(self._max_lag_ns, lag - self._plant.config.period_ns)
        if self._plant.skip_if_stalled(now):
            self.get_logger().warning(f"plant fell {lag / NS_PER_S:.2f} s behind the clock; "
                                      "re-anchoring its time")
        for sample in self._plant.advance_to(now, MAX_TICKS_PER_CALLBACK,
                                             before_tick=self._take_delivered_commands):
            self._publish_sample(sample)
        self._after_change()

    def _take_delivered_commands(self) -> None:
        """Take every command already delivered before a tick: catching up after a late
        timer callback would otherwise apply commands stamped for the missed ticks too
        late (see :mod:`pam_hybrid_control.ros.queue`)."""
        for sub in self._command_subs:
            take_delivered(sub, STREAM_DEPTH)

    def _on_pressure_command(self, msg) -> None:
        try:
            _, p_ref = parse_pressure(msg)
        except (MessageError, TypeError, ValueError) as err:
            self._reject(f"malformed pressure command: {err}")
            return
        if not self._plant.command_pressure(None, p_ref, stamp_ns=ns_from_time(msg.header.stamp)):
            self.get_logger().warning(f"rejected a pressure command ({p_ref!r} MPa): "
                                      f"{self._plant.last_rejection}", throttle_duration_sec=1.0)
        self._after_change()

    def _on_motor_command(self, msg) -> None:
        try:
            _, tau_m = parse_motor_command(msg)
        except (MessageError, TypeError, ValueError) as err:
            self._reject(f"malformed motor command: {err}")
            return
        if not self._plant.command_torque(None, tau_m, stamp_ns=ns_from_time(msg.header.stamp)):
            self.get_logger().warning(f"rejected a motor command ({tau_m!r} N m): "
                                      f"{self._plant.last_rejection}", throttle_duration_sec=1.0)
        self._after_change()

    def _reject(self, why: str) -> None:
        self._plant.reject(why)
        self.get_logger().warning(f"rejected {why}", throttle_duration_sec=1.0)
        self._after_change()

    def _on_reset(self, request, response):
        # The plant clock stays on its grid (it is locked to the ROS clock already):
        # stamps keep advancing by exactly dt across a reset.
        self._plant.reset()  # published from the next tick on (never two samples per stamp)
        self._max_lag_ns = 0
        theta, theta_dot, pressure = self._plant.config.start
        response.success = True
        response.message = (f"reset to theta={theta:g} rad, theta_dot={theta_dot:g} rad/s, "
                            f"P={pressure:g} MPa at t={self._plant.time:.6f} s; "
                            "pending commands cleared")
        self.get_logger().info(response.message)
        self._after_change(force=True)
        return response

    def _on_parameters(self, changed: list[str]) -> None:
        old_period = self._plant.config.period
        config = PlantConfig.from_sections(self._store.shared, self._store.section)
        self._plant.reconfigure(plant_arm(self._store.shared, self._store.section), config,
                                now_ns=self._now_ns())
        if config.period != old_period:
            self._timer.cancel()
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(config.period, self._on_tick)
        self.get_logger().info("plant model rebuilt after: " + ", ".join(changed))

    # ------------------------------------------------------------ publishing

    def _publish_sample(self, sample: Sample) -> None:
        stamp = _time_msg(sample.stamp_ns)
        joint = joint_state_msg(0.0, sample.theta, sample.theta_dot, sample.effort)
        joint.header.stamp = stamp
        pressure = pressure_msg(0.0, sample.pressure)
        pressure.header.stamp = stamp
        self._pub_joint.publish(joint)
        self._pub_pressure.publish(pressure)

    def _after_change(self, force: bool = False) -> None:
        """Log the plant's events once and publish diagnostics if a counter changed (the
        safe state and timeouts at once, other counters at most every 50 ms)."""
        for event in self._plant.pop_events():
            self.get_logger().warning(event)
        counters = self._plant.counters.as_dict()
        counters.pop("ticks")
        if not force and counters == self._last_counters:
            return
        urgent = force or any(counters[k] != self._last_counters.get(k)
                              for k in ("safe_state", "command_timeouts", "clock_jumps",
                                        "resets"))
        if urgent or self._now_ns() - self._last_diagnostics_ns >= DIAGNOSTICS_MIN_INTERVAL_NS:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        plant = self._plant
        counters = plant.counters.as_dict()
        without_ticks = dict(counters)
        without_ticks.pop("ticks")
        self._last_counters = without_ticks
        self._last_diagnostics_ns = self._now_ns()
        p_ref, tau_m = plant.held
        status = DiagnosticStatus()
        status.name = PLANT_NODE
        status.hardware_id = "pam_hybrid_sim"
        if counters["safe_state"]:
            status.level = DiagnosticStatus.WARN
            status.message = "safe state after a command timeout (P_ref = 0, tau_m = 0)"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "running a throw" if plant.throw_active else "idle"
        values = {**counters, "instance": self._instance, "throw_active": plant.throw_active,
                  "pending_commands": plant.pending, "held_p_ref_pa": pa_from_mpa(p_ref),
                  "held_tau_m_nm": tau_m, "plant_time_s": f"{plant.time:.6f}",
                  "commands_cover_until_ns": plant.commands_cover_until_ns,
                  "safe_since_ns": plant.safe_since_ns or 0,
                  "max_tick_lag_ms": round(self._max_lag_ns / 1e6, 3)}
        status.values = [KeyValue(key=k, value=_text(v)) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = _time_msg(plant.time_ns)
        array.status = [status]
        self._pub_diag.publish(array)


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def main(args: list[str] | None = None) -> None:
    """Entry point of ``pam-plant`` / ``ros2 run pam_hybrid plant``."""
    run_node(PlantNode, args)


if __name__ == "__main__":
    main()
