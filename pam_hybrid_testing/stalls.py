"""Main-thread stalls of other processes, seen from outside (no code in the watched nodes).

A node's main thread runs its executor: the plant's wakes at least every tick (4 ms), a
streaming planner's at every command. :class:`StallWatch` runs a sampler process
(``python -m pam_hybrid_testing.stalls``) that reads ``/proc/<pid>/task/<pid>/schedstat`` of
each watched process every ``period`` s (the thread's time on the CPU, its time runnable
but waiting for a CPU, and how often it was switched in). A stall is a stretch in which the
thread was never switched in; it is reported with how much of it the thread spent running
(one long callback), runnable (starved by the machine) or asleep (blocked: a lock, a wait),
and with the sampler's own longest gap in it (a sampler that paused too means the whole
machine did, and the stall's length is only known to that gap). Once a stall passes
``probe_after`` the sampler also notes where the process's threads are: the main thread's
system call and kernel wait, and every thread asleep in ``nanosleep`` (Fast DDS names its
threads: ``dds.ev.0`` its event thread, ``dds.shm.*`` / ``dds.udp.*`` its receivers).

Resolution: one sampling period (2 ms) plus the sampler's own gaps. The sampler asks for a
real-time priority (SCHED_FIFO; it sleeps between samples, ~2 % of a core) so that a busy
machine does not pause it; without the privilege it runs as it is, and its gaps say so.
CLOCK_MONOTONIC, so stalls line up with ``time.monotonic()`` of any process on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

REPO = Path(__file__).resolve().parent.parent
PERIOD = 0.002  # s between samples
MIN_STALL = 0.03  # s: shorter stretches without a switch-in are not reported
PROBE_AFTER = 0.1  # s into a stall: note where the threads are
START_TIMEOUT = 30.0  # s for the sampler to start watching
# x86-64 system call numbers of the waits a thread may be found in
SYSCALLS = {"0": "read", "7": "poll", "35": "nanosleep", "45": "recvfrom", "47": "recvmsg",
            "202": "futex", "230": "clock_nanosleep", "232": "epoll_wait", "271": "ppoll",
            "281": "epoll_pwait"}
SLEEPS = {"nanosleep", "clock_nanosleep"}


@dataclass(frozen=True)
class Stall:
    """One stretch [start, end] (monotonic s) in which ``name``'s main thread never ran anew."""

    name: str
    start: float
    end: float
    running_ms: float  # on the CPU during the stall (one long callback)
    runnable_ms: float  # waiting for a CPU (the machine was busy)
    sampler_gap_ms: float  # the sampler's own longest gap inside the stall
    main_wait: str = ""  # the main thread's system call / kernel wait PROBE_AFTER into it
    sleepers: tuple[str, ...] = ()  # threads then asleep in nanosleep

    @property
    def ms(self) -> float:
        return (self.end - self.start) * 1e3

    @property
    def asleep_ms(self) -> float:
        """Neither running nor waiting for a CPU: blocked on something."""
        return max(0.0, self.ms - self.running_ms - self.runnable_ms)

    @property
    def cause(self) -> str:
        """What the thread did for most of the stall: asleep, running or runnable."""
        parts = {"asleep": self.asleep_ms, "running": self.running_ms,
                 "runnable": self.runnable_ms}
        return max(parts, key=parts.__getitem__)

    @property
    def kind(self) -> str:
        """``blocked``: asleep inside the process while the sampler ran (a lock or a wait of
        its own, e.g. inside DDS); ``starved``: waiting for a CPU, or the sampler paused too
        (the machine); ``busy``: on the CPU, one long callback."""
        if self.cause == "runnable" or self.sampler_gap_ms >= 0.5 * self.ms:
            return "starved"
        return "blocked" if self.cause == "asleep" else "busy"

    def describe(self) -> str:
        """One line: how long, what kind, where the threads were."""
        return (f"{self.name} {self.ms:.0f} ms {self.kind} ({self.cause}, sampler gap "
                f"{self.sampler_gap_ms:.0f} ms; main thread in {self.main_wait or '?'}; asleep "
                f"in nanosleep: {', '.join(self.sleepers) or '-'})")

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "start": self.start, "end": self.end, "ms": round(self.ms, 1),
                "cause": self.cause, "asleep_ms": round(self.asleep_ms, 1),
                "running_ms": round(self.running_ms, 1),
                "runnable_ms": round(self.runnable_ms, 1),
                "sampler_gap_ms": round(self.sampler_gap_ms, 1), "main_wait": self.main_wait,
                "sleepers": list(self.sleepers)}

    @classmethod
    def from_dict(cls, row: dict[str, Any]) -> Stall:
        return cls(row["name"], row["start"], row["end"], row["running_ms"], row["runnable_ms"],
                   row["sampler_gap_ms"], row.get("main_wait", ""),
                   tuple(row.get("sleepers", ())))


def _read_schedstat(fd: int) -> tuple[int, int, int] | None:
    """(ns on the CPU, ns runnable waiting, times switched in), or None once the thread is gone."""
    try:
        fields = os.pread(fd, 128, 0).split()
        return int(fields[0]), int(fields[1]), int(fields[2])
    except (OSError, IndexError, ValueError):
        return None


def _thread_wait(task: Path) -> tuple[str, str]:
    """(thread name, "system call/kernel wait") of one thread; "running" if on a CPU."""
    try:
        name = (task / "comm").read_text().strip()
        call = (task / "syscall").read_text().split()[0]
        wchan = (task / "wchan").read_text().strip()
    except (OSError, IndexError):
        return "?", "gone"
    if call == "running":
        return name, "running"
    return name, f"{SYSCALLS.get(call, call)}/{wchan}"


def probe(pid: int) -> tuple[str, tuple[str, ...]]:
    """Where a process's threads are: the main thread's wait and the names of the threads
    asleep in nanosleep."""
    tasks = Path(f"/proc/{pid}/task")
    main_wait = _thread_wait(tasks / str(pid))[1]
    sleepers = []
    try:
        for task in sorted(tasks.iterdir()):
            name, wait = _thread_wait(task)
            if wait.split("/")[0] in SLEEPS:
                sleepers.append(name)
    except OSError:
        pass
    return main_wait, tuple(sleepers)


def sample(targets: dict[str, int], out: IO[str], period: float = PERIOD,
           min_stall: float = MIN_STALL, probe_after: float = PROBE_AFTER) -> None:
    """Sample the main threads of ``targets`` (name -> pid) until SIGTERM or all are gone;
    each stall of at least ``min_stall`` s becomes one JSON line on ``out``."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (OSError, AttributeError):
        pass  # no privilege: the sampler's gaps in each stall show what it missed
    fds = {name: os.open(f"/proc/{pid}/task/{pid}/schedstat", os.O_RDONLY)
           for name, pid in targets.items()}
    print("watching", flush=True)  # StallWatch waits for this line
    # Per target: (time of the sample that saw the latest switch-in, its schedstat,
    # the sampler's longest gap since).
    last: dict[str, tuple[float, tuple[int, int, int], float]] = {}
    probed: dict[str, tuple[str, tuple[str, ...]]] = {}  # targets probed in this stall
    previous = time.monotonic()
    while fds and not stop:
        now = time.monotonic()
        gap = now - previous
        previous = now
        for name, fd in list(fds.items()):
            stat = _read_schedstat(fd)
            if stat is None:
                os.close(fds.pop(name))
                continue
            if name not in last:
                last[name] = (now, stat, 0.0)
                continue
            since, old, worst_gap = last[name]
            worst_gap = max(worst_gap, gap)
            if stat[2] == old[2]:
                last[name] = (since, old, worst_gap)
                if now - since >= probe_after and name not in probed:
                    probed[name] = probe(targets[name])
                continue
            where = probed.pop(name, ("", ()))
            if now - since >= min_stall:
                stall = Stall(name, since, now, (stat[0] - old[0]) / 1e6,
                              (stat[1] - old[1]) / 1e6, worst_gap * 1e3, *where)
                out.write(json.dumps(stall.as_dict()) + "\n")
                out.flush()
            last[name] = (now, stat, 0.0)
        time.sleep(period)


class StallWatch:
    """The sampler as a subprocess for the life of a ``with`` block (watching once the block
    is entered); :meth:`stalls` reads what it found so far."""

    def __init__(self, targets: dict[str, int], path: Path, period: float = PERIOD,
                 min_stall: float = MIN_STALL) -> None:
        self.path = Path(path)
        self.cmd = [sys.executable, "-m", "pam_hybrid_testing.stalls", "--out", str(self.path),
                    "--period", str(period), "--min-stall", str(min_stall)]
        self.cmd += [f"{name}={pid}" for name, pid in targets.items()]
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> StallWatch:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [
            p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        self.proc = subprocess.Popen(self.cmd, env=env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], START_TIMEOUT)
        if not ready or self.proc.stdout.readline().strip() != "watching":
            self.proc.kill()
            raise RuntimeError(f"stall sampler did not start (exit {self.proc.wait(10)})")
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)

    def stalls(self) -> list[Stall]:
        """Every stall reported so far, in order of its end."""
        if not self.path.exists():
            return []
        return [Stall.from_dict(json.loads(line))
                for line in self.path.read_text().splitlines() if line.strip()]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="report main-thread stalls of processes")
    parser.add_argument("targets", nargs="+", help="NAME=PID")
    parser.add_argument("--out", required=True)
    parser.add_argument("--period", type=float, default=PERIOD)
    parser.add_argument("--min-stall", type=float, default=MIN_STALL)
    args = parser.parse_args(argv)
    targets = {}
    for item in args.targets:
        name, _, pid = item.partition("=")
        targets[name] = int(pid)
    with open(args.out, "a") as out:
        sample(targets, out, args.period, args.min_stall)


if __name__ == "__main__":
    main()
