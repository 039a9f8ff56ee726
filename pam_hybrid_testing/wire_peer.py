"""A planner on the wire, without the planning: ``python -m pam_hybrid_testing.wire_peer``.

Subscribes to what a streaming planner reads (joint states, pressure, the plant's
diagnostics) and, with ``--listen-commands``, to the commands of others (as a monitor does);
publishes zero P_ref and tau_m commands stamped now at 250 Hz from a timer of its main thread,
as the planner streams a throw. Prints ``ready`` once it has a joint state and (listening)
its command readers have matched ``--publishers`` command publishers (itself included);
until then it says every second on stderr what it waits for. ``--lock-memory`` locks its pages
as the nodes' ``lock_memory`` parameter does. benchmarks/peer_kill.py runs it as a survivor
and as the peer it kills.
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--listen-commands", action="store_true")
    parser.add_argument("--publishers", type=int, default=2,
                        help="command publishers to match before ready (listening)")
    parser.add_argument("--lock-memory", action="store_true")
    args = parser.parse_args(argv)
    if args.lock_memory:
        from pam_hybrid_control.realtime import lock_memory

        problem = lock_memory()
        if problem:
            print(f"wire_peer: {problem}", file=sys.stderr)

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from pam_hybrid_msgs_py import (
        DIAGNOSTICS,
        JOINT_STATES,
        MOTOR_COMMAND,
        PAM_PRESSURE,
        PRESSURE_COMMAND,
        motor_command_msg,
        pressure_msg,
    )

    rclpy.init()
    node = rclpy.create_node("pam_wire_peer")
    motor = MOTOR_COMMAND.publisher(node)
    valve = PRESSURE_COMMAND.publisher(node)
    listened = [topic.subscription(node, lambda m: None)
                for topic in ((MOTOR_COMMAND, PRESSURE_COMMAND) if args.listen_commands else ())]
    announced = []
    joint_states = []

    def matched() -> bool:
        return all(sub.get_publisher_count() >= args.publishers for sub in listened)

    def on_joint_state(msg) -> None:
        joint_states.append(1)
        if not announced and matched():
            announced.append(1)
            print("ready", flush=True)

    def still_waiting() -> None:
        if not announced:
            print(f"wire_peer: {len(joint_states)} joint states; command publishers matched: "
                  f"{[sub.get_publisher_count() for sub in listened]} of {args.publishers}",
                  file=sys.stderr, flush=True)

    node.create_timer(1.0, still_waiting)

    JOINT_STATES.subscription(node, on_joint_state)
    for topic in (PAM_PRESSURE, DIAGNOSTICS):
        topic.subscription(node, lambda m: None)

    def send() -> None:
        now = node.get_clock().now().nanoseconds * 1e-9
        motor.publish(motor_command_msg(now, 0.0))
        valve.publish(pressure_msg(now, 0.0))

    node.create_timer(0.004, send)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


if __name__ == "__main__":
    main()
