"""The ``pam_plant`` node: the simulated arm on DDS (a thin wrapper of :class:`Plant`).

Subscribes the stamped commands (``pam/pressure_command`` in Pa,
``motor/torque_command`` in N m), publishes ``joint_states`` and ``pam/pressure``
every tick stamped with the plant time, the counters on ``diagnostics`` at 2 Hz and
on a change (the safe state at once, other counters at most at 20 Hz), and serves
``~/reset``. Names, types, QoS and units come from :mod:`pam_hybrid_msgs_py`.

``clock.mode`` (fixed at start-up) says who owns time:

* ``wall``: ticks at 1 / control_period with the plant clock locked to the wall clock,
  catching up whole ticks when it runs late (real-time rehearsal). The tick loop runs in a
  child process without DDS (:mod:`pam_hybrid_sim.physics_process`): a publish that blocks
  this node's thread (Fast DDS's shared-memory health check of a dead reader) delays what
  is published, never the physics, its stamps or its command timeout.
* ``lockstep``: the plant is the clock. Its time starts at the wall time at start-up and
  advances exactly one period per tick; it publishes ``/clock`` as it reaches each time
  t, and the sample at t once the commands of the tick from t are in, just before that
  tick. It subscribes ``plan/reference`` and, inside the newest plan's window, ticks only
  once that tick's commands are in (:class:`pam_hybrid_sim.plant.Lockstep`); otherwise it runs
  at ``clock.real_time_factor`` (0: as fast as possible, in batches between which the
  executor serves commands, services and parameters).

Either way the plant's own timing is the wall clock (system/steady), never the ROS
clock: ``use_sim_time`` on the plant changes nothing.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections import deque
from dataclasses import asdict
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.parameters import declare_node_parameters
from pam_hybrid_control.ros.queue import take_delivered
from pam_hybrid_control.ros.runtime import run_node
from pam_hybrid_control.ros.throttle import ThrottledWarnings
from pam_hybrid_msgs_py import (
    CLOCK,
    DIAGNOSTICS,
    JOINT_STATES,
    MOTOR_COMMAND,
    PAM_PRESSURE,
    PLAN_REFERENCE,
    PLANT_NODE,
    PRESSURE_COMMAND,
    RESET,
    SERVICE_QOS,
    MessageError,
    clock_msg,
    joint_state_msg,
    ns_from_duration,
    ns_from_time,
    pa_from_mpa,
    parse_motor_command,
    parse_pressure,
    pressure_msg,
    recorder_qos,
    time_from_ns,
)
from pam_hybrid_sim.physics_process import (
    GIL_SWITCH_INTERVAL,
    NEXT_TICK,
    PRESSURE_CHANNEL,
    TORQUE_CHANNEL,
    Batch,
    PhysicsError,
    PhysicsProcess,
)
from pam_hybrid_sim.plant import (
    LOCKSTEP,
    MALFORMED,
    NS_PER_S,
    TICK,
    UNSTAMPED,
    UNSTAMPED_IN_WINDOW,
    Lockstep,
    Mismatch,
    Plant,
    PlantConfig,
    PlantStatus,
    Sample,
    Step,
    Window,
    check_start_state,
    plant_arm,
)

DIAGNOSTICS_PERIOD = 0.5  # s, 2 Hz
# A counter change is published at once if it is the safe state (or a timeout), else at
# most this often: a flood of bad commands (1 kHz) would otherwise mean 1 kHz of
# diagnostics, which starved the plant's own ticks (it fell seconds behind).
DIAGNOSTICS_MIN_INTERVAL_NS = 50_000_000  # 20 Hz
URGENT_COUNTERS = frozenset({"safe_state", "command_timeouts", "clock_jumps", "resets"})
# Lockstep ticks per callback at most (so command callbacks, services and parameters get
# their turn) at real_time_factor 0.
MAX_TICKS_PER_CALLBACK = 50
STREAM_DEPTH = 1000  # bound on the messages taken per topic before one tick


def plan_window(msg) -> Window:
    """The command window of a ``plan/reference`` message: its header stamp to its last
    point's ``time_from_start`` [ns, exact]. MessageError if it has no points."""
    if not msg.points:
        raise MessageError("plan without points")
    start_ns = ns_from_time(msg.header.stamp)
    return Window(start_ns, start_ns + ns_from_duration(msg.points[-1].time_from_start))


class PlantNode(Node):
    """rclpy node ``pam_plant``."""

    NODE_NAME = PLANT_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(PLANT_NODE, **kwargs)
        self._warnings = ThrottledWarnings(self.get_logger())  # one per bad message: cheap
        self._clock_mode: str | None = None  # fixed once declared
        self._store = declare_node_parameters(self, P.PLANT_NODE,
                                              extra_check=self._check_parameters)
        self._clock_mode = self._store.get("clock.mode")
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._wall = Clock(clock_type=ClockType.SYSTEM_TIME)
        plant = Plant.from_sections(self._store.shared, self._store.section,
                                    now_ns=self._wall_ns())
        # Lockstep: the plant lives here. Wall: in the physics process (started below, once
        # the publishers exist); None here.
        self._plant: Plant | None = plant
        self._physics: PhysicsProcess | None = None
        self._physics_batches: deque[Batch] = deque()  # received, for the executor's thread
        self.exit_code = 0  # run_node's exit code (1: the physics process died)
        self._store.on_change(self._on_parameters)
        # A reliable KEEP_LAST writer overwrites what a slow reader has not acknowledged
        # once its history is full: a reader whose DDS threads stall (a starved recorder;
        # lockstep idle time runs many ticks per wall second) is served again only from
        # that history, so keep as many samples as a recorder's reader holds. With depth 100
        # (0.4 s) the monitor lost 114 samples of a wall-clock throw beside CPU burners.
        # Depth does not affect QoS compatibility.
        self._pub_joint = JOINT_STATES.publisher(self, recorder_qos(JOINT_STATES))
        self._pub_pressure = PAM_PRESSURE.publisher(self, recorder_qos(PAM_PRESSURE))
        self._pub_diag = DIAGNOSTICS.publisher(self)
        self._command_subs = [
            PRESSURE_COMMAND.subscription(self, self._on_pressure_command),
            MOTOR_COMMAND.subscription(self, self._on_motor_command)]
        self.create_service(RESET.type, RESET.name, self._on_reset, qos_profile=SERVICE_QOS)
        self._lockstep: Lockstep | None = None
        self._running = False  # a lockstep run is in progress (callbacks must not nest one)
        self._forwarding = False  # wall mode: taking the delivered commands (no nesting)
        self._outgoing: list[tuple[str, int | None, float]] = []  # wall mode: to forward
        self._last_counters: dict[str, Any] = {}
        self._last_diagnostics_ns = 0
        # Which process this is: a planner tells a restarted plant from a live one by it.
        self._instance = f"{os.getpid()}-{self._wall_ns()}"
        self._clock_ns: int | None = None  # lockstep: the time last published on /clock
        if self._clock_mode == LOCKSTEP:
            self._lockstep = Lockstep(plant.config)
            self._pub_clock = CLOCK.publisher(self)
            self._plan_sub = PLAN_REFERENCE.subscription(self, self._on_plan)
            self._wake = self.create_guard_condition(self._run_lockstep)
            self._timer = self._create_lockstep_timer()
            # Time starts now, once built (loading the physics kernels takes seconds).
            plant.reanchor(self._wall_ns(), jump=False)
            self._publish_clock(plant.time_ns)
        else:
            self._physics_arrived = self.create_guard_condition(self._on_physics_batches)
            self._physics = PhysicsProcess(plant, self._on_physics_batch, self._on_physics_exit)
            self._physics.lock_memory(self._store.get("lock_memory"))  # as the node's own
            self._plant = None
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=self._steady)
        self._publish_diagnostics()
        cfg = plant.config
        mismatch = asdict(Mismatch.from_section(self._store.section))
        pace = (f", real-time factor {cfg.real_time_factor:g}, wait timeout "
                f"{cfg.wait_timeout:g} s" if self._clock_mode == LOCKSTEP else "")
        self.get_logger().info(
            f"plant up: {1.0 / cfg.period:g} Hz, clock {self._clock_mode}{pace}, "
            f"{cfg.substeps} RK4 substeps, timeout {cfg.command_timeout:g} s, extra delay "
            f"{cfg.extra_delay_ticks} ticks, mismatch {self._store.get('mismatch.preset')}: "
            + ", ".join(f"{k} {v:g}" for k, v in mismatch.items()))

    def stop_summary(self) -> str:
        """What :func:`run_node` logs after "pam_plant stopped"."""
        status = self._status()
        return f"after {status.counters['ticks']} ticks (plant time {status.time:.3f} s)"

    def close(self) -> None:
        """Stop the physics process (wall mode); :func:`run_node` calls this at shutdown."""
        if self._physics is not None:
            self._physics.close()

    def _status(self) -> PlantStatus:
        return self._physics.status if self._physics is not None else self._plant.status()

    def _wall_ns(self) -> int:
        return self._wall.now().nanoseconds

    def _check_parameters(self, values: dict[str, Any]) -> None:
        check_start_state(values)
        if self._clock_mode is not None and values["clock.mode"] != self._clock_mode:
            # Switching would move the plant's time to another clock (even backwards).
            raise P.ParameterError(f"parameter 'clock.mode': fixed at start-up "
                                   f"({self._clock_mode}); restart the plant to change it")

    def _create_lockstep_timer(self):
        """Lockstep: the 1 / period rate on the steady clock drives the idle pace, the
        wait's timeout and /clock repeats."""
        return self.create_timer(self._plant.config.period, self._on_lockstep_timer,
                                 clock=self._steady)

    # ------------------------------------------------------------- callbacks

    def _on_physics_batch(self, batch: Batch) -> None:
        """Wall mode, in the physics receiver's thread: hand the batch to the executor. Its
        thread publishes: with two threads of Python at work in this process, each waiting
        for the GIL held by the other (descheduled on a busy machine), commands beside 3 CPU
        burners came late 2-3 times as often."""
        self._physics_batches.append(batch)
        self._physics_arrived.trigger()

    def _on_physics_batches(self) -> None:
        """Wall mode: publish the samples received, log the events, warn the rejections."""
        self._after_change()

    def _on_physics_exit(self, code: int | None) -> None:
        """Wall mode: the physics process died (the plant cannot go on): stop the node."""
        self.get_logger().error(f"the physics process exited (code {code}): stopping the plant")
        self.exit_code = 1
        os.kill(os.getpid(), signal.SIGTERM)

    def _on_lockstep_timer(self) -> None:
        step = self._run_lockstep()
        if step is not None and step.for_commands and self._clock_ns is not None:
            # Waiting on the sender, which acts on /clock: repeat it (best effort, so one
            # sample may be lost; a repeat of the same time moves no clock).
            self._pub_clock.publish(clock_msg(self._clock_ns))

    def _run_lockstep(self) -> Step | None:
        """Simulate what the lockstep rule allows now; None if a run is in progress (a
        command taken inside it calls back here)."""
        if self._running or self._lockstep is None:
            return None
        self._running = True
        try:
            _, step = self._lockstep.advance(self._plant, time.monotonic_ns,
                                             MAX_TICKS_PER_CALLBACK,
                                             before_step=self._take_delivered,
                                             on_sample=self._publish_sample,
                                             on_time=self._publish_clock)
        finally:
            self._running = False
        if step.action == TICK:
            self._wake.trigger()  # more is due: continue after the executor's other work
        self._after_change()
        return step

    def _take_delivered_commands(self) -> None:
        """Take every command already delivered (before a lockstep decision; wall mode, as
        one arrives): the executor would take them one per wait, later
        (see :mod:`pam_hybrid_control.ros.queue`)."""
        for sub in self._command_subs:
            take_delivered(sub, STREAM_DEPTH)

    def _take_delivered(self) -> None:
        """Lockstep: the commands, and a plan, already delivered (the decision needs both)."""
        self._take_delivered_commands()
        take_delivered(self._plan_sub, 1)

    def _on_pressure_command(self, msg) -> None:
        self._on_command(msg, PRESSURE_CHANNEL, parse_pressure)

    def _on_motor_command(self, msg) -> None:
        self._on_command(msg, TORQUE_CHANNEL, parse_motor_command)

    def _on_command(self, msg, channel: str, parse) -> None:
        """A command message of ``channel``: parsed (Pa -> MPa), stamped (a zero stamp: the
        next tick's time; a lockstep plant drops one inside a throw's window, counted: the
        rule is the wire's, the Plant itself takes any time) and handed to the plant."""
        try:
            _, value = parse(msg)
        except (MessageError, TypeError, ValueError) as err:
            self._reject(f"malformed {_COMMAND_NAMES[channel]}: {err}")
            return
        stamp_ns = ns_from_time(msg.header.stamp)
        if stamp_ns == UNSTAMPED:
            if self._lockstep is not None and (
                    problem := self._lockstep.unstamped_problem(self._plant)):
                self._reject(f"a command with {problem}", UNSTAMPED_IN_WINDOW)
                return
            stamp_ns = NEXT_TICK if self._physics is not None else self._plant.next_tick_ns
        if self._physics is not None:
            self._forward(channel, stamp_ns, value)  # rejections come back in a Batch
            return
        apply = (self._plant.command_pressure if channel == PRESSURE_CHANNEL
                 else self._plant.command_torque)
        if not apply(None, value, stamp_ns=stamp_ns):
            self._warn_rejected(channel, value, self._plant.last_rejection)
        self._after_command()

    def _forward(self, channel: str, stamp_ns: int | None, value: float) -> None:
        """Wall mode: forward this command and every other one already delivered, in one
        message, rather than one per executor wait (rclpy's executor takes one message per
        subscription per wait, and each wait costs the node's thread more than a command's
        share of the 4 ms period)."""
        self._outgoing.append((channel, stamp_ns, value))
        if self._forwarding:
            return  # called back from the take below
        self._forwarding = True
        try:
            self._take_delivered_commands()
        finally:
            self._forwarding = False
        outgoing, self._outgoing = self._outgoing, []
        self._physics.commands(outgoing)

    def _warn_rejected(self, channel: str, value: float, why: str) -> None:
        unit = "MPa" if channel == PRESSURE_CHANNEL else "N m"
        self._warnings.warning(channel, f"rejected a {_COMMAND_NAMES[channel]} "
                               f"({value!r} {unit}): {why}")

    def _after_command(self) -> None:
        # Lockstep: the commands a waiting tick needs may just have come.
        if self._run_lockstep() is None:
            self._after_change()

    def _on_plan(self, msg) -> None:
        plant = self._plant
        try:
            window = plan_window(msg)
        except (MessageError, TypeError, ValueError) as err:
            problem = f"malformed plan: {err}"
        else:
            problem = window.problem(plant.time_ns)
        if problem:
            plant.reject_plan(problem)
            self.get_logger().warning(f"rejected a plan: {problem}")
        else:
            self._lockstep.expect(window)
            if window.start_ns < plant.time_ns:
                # The plant ran past the start before the plan came (the sender chose the
                # start too close): the commands for the ticks before now will be late.
                self.get_logger().warning(
                    f"plan arrived {(plant.time_ns - window.start_ns) / NS_PER_S:.3f} s "
                    "(plant time) after its start: its first commands will be late")
        self._after_change(force=True)
        self._run_lockstep()

    def _reject(self, why: str, kind: str = MALFORMED) -> None:
        if self._physics is not None:
            self._physics.reject(why, kind)
        else:
            self._plant.reject(why, kind)
        self._warnings.warning(kind, f"rejected {why}")
        self._after_change()

    def _on_reset(self, request, response):
        # The plant clock stays on its grid (wall mode: locked to the wall clock already):
        # stamps keep advancing by exactly dt across a reset.
        try:
            response.message = self._reset()
        except PhysicsError as err:
            response.success, response.message = False, str(err)
            self.get_logger().error(f"reset failed: {err}")
            return response
        response.success = True
        self.get_logger().info(response.message)
        self._after_change(force=True)
        return response

    def _reset(self) -> str:
        """Reset the plant (published from the next tick on: never two samples per stamp)."""
        if self._physics is not None:
            return self._physics.reset()
        plant = self._plant
        plant.reset()
        self._lockstep.clear()  # a throw running is over
        return plant.reset_summary()

    def _on_parameters(self, changed: list[str]) -> None:
        config = PlantConfig.from_sections(self._store.shared, self._store.section)
        arm = plant_arm(self._store.shared, self._store.section)
        if self._physics is not None:
            self._physics.reconfigure(arm, config)  # a new period: re-anchored at its wall time
            if "lock_memory" in changed:
                self._physics.lock_memory(self._store.get("lock_memory"))
        else:
            old_period = self._plant.config.period
            # Lockstep: the plant's time goes on from where it is (it is the clock).
            self._plant.reconfigure(arm, config, now_ns=None)
            self._lockstep.configure(config)
            if config.period != old_period:
                self._timer.cancel()
                self.destroy_timer(self._timer)
                self._timer = self._create_lockstep_timer()
        self.get_logger().info("plant model rebuilt after: " + ", ".join(changed))

    # ------------------------------------------------------------ publishing

    def _publish_sample(self, sample: Sample) -> None:
        stamp = time_from_ns(sample.stamp_ns)
        joint = joint_state_msg(0.0, sample.theta, sample.theta_dot, sample.effort)
        joint.header.stamp = stamp
        pressure = pressure_msg(0.0, sample.pressure)
        pressure.header.stamp = stamp
        self._pub_joint.publish(joint)
        self._pub_pressure.publish(pressure)

    def _publish_clock(self, time_ns: int) -> None:
        """Lockstep: the plant's time is now ``time_ns`` (it waits there for the commands
        of a throw's tick; their sample follows once they are in)."""
        self._pub_clock.publish(clock_msg(time_ns))
        self._clock_ns = time_ns

    def _after_change(self, force: bool = False) -> None:
        """Log the plant's events once and publish diagnostics if a counter changed (the
        safe state and timeouts at once, other counters at most every 50 ms)."""
        for event in self._pop_events():
            self.get_logger().warning(event)
        if force or self._diagnostics_due(self._status()):
            self._publish_diagnostics()

    def _diagnostics_due(self, status: PlantStatus) -> bool:
        """A counter changed since the diagnostics last published: the safe state, timeouts,
        clock jumps and resets at once, the others once 50 ms have passed. (Wall mode: also
        asked from the physics receiver's thread; a stale answer costs one wake-up.)"""
        last = self._last_counters
        changed = [k for k, v in status.counters.items() if k != "ticks" and v != last.get(k)]
        if not changed:
            return False
        return bool(URGENT_COUNTERS.intersection(changed)) or \
            time.monotonic_ns() - self._last_diagnostics_ns >= DIAGNOSTICS_MIN_INTERVAL_NS

    def _pop_events(self) -> list[str]:
        """The plant's events since the last call (wall mode: the batches received are
        published here and their rejections warned)."""
        if self._physics is None:
            return self._plant.pop_events()
        events = []
        while self._physics_batches:
            batch = self._physics_batches.popleft()
            for sample in batch.samples:
                self._publish_sample(sample)
            events += batch.events
            for channel, value, why in batch.rejections:
                self._warn_rejected(channel, value, why)
        return events

    def _publish_diagnostics(self) -> None:
        plant = self._status()
        counters = plant.counters
        without_ticks = dict(counters)
        without_ticks.pop("ticks")
        self._last_counters = without_ticks
        self._last_diagnostics_ns = time.monotonic_ns()
        p_ref, tau_m = plant.held
        status = DiagnosticStatus()
        status.name = PLANT_NODE
        status.hardware_id = "pam_hybrid_sim"
        if counters["safe_state"]:
            status.level = DiagnosticStatus.WARN
            status.message = "safe state after a command timeout (P_ref = 0, tau_m = 0)"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "commands in force" if plant.throw_active else "idle"
        window = self._lockstep.window if self._lockstep is not None else None
        physics = self._physics
        max_lag_ns = physics.max_tick_lag_ns if physics is not None else 0
        values = {**counters, "instance": self._instance, "clock_mode": self._clock_mode,
                  "real_time_factor": plant.config.real_time_factor,
                  "throw_active": plant.throw_active,
                  "pending_commands": plant.pending, "held_p_ref_pa": pa_from_mpa(p_ref),
                  "held_tau_m_nm": tau_m, "plant_time_s": f"{plant.time:.6f}",
                  "extra_delay_ticks": plant.config.extra_delay_ticks,
                  "commands_cover_until_ns": plant.commands_cover_until_ns,
                  "safe_since_ns": plant.safe_since_ns or 0,
                  "max_command_lateness_ns": plant.max_command_lateness_ns,
                  "max_tick_lag_ms": round(max_lag_ns / 1e6, 3),
                  "physics_pid": physics.pid if physics is not None else os.getpid(),
                  "unsent_samples": physics.unsent_samples if physics is not None else 0,
                  "window_start_ns": window.start_ns if window else 0,
                  "window_end_ns": window.end_ns if window else 0}
        status.values = [KeyValue(key=k, value=_text(v)) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = time_from_ns(plant.time_ns)
        array.status = [status]
        self._pub_diag.publish(array)


_COMMAND_NAMES = {PRESSURE_CHANNEL: "pressure command", TORQUE_CHANNEL: "motor command"}


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def main(args: list[str] | None = None) -> None:
    """Entry point of ``pam-plant`` / ``ros2 run pam_hybrid plant``."""
    # Wall mode: the executor (commands in) and the physics receiver (samples out) take
    # turns at the GIL hundreds of times a second; with Python's default 5 ms wait for a
    # busy holder 3.1 % of six quiet wall-mode throws' commands came late, with 0.5 ms 1.2 %.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    run_node(PlantNode, args)


if __name__ == "__main__":
    main()
