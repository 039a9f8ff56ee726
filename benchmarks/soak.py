#!/usr/bin/env python3
"""Endurance and fault soak (``make soak``): the long runs of test/reliability/.

Starts the plant, planner and monitor as real processes on a ROS domain of its own and runs
every reliability scenario of docs/reliability.md (the functions of pam_hybrid_testing) many
times: 1000+ random parameter changes per node, every class of bad params file on every
executable, a 10 s flood of bad commands at 1 kHz, unreachable targets, 20 planner kills
mid-throw, plant restarts and resets, an arm that leaves its plan, monitor SIGTERM/SIGINT/SIGKILL
mid-throw, unusable record folders (a real full disk when it may mount a tmpfs), 50 concurrent
throw requests, and 100 consecutive throws alternating the cost modes. Minutes, not hours
(about 20 on a quiet 2-core machine). The plant runs in ``clock.mode: wall``, as in
test/reliability/ (pam_hybrid_testing.scenarios.real_time_cluster): the scenarios measure
real-time behaviour (timeouts, kills, pauses, a flood at wall pace). During the planner kills
the plant's physics process and its node's main thread are watched from outside
(pam_hybrid_testing.stalls): a planner's death or restart that puts the physics to sleep for
100 ms or more fails the trial (the node's stalls are reported). ``--transport`` runs every
process on another Fast DDS transport (docs/reliability.md, "DDS transport").

Prints the figures of each scenario, then a table (scenario, trials, failures, worst
safe-state time, records lost) whose last line is
``soak: S scenarios, F failed, L records lost`` (F counts scenarios with a failed trial);
exits 1 when F or L is not 0. ``--json PATH`` writes every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # pam_hybrid_testing is not installed

from pam_hybrid_testing import ros_harness, scenarios  # noqa: E402
from pam_hybrid_testing.cluster import MODULES, PERIOD, WATCHED_TOPICS  # noqa: E402
from pam_hybrid_testing.parameter_fuzz import fuzz_parameters  # noqa: E402
from pam_hybrid_testing.params_files import bad_file_cases, params_file_errors  # noqa: E402
from pam_hybrid_testing.records import finished_records  # noqa: E402
from pam_hybrid_testing.stalls import StallWatch  # noqa: E402

# A planner's SIGKILL may not put the plant's physics to sleep for this long (it ticks every
# 4 ms; Fast DDS's shared-memory health check held the node's thread for 333 ms and 1-3 s,
# which stopped the physics until it ran in a process of its own).
PLANT_PAUSE_MS = 100.0


@dataclass
class Row:
    """One scenario's line of the table."""

    scenario: str
    trials: int = 0
    failures: int = 0
    worst_safe_ticks: float | None = None
    records_lost: int | None = None
    figures: list[dict[str, Any]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    load: tuple[float, float] = (0.0, 0.0)  # 1-min load average at the start and the end

    def lost(self, n: int) -> None:
        self.records_lost = (self.records_lost or 0) + n


class Soak:
    def __init__(self, work: Path, client: Any, quick: bool) -> None:
        self.work = work
        self.client = client
        self.quick = quick
        self.cluster = scenarios.real_time_cluster(work / "logs", work / "runs")
        self.rows: list[Row] = []

    def scale(self, full: int, quick: int) -> int:
        return quick if self.quick else full

    def trial(self, row: Row, run: Callable[[], dict[str, Any]]) -> dict[str, Any] | None:
        """One trial: its figures, or None after a failure (counted, nodes healed)."""
        row.trials += 1
        try:
            figures = run()
        except AssertionError as err:
            row.failures += 1
            row.errors.append(str(err)[:3000] if str(err) else repr(err))
            self.cluster.heal(self.client)
            return None
        except Exception as err:  # noqa: BLE001 - a broken scenario is a failed trial too
            row.failures += 1
            row.errors.append(f"{type(err).__name__}: {err}"[:300])
            traceback.print_exc()
            self.cluster.heal(self.client)
            return None
        row.figures.append(figures)
        return figures

    def scenario(self, name: str, body: Callable[[Row], None]) -> None:
        row = Row(name)
        self.rows.append(row)
        started = time.monotonic()
        load = os.getloadavg()[0]
        print(f"\n== {name} (load average {load:.1f})", flush=True)
        try:
            body(row)
        except Exception as err:  # noqa: BLE001 - a scenario that breaks fails; the soak goes on
            row.failures += 1
            row.errors.append(f"{type(err).__name__}: {err}"[:3000])
            traceback.print_exc()
            self.cluster.heal(self.client)
        row.load = (load, os.getloadavg()[0])
        for figures in row.figures[-3:]:
            print("   ", json.dumps(figures, default=str)[:600], flush=True)
        for error in row.errors[:5]:
            print("   FAILED:", error.splitlines()[0][:300], flush=True)
        print(f"   {row.trials} trials, {row.failures} failed, "
              f"{time.monotonic() - started:.0f} s", flush=True)

    # ----------------------------------------------------------------- scenarios

    def fuzz(self, name: str) -> Callable[[Row], None]:
        def body(row: Row) -> None:
            result = fuzz_parameters(self.client, self.cluster, name, self.scale(1000, 100))
            failures = result.pop("failures")
            row.trials, row.failures = result["examples"], len(failures)
            row.errors += failures
            row.figures.append(result)
        return body

    def params_files(self, row: Row) -> None:
        cases = [(name, label, text, needle) for name in MODULES
                 for label, text, needle in bad_file_cases(name)]
        results = params_file_errors(self.work / "bad_params", cases)
        for result in results:
            row.trials += 1
            if not result["ok"]:
                row.failures += 1
                row.errors.append(f"{result['node']} / {result['case']}: {result['why']}: "
                                  f"{result.get('line')}")
        row.figures.append({f"{r['node']} / {r['case']}": r["line"] for r in results})

    def flood(self, row: Row) -> None:
        seconds = self.scale(10, 2)
        self.trial(row, lambda: scenarios.command_flood(self.client, self.cluster, seconds))

    def unreachable(self, row: Row) -> None:
        for overrides, mode in (({"task.via_theta_dot": 30.0}, "pressure"),
                                ({"task.via_theta_dot": 30.0}, "torque"),
                                ({"task.final_theta": 3.0}, "pressure"),
                                ({"task.via_time": 0.04}, "pressure")):
            self.trial(row, lambda o=overrides, m=mode: scenarios.unreachable_target(
                self.client, self.cluster, o, m))

    def planner_kills(self, row: Row) -> None:
        n = self.scale(20, 3)
        row.records_lost = 0
        for k in range(n):
            into = 0.2 + 2.6 * k / max(1, n - 1)  # spread over the throw
            figures = self.trial(row, lambda t=into, m=("pressure", "torque")[k % 2], i=k:
                                 self.planner_kill_unpaused(t, m, i))
            if figures is None:
                continue
            row.worst_safe_ticks = max(row.worst_safe_ticks or 0.0, figures["safe_ticks"])
            if not figures.get("record"):
                row.lost(1)

    def planner_kill_unpaused(self, into: float, mode: str, k: int) -> dict[str, Any]:
        """:func:`scenarios.planner_kill_trial`, with the plant's main thread watched from
        outside (pam_hybrid_testing.stalls): neither the planner's death nor the new
        planner's start may pause it. A stall in which it waited for a CPU is the machine's
        and only reported; one in which it slept (blocked inside the process) for 100 ms or
        more fails the trial."""
        plant = self.cluster.procs["plant"]
        assert plant.proc is not None
        pids = {"physics": plant.child_pid(), "plant node": plant.proc.pid}
        with StallWatch(pids, self.work / f"plant_stalls_{k}.jsonl") as watch:
            figures = scenarios.planner_kill_trial(self.client, self.cluster, into, mode)
            stalls = watch.stalls()
        for name in pids:
            longest = max((s for s in stalls if s.name == name), key=lambda s: s.ms,
                          default=None)
            figures[f"{name.replace(' ', '_')}_longest_stall"] = (
                longest.describe() if longest else "none >= 30 ms")
        # The node's thread may block inside DDS (it only delays what it publishes); the
        # physics may not. (With no command coming, the node's thread waits up to run_node's
        # 0.1 s spin timeout at a time: its "stalls" of ~100 ms after a kill are that.)
        paused = [s for s in stalls if s.name == "physics" and s.kind == "blocked"
                  and s.ms >= PLANT_PAUSE_MS]
        assert not paused, "the planner's SIGKILL and restart paused the plant's physics: " + \
            "; ".join(s.describe() for s in paused)
        return figures

    def plant_restarts(self, row: Row) -> None:
        row.records_lost = 0
        for k in range(self.scale(5, 2)):
            sig = (signal.SIGKILL, signal.SIGTERM)[k % 2]
            figures = self.trial(row, lambda s=sig, t=0.5 + 0.5 * k: scenarios.plant_restart_trial(
                self.client, self.cluster, t, s))
            if figures is not None and not figures.get("record"):
                row.lost(1)

    def plant_resets(self, row: Row) -> None:
        row.records_lost = 0
        for k in range(self.scale(5, 1)):
            figures = self.trial(row, lambda t=0.3 + 0.6 * k: scenarios.plant_reset_trial(
                self.client, self.cluster, t))
            if figures is not None and not figures.get("throw_id"):
                row.lost(1)

    def deviations(self, row: Row) -> None:
        for limit in (0.02, 0.1)[:self.scale(2, 1)]:
            self.trial(row, lambda x=limit: scenarios.deviation_trial(self.client, self.cluster, x))

    def planner_pauses(self, row: Row) -> None:
        for k in range(self.scale(6, 2)):
            # Alternately before the first command and mid-throw, pauses of 0.5-1.0 s.
            into = None if k % 2 == 0 else 0.4 + 0.4 * k
            self.trial(row, lambda t=into, p=0.5 + 0.1 * k: scenarios.planner_pause_trial(
                self.client, self.cluster, t, p))

    def monitor_stops(self, sig: int) -> Callable[[Row], None]:
        def body(row: Row) -> None:
            row.records_lost = 0
            for k in range(self.scale(3, 1)):
                before = len(finished_records(self.cluster.record_dir))
                figures = self.trial(row, lambda t=0.6 + 0.8 * k: scenarios.monitor_stop_trial(
                    self.client, self.cluster, sig, t))
                # More than one new record: a record of an earlier (failed) trial came late.
                if figures is not None and figures["records"] < before + 1:
                    row.lost(before + 1 - figures["records"])
        return body

    def record_dirs(self, row: Row) -> None:
        self.trial(row, lambda: scenarios.unusable_record_dir(
            self.client, self.cluster, "not a folder", self.work / "unwritable"))
        self.trial(row, lambda: scenarios.unusable_record_dir(
            self.client, self.cluster, "file size limit", self.work / "fsize"))
        disk = self.work / "tiny_disk"
        disk.mkdir(exist_ok=True)
        mounted = os.geteuid() == 0 and subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)],
            capture_output=True).returncode == 0
        if not mounted:
            row.figures.append({"how": "full disk", "skipped": "cannot mount a tmpfs here"})
            return
        try:
            self.trial(row, lambda: scenarios.unusable_record_dir(
                self.client, self.cluster, "full disk", disk))
        finally:
            subprocess.run(["umount", str(disk)], capture_output=True)

    def spam(self, row: Row) -> None:
        for _ in range(self.scale(3, 1)):
            def run() -> dict[str, Any]:
                figures = scenarios.service_spam(self.client, self.cluster)
                assert figures["succeeded"] == 1, f"{figures['succeeded']} throws ran"
                assert figures["busy"] == figures["answered"] - 1, figures
                assert figures.get("answers_after"), f"no answer after the spam: {figures}"
                assert figures["unanswered"] == 0, (
                    f"{figures['unanswered']} of {figures['callers']} calls never answered")
                return figures
            self.trial(row, run)

    def endurance(self, row: Row) -> None:
        n = self.scale(100, 6)

        def progress(done: int, total: int, failures: list[str]) -> None:
            if done % 10 == 0 or done == total:
                print(f"    {done}/{total} throws, {len(failures)} failed", flush=True)

        result = scenarios.endurance(self.client, self.cluster, n, progress)
        row.trials, row.failures = n, len(result["failures"])
        row.errors += result["failures"]
        row.records_lost = result["lost"]
        # Memory flat: after the first two throws (kernels, plotting loaded), no node may
        # grow by more than 20 % + 20 MB over the rest.
        for name, warm in result["rss_kb_warm"].items():
            end = result["rss_kb_end"][name]
            if end > warm * 1.2 + 20_000:
                row.failures += 1
                row.errors.append(f"{name} RSS grew from {warm} kB to {end} kB")
        row.figures.append(result)

    # ------------------------------------------------------------------- driver

    def run(self, only: list[str] | None) -> None:
        plan = [
            ("parameter fuzz: plant", self.fuzz("plant")),
            ("parameter fuzz: planner", self.fuzz("planner")),
            ("bad params files (3 executables)", self.params_files),
            ("bad commands at 1 kHz", self.flood),
            ("unreachable targets", self.unreachable),
            ("planner SIGKILL mid-throw", self.planner_kills),
            ("plant restarted mid-throw", self.plant_restarts),
            ("plant reset mid-throw", self.plant_resets),
            ("arm leaves the plan", self.deviations),
            ("planner paused (SIGSTOP)", self.planner_pauses),
            ("monitor SIGTERM mid-throw", self.monitor_stops(signal.SIGTERM)),
            ("monitor SIGINT mid-throw", self.monitor_stops(signal.SIGINT)),
            ("monitor SIGKILL mid-throw", self.monitor_stops(signal.SIGKILL)),
            ("unusable record folder", self.record_dirs),
            ("50 concurrent plan_throw calls", self.spam),
            ("100 throws, alternating modes", self.endurance),
        ]
        self.cluster.start()
        try:
            for topic in WATCHED_TOPICS:
                self.client.subscribe(topic)
            self.cluster.wait_ready(self.client)
            for name, body in plan:
                if only and not any(word.lower() in name.lower() for word in only):
                    continue
                self.cluster.heal(self.client)
                self.scenario(name, body)
        finally:
            codes = self.cluster.stop_all()
            print(f"\nnodes stopped: {codes}", flush=True)
            settle = self.cluster.settle_s
            print(f"the planner heard a restarted node {len(settle)} times only after a retry; "
                  f"longest wait {max(settle, default=0.0):.1f} s", flush=True)

    def table(self) -> tuple[str, int, int]:
        lines = [f"{'scenario':36} {'trials':>7} {'failures':>9} {'worst safe state':>20} "
                 f"{'records lost':>13}"]
        for row in self.rows:
            ticks = row.worst_safe_ticks
            worst = "-" if ticks is None else \
                f"{ticks:.0f} ticks ({ticks * PERIOD * 1e3:.0f} ms)"
            lost = "-" if row.records_lost is None else str(row.records_lost)
            lines.append(f"{row.scenario:36} {row.trials:>7} {row.failures:>9} {worst:>20} "
                         f"{lost:>13}")
        failed = sum(1 for row in self.rows if row.failures)
        lost = sum(row.records_lost or 0 for row in self.rows)
        lines.append(f"soak: {len(self.rows)} scenarios, {failed} failed, {lost} records lost")
        return "\n".join(lines), failed, lost


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="small counts (a smoke run of the soak itself, ~5 min)")
    parser.add_argument("--only", nargs="*", help="run the scenarios whose name contains a word")
    parser.add_argument("--json", help="write every scenario's figures to this file")
    parser.add_argument("--keep", action="store_true", help="keep the work folder (logs, runs)")
    parser.add_argument("--transport", choices=sorted(ros_harness.TRANSPORTS),
                        help="Fast DDS transport of every process (default: "
                        f"${ros_harness.TRANSPORT_VARIABLE}, else "
                        f"{ros_harness.DEFAULT_TRANSPORT}; docs/reliability.md)")
    args = parser.parse_args(argv)

    domain = ros_harness.configure_environment(args.transport)
    import rclpy

    rclpy.init()
    work = Path(tempfile.mkdtemp(prefix="pam_soak_"))
    print(f"soak: ROS_DOMAIN_ID={domain}, DDS transport {ros_harness.current_transport()}, "
          f"work folder {work}", flush=True)
    client = ros_harness.RosTestClient("pam_soak_client")
    soak = Soak(work, client, args.quick)
    started = time.monotonic()
    try:
        soak.run(args.only)
    except KeyboardInterrupt:
        print("soak: interrupted", flush=True)
    finally:
        client.destroy()
        rclpy.try_shutdown()
    table, failed, lost = soak.table()
    if args.json:
        Path(args.json).write_text(json.dumps(
            [{"scenario": r.scenario, "trials": r.trials, "failures": r.failures,
              "worst_safe_ticks": r.worst_safe_ticks, "records_lost": r.records_lost,
              "load_average": r.load, "errors": r.errors, "figures": r.figures}
             for r in soak.rows],
            indent=2, default=str))
    if args.keep or failed or lost:
        print(f"\nlogs and records kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\ntotal {(time.monotonic() - started) / 60:.1f} min\n")
    print(table, flush=True)
    return 1 if failed or lost else 0


if __name__ == "__main__":
    sys.exit(main())
