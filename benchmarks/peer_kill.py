#!/usr/bin/env python3
"""Do the surviving nodes stall when a peer dies or a new one matches? Per DDS transport.

Runs the plant, the planner (idle) and a streamer (what the planner does on the wire while it
streams a throw: pam_hybrid_testing.wire_peer, zero commands at 250 Hz) and watches the main
thread of each (and the plant's physics process, ``physics``: its wall-mode tick loop, which
talks no DDS) from outside (pam_hybrid_testing.stalls: every stretch > 30 ms in which the
thread never ran, and whether it slept, waited for a CPU or ran). Then, trial after trial, a
peer joins the graph and leaves it:

* ``kill``: a second streamer that also reads the commands (a planner on the wire, as a
  monitor reads them too), SIGKILLed 0.2-1 s after it matched;
* ``monitor``: the real monitor node (which matches every topic), stopped with SIGTERM
  0.2-1 s after it was discovered.

A stall counts in the window it began in: ``join`` (the peer's start to the signal:
discovery and matching) or ``leave`` (the signal to 1 s after the peer's exit). The plant's
own worst tick lateness (``max_tick_lag_ms`` since a reset before each trial) is a second
opinion. Each transport runs in a process of its own (Fast DDS reads its transport once per
process); ``--rounds`` alternates them so that a change of the machine's load meets each.

    python benchmarks/peer_kill.py --trials 50 --rounds 2 --transports shm+udp udp shm

Prints the load average with every block and, per transport and scenario, the survivors'
stalls of 120 ms or more by kind (blocked: asleep inside the process, the DDS kind; starved:
waiting for a CPU, the machine's), of 300 ms or more and of 1 s or more, and each stall with
where its threads were (the main thread's wait, the threads asleep in nanosleep);
``--json`` keeps every stall. Figures and
what they mean: docs/reliability.md ("DDS transport").
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent

sys.path.insert(0, str(REPO))

from pam_hybrid_testing import ros_harness  # noqa: E402
from pam_hybrid_testing.stalls import Stall, StallWatch  # noqa: E402

SCENARIOS = ("kill", "monitor")
SURVIVORS = ("plant", "physics", "planner", "streamer")  # physics: the plant's tick loop
WINDOWS = ("join", "leave")
# What the table counts as a stall: longer than the idle planner's own wait for work (its
# spin times out after 100 ms when no sample arrives).
STALL_MS = 120.0
WATCH_AFTER_LEAVE = 1.0  # s


def load_average() -> float:
    return os.getloadavg()[0]


def start_wire_peer(log: Path, *flags: str) -> subprocess.Popen:
    """A wire_peer process (stderr to ``log``); returns once it printed ``ready`` (its
    readers matched)."""
    with open(log, "ab") as err:
        peer = subprocess.Popen([sys.executable, "-m", "pam_hybrid_testing.wire_peer", *flags],
                                env=ros_harness.ros_env(), stdout=subprocess.PIPE, stderr=err,
                                text=True, cwd=REPO)
    assert peer.stdout is not None
    said = []  # Fast DDS prints its errors on stdout
    deadline = time.monotonic() + ros_harness.START_TIMEOUT
    while "ready" not in said and time.monotonic() < deadline:
        readable, _, _ = select.select([peer.stdout], [], [], deadline - time.monotonic())
        line = peer.stdout.readline() if readable else ""
        if not line:
            break  # no more output, or none in time
        said.append(line.strip())
    if "ready" not in said:
        peer.kill()
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-3:] + said[-3:])
        raise RuntimeError(f"wire peer did not get ready (exit {peer.wait(10)}):\n{tail}")
    return peer


class Bench:
    """The survivors of one transport and the client that drives the trials."""

    def __init__(self, work: Path, lock_memory: bool) -> None:
        from pam_hybrid_msgs_py import MONITOR_NODE, PLAN_THROW, PLANNER_NODE, PLANT_NODE, RESET

        self.work = work
        self.lock_memory = lock_memory
        # A node's own section in a params file beats -p: the override is a second file.
        # The monitor, a peer here, needs no locked memory (and locks 400 MB per start). The
        # plant runs on the wall clock (its tick lag is a figure here), so planner and monitor
        # keep theirs (use_sim_time false).
        self.overlay = work / "overlay.yaml"
        self.overlay.write_text(yaml.safe_dump({
            PLANT_NODE: {"ros__parameters": {"lock_memory": lock_memory,
                                             "clock": {"mode": "wall"}}},
            PLANNER_NODE: {"ros__parameters": {"lock_memory": lock_memory}},
            MONITOR_NODE: {"ros__parameters": {"lock_memory": False,
                                               "record_dir": str(work / "runs")}}}))
        overlay = self.overlay
        self.plant = ros_harness.NodeProcess("pam_hybrid_sim.plant_node", work, name="plant",
                                             ros_args=["--params-file", str(overlay)]).start()
        self.planner = ros_harness.NodeProcess(
            "pam_hybrid_control.ros.planner_node", work, name="planner",
            ros_args=["--params-file", str(overlay)]).start()
        self.client = ros_harness.RosTestClient("pam_peer_kill")
        self.client.wait_for_service(RESET, ros_harness.START_TIMEOUT, process=self.plant)
        self.client.wait_for_service(PLAN_THROW, ros_harness.START_TIMEOUT,
                                     process=self.planner)
        self.streamer = start_wire_peer(work / "streamer.log",
                                        *(["--lock-memory"] if lock_memory else []))

    def pids(self) -> dict[str, int]:
        assert self.plant.proc is not None and self.planner.proc is not None
        return {"plant": self.plant.proc.pid, "physics": self.plant.child_pid(),
                "planner": self.planner.proc.pid, "streamer": self.streamer.pid}

    def dead(self) -> list[str]:
        """The survivors that are no longer running (another session may end them)."""
        return [name for name, running in (("plant", self.plant.running),
                                           ("physics", self.plant.running),
                                           ("planner", self.planner.running),
                                           ("streamer", self.streamer.poll() is None))
                if not running]

    def close(self) -> None:
        self.streamer.terminate()
        try:
            self.streamer.wait(30)
        except subprocess.TimeoutExpired:  # seen with shared memory only
            print("  the streamer did not stop within 30 s of SIGTERM; killed", flush=True)
            self.streamer.kill()
            self.streamer.wait(30)
        self.client.destroy()
        for node in ros_harness.live_processes():
            node.stop()

    def plant_lag_ms(self) -> float:
        """The plant's max_tick_lag_ms in its first diagnostics stamped from now on."""
        from pam_hybrid_msgs_py import DIAGNOSTICS, ns_from_time, parse_plant_status

        mark = self.client.node.get_clock().now().nanoseconds
        [msg] = self.client.wait_for_messages(
            DIAGNOSTICS, 1, 30.0, process=self.plant,
            predicate=lambda m: ns_from_time(m.header.stamp) >= mark and parse_plant_status(m))
        return float(parse_plant_status(msg)["max_tick_lag_ms"])

    def start_peer(self, scenario: str) -> tuple[Any, int]:
        """The scenario's peer, started and matched; (the peer, the signal that ends it)."""
        if scenario == "kill":
            # Command publishers: the planner's, the streamer's and its own.
            return start_wire_peer(self.work / "peer.log", "--listen-commands",
                                   "--publishers", "3"), signal.SIGKILL
        from pam_hybrid_msgs_py import JOINT_STATES, MONITOR_NODE

        def monitor_readers() -> set[tuple[int, ...]]:
            # By endpoint: a killed peer's readers stay on the graph until their lease ends.
            return {tuple(info.endpoint_gid) for info in
                    self.client.node.get_subscriptions_info_by_topic(JOINT_STATES.name)
                    if info.node_name == MONITOR_NODE}

        before = monitor_readers()
        monitor = ros_harness.NodeProcess(
            "pam_hybrid_control.ros.monitor_node", self.work, name="monitor",
            ros_args=["--params-file", str(self.overlay)]).start()
        try:
            self.client.wait_until(lambda: monitor_readers() - before,
                                   ros_harness.START_TIMEOUT,
                                   "the monitor's reader of the joint states", monitor)
        except BaseException:
            monitor.stop()
            raise
        return monitor, signal.SIGTERM

    def try_trial(self, scenario: str, rng: random.Random) -> dict[str, Any]:
        """:meth:`trial`, or what went wrong (a peer that never matched is a finding too)."""
        try:
            return self.trial(scenario, rng)
        except (AssertionError, RuntimeError) as err:
            print(f"  {scenario} trial failed: {err}", flush=True)
            return {"scenario": scenario, "error": str(err)}

    def trial(self, scenario: str, rng: random.Random) -> dict[str, Any]:
        """One peer joins and leaves; the windows (monotonic s) and the plant's own lags."""
        from pam_hybrid_msgs_py import RESET

        self.client.call(RESET, process=self.plant)  # max_tick_lag_ms counts from here
        joined = time.monotonic()
        peer, sig = self.start_peer(scenario)
        proc = peer.proc if isinstance(peer, ros_harness.NodeProcess) else peer
        try:
            self.client.spin_for(rng.uniform(0.2, 1.0))
            lag_join = self.plant_lag_ms()
            left = time.monotonic()
            proc.send_signal(sig)
            code = proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(30)
        if isinstance(peer, ros_harness.NodeProcess):
            peer.stop()  # closes its log
        self.client.spin_for(WATCH_AFTER_LEAVE)
        lag_total = self.plant_lag_ms()
        return {"scenario": scenario, "join": [joined, left], "leave": [left, time.monotonic()],
                "exit_code": code, "plant_lag_join_ms": lag_join,
                "plant_lag_leave_ms": lag_total if lag_total > lag_join else None}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def worker(transport: str, scenarios: Iterable[str], trials: int, seed: int,
           lock_memory: bool, out: Path) -> None:
    """One block: this transport's survivors, ``trials`` of each scenario; JSON to ``out``."""
    ros_harness.configure_environment(transport)
    import rclpy

    rclpy.init()
    rng = random.Random(seed)
    load = [load_average()]
    started = time.monotonic()
    try:
        with tempfile.TemporaryDirectory(prefix="pam_peer_kill_") as folder:
            bench = Bench(Path(folder), lock_memory)
            try:
                pids = bench.pids()
                cpu = {name: -cpu_seconds(pid) for name, pid in pids.items()}
                cpu_started = time.monotonic()
                with StallWatch(pids, Path(folder) / "stalls.jsonl") as watch:
                    results = []
                    for scenario in [s for s in scenarios for _ in range(trials)]:
                        if bench.dead():
                            print(f"  {', '.join(bench.dead())} ended; the block stops after "
                                  f"{len(results)} trials", flush=True)
                            break
                        results.append(bench.try_trial(scenario, rng))
                    stalls = watch.stalls()
                    # Share of one core each survivor used while the trials ran [%].
                    cpu = {name: round(100 * (cpu[name] + cpu_seconds(pid))
                                       / (time.monotonic() - cpu_started), 1)
                           for name, pid in pids.items() if name not in bench.dead()}
            finally:
                bench.close()
    finally:
        for node in ros_harness.live_processes():  # a start that failed half-way
            node.stop()
        rclpy.try_shutdown()
    load.append(load_average())
    out.write_text(json.dumps({"transport": transport, "load": load, "lock_memory": lock_memory,
                               "cpu_percent": cpu,
                               "minutes": (time.monotonic() - started) / 60, "trials": results,
                               "stalls": [s.as_dict() for s in stalls]}))


def window_of(stall: Stall, trials: list[dict[str, Any]]) -> str | None:
    """The window a stall began in (None: between trials)."""
    for trial in trials:
        for window in WINDOWS:
            begin, end = trial[window]
            if begin <= stall.start < end:
                return window
    return None


def overlap_s(a: Stall, b: Stall) -> float:
    return max(0.0, min(a.end, b.end) - max(a.start, b.start))


def kind(stall: Stall, plant_stalls: list[Stall]) -> str:
    """:attr:`Stall.kind`, or ``plant`` for the idle planner, which only wakes for the
    plant's samples, when it had none because the plant had stalled."""
    if stall.name == "planner" and any(overlap_s(stall, p) >= 0.5 * (stall.end - stall.start)
                                       for p in plant_stalls):
        return "plant"
    return stall.kind


def summarise(blocks: list[dict[str, Any]], transport: str, scenario: str) -> list[str]:
    """The table lines of one transport and scenario over all its blocks."""
    counts: dict[tuple[str, str], dict[str, list[float]]] = {
        (name, window): {"blocked": [], "starved": [], "busy": [], "plant": []}
        for name in SURVIVORS for window in WINDOWS}
    trials, failed, lags, loads, details = 0, 0, [], [], []
    cpu: dict[str, list[float]] = {name: [] for name in SURVIVORS}
    for block in blocks:
        if block["transport"] != transport:
            continue
        mine = [t for t in block["trials"] if t["scenario"] == scenario and "error" not in t]
        failed += sum(t["scenario"] == scenario and "error" in t for t in block["trials"])
        trials += len(mine)
        loads += block["load"]
        for name, percent in block.get("cpu_percent", {}).items():
            cpu[name].append(percent)
        lags += [t[k] for t in mine for k in ("plant_lag_join_ms", "plant_lag_leave_ms")
                 if t[k] is not None]
        stalls = [Stall.from_dict(row) for row in block["stalls"]]
        plant_stalls = [st for st in stalls if st.name == "plant"]
        for stall in stalls:
            window = window_of(stall, mine)
            if stall.ms < STALL_MS or window is None:
                continue
            what = kind(stall, plant_stalls)
            counts[(stall.name, window)][what].append(stall.ms)
            details.append(f"    {window:5} {stall.ms:7.0f} ms {what:8} {stall.describe()}")
    if not trials:
        return []
    lines = [f"{transport} / {scenario}: {trials} trials ({failed} more failed), load average "
             f"{min(loads):.1f}-{max(loads):.1f}, plant's own worst tick lag "
             f"{max(lags, default=0.0):.0f} ms; CPU (% of a core, both scenarios) "
             + ", ".join(f"{n} {sum(v) / len(v):.0f}" for n, v in cpu.items() if v),
             f"  {'':14} blocked: >= {STALL_MS:.0f} ms  >= 300 ms  >= 1 s  worst   | starved "
             "(worst) | busy | planner after a plant stall"]
    for (name, window), c in counts.items():
        blocked = c["blocked"]
        lines.append(
            f"  {name:8} {window:5}  {len(blocked):12} {sum(ms >= 300 for ms in blocked):9} "
            f"{sum(ms >= 1000 for ms in blocked):6} {max(blocked, default=0):6.0f} ms | "
            f"{len(c['starved']):4} ({max(c['starved'], default=0):4.0f} ms) | "
            f"{len(c['busy']):4} | {len(c['plant']):4}")
    return lines + sorted(details)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=30, help="per scenario and block")
    parser.add_argument("--rounds", type=int, default=1, help="blocks per transport")
    parser.add_argument("--transports", nargs="+", default=["shm+udp", "udp"],
                        choices=sorted(ros_harness.TRANSPORTS))
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    parser.add_argument("--lock-memory", choices=["false", "true"], default="true",
                        help="the survivors' lock_memory (paging stalls out of the picture)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write every block (trials and stalls) to this file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # internal: OUT path of one block
    args = parser.parse_args()
    lock = args.lock_memory == "true"
    if args.worker:
        worker(args.transports[0], args.scenarios, args.trials, args.seed, lock,
               Path(args.worker))
        return
    blocks = []
    folder = Path(tempfile.mkdtemp(prefix="pam_peer_kill_blocks_"))  # kept: each block's JSON
    print(f"blocks in {folder}", flush=True)
    for round_ in range(args.rounds):
        for transport in args.transports:
            out = folder / f"{round_}-{transport}.json"
            print(f"round {round_ + 1}, {transport}: load average {load_average():.1f}",
                  flush=True)
            done = subprocess.run([sys.executable, __file__, "--worker", str(out),
                                   "--transports", transport, "--scenarios", *args.scenarios,
                                   "--trials", str(args.trials), "--seed",
                                   str(args.seed + round_), "--lock-memory", args.lock_memory])
            if done.returncode != 0 or not out.exists():
                print(f"  block failed (exit {done.returncode}); its figures are lost",
                      flush=True)
                continue
            blocks.append(json.loads(out.read_text()))
            print(f"  done in {blocks[-1]['minutes']:.1f} min, load average "
                  f"{load_average():.1f}", flush=True)
            if args.json:
                Path(args.json).write_text(json.dumps(blocks, indent=1))
    for transport in args.transports:
        for scenario in args.scenarios:
            print("\n".join(summarise(blocks, transport, scenario)), flush=True)


if __name__ == "__main__":
    main()
