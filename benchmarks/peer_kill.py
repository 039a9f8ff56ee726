#!/usr/bin/env python3
"""Does the plant stall when a peer process dies? SIGKILL a peer N times, per DDS transport.

Starts the real plant node and, N times, a small peer process that does what the planner does
on the wire (reads joint states, pressure and diagnostics, sends zero commands at 250 Hz);
kills it with SIGKILL after a random fraction of a second and reads the plant's worst tick
lateness since the trial's reset (``max_tick_lag_ms`` in its diagnostics). Prints one line
per configuration (DDS transport, the plant's ``lock_memory``): trials, stalls over 100 ms,
worst and median lag.

    python benchmarks/peer_kill.py --trials 40 --transports shm UDPv4 --lock-memory false true

``shm`` is Fast DDS's default (shared memory and UDP: ``FASTDDS_BUILTIN_TRANSPORTS=DEFAULT``),
``UDPv4`` sets ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` for the plant and the peer. Figures and
what they mean: docs/reliability.md ("What the figures mean on a shared machine").
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

sys.path.insert(0, str(REPO))

from pam_hybrid_testing import ros_harness  # noqa: E402

PEER = r"""
import sys, rclpy
from rclpy.executors import SingleThreadedExecutor
from pam_hybrid_msgs_py import (DIAGNOSTICS, JOINT_STATES, MOTOR_COMMAND, PAM_PRESSURE,
                                PRESSURE_COMMAND, motor_command_msg, pressure_msg)
rclpy.init()
node = rclpy.create_node("pam_peer")
seen = []
def on_joint(msg):
    if not seen:
        print("ready", flush=True)
    seen.append(1)
for topic, callback in ((JOINT_STATES, on_joint), (PAM_PRESSURE, lambda m: None),
                        (DIAGNOSTICS, lambda m: None)):
    node.create_subscription(topic.type, topic.name, callback, topic.qos)
motor = node.create_publisher(MOTOR_COMMAND.type, MOTOR_COMMAND.name, MOTOR_COMMAND.qos)
valve = node.create_publisher(PRESSURE_COMMAND.type, PRESSURE_COMMAND.name, PRESSURE_COMMAND.qos)
def send():
    now = node.get_clock().now().nanoseconds * 1e-9
    motor.publish(motor_command_msg(now, 0.0))
    valve.publish(pressure_msg(now, 0.0))
node.create_timer(0.004, send)
executor = SingleThreadedExecutor()
executor.add_node(node)
executor.spin()
"""


def spin_watching(client: ros_harness.RosTestClient, seconds: float) -> float:
    """Spin ``client`` for ``seconds``; the longest pause of this process [s] (a machine-wide
    stall pauses it too, a stall of the plant alone does not)."""
    end = last = time.monotonic()
    end += seconds
    gap = 0.0
    while last < end:
        client.spin_once(0.01)
        now = time.monotonic()
        gap, last = max(gap, now - last), now
    return gap


def run(transport: str, lock: bool, trials: int, seed: int) -> list[float]:
    """The plant's worst tick lag [ms] caused by each of ``trials`` peer kills (0 when the
    worst lag since the reset came before the kill: the peer's start)."""
    from pam_hybrid_msgs_py import DIAGNOSTICS, RESET, parse_plant_status

    extra = {"FASTDDS_BUILTIN_TRANSPORTS": "DEFAULT" if transport == "shm" else transport}
    rng = random.Random(seed)
    lags, starts = [], []
    with tempfile.TemporaryDirectory(prefix="pam_peer_kill_") as work:
        # A node's own section in a params file beats -p: the override is a second file.
        overlay = Path(work) / "plant_overlay.yaml"
        overlay.write_text("pam_plant:\n  ros__parameters:\n"
                           f"    lock_memory: {str(lock).lower()}\n")
        plant = ros_harness.NodeProcess("pam_hybrid_sim.plant_node", work, name="plant", env=extra,
                                        ros_args=["--params-file", str(overlay)]).start()
        client = ros_harness.RosTestClient("pam_peer_kill")

        def lag_since(mark_ns: int) -> float:
            """The plant's max_tick_lag_ms in its first diagnostics stamped after mark_ns."""
            [msg] = client.wait_for_messages(
                DIAGNOSTICS, 1, 30.0, process=plant,
                predicate=lambda m: (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                                     >= mark_ns) and parse_plant_status(m))
            return float(parse_plant_status(msg)["max_tick_lag_ms"])

        try:
            client.wait_for_service(RESET, 120.0, process=plant)
            for _ in range(trials):
                client.call(RESET, process=plant)
                peer = subprocess.Popen([sys.executable, "-c", PEER],
                                        env=ros_harness.ros_env(extra), stdout=subprocess.PIPE,
                                        stderr=subprocess.DEVNULL, text=True)
                assert peer.stdout is not None and peer.stdout.readline().strip() == "ready"
                before = lag_since(client.node.get_clock().now().nanoseconds)
                client.spin_for(rng.uniform(0.0, 0.5))
                peer.send_signal(signal.SIGKILL)
                peer.wait(30)
                client_gap = spin_watching(client, 1.0)  # a stall shows in the lag after it
                after = lag_since(client.node.get_clock().now().nanoseconds)
                if after > before and after > 100.0:
                    print(f"  stall {after:.0f} ms; this process's own longest pause "
                          f"{client_gap * 1e3:.0f} ms", flush=True)
                lags.append(after if after > before else 0.0)
                starts.append(before)
        finally:
            client.destroy()
            plant.stop()
    print(f"  {transport}, lock_memory {lock}: worst lag while the peer started and ran: "
          f"{max(starts):.1f} ms", flush=True)
    return lags


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--transports", nargs="+", default=["shm"], choices=["shm", "UDPv4"])
    parser.add_argument("--lock-memory", nargs="+", default=["false", "true"],
                        choices=["false", "true"], help="the plant's lock_memory parameter")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    ros_harness.configure_environment()
    import rclpy

    rclpy.init()
    try:
        for transport in args.transports:
            for lock in args.lock_memory:
                lags = run(transport, lock == "true", args.trials, args.seed)
                stalls = sum(lag > 100.0 for lag in lags)
                print(f"{transport}, lock_memory {lock}: {len(lags)} peer kills, {stalls} plant "
                      f"stalls > 100 ms, worst lag {max(lags):.1f} ms, median "
                      f"{statistics.median(lags):.1f} ms", flush=True)
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    main()
