"""A wall-clock plant's physics in a process of its own, away from DDS (no ROS here).

In ``clock.mode: wall`` the plant's time is the wall clock: a tick that runs late is
applied late, and a plant that stands still for a second skips time. The node's own
thread cannot promise that. A publish may block it for whole seconds (Fast DDS's
shared-memory transport checks a dead or SIGSTOPped reader's health inside the write:
docs/reliability.md), and a thread of the same process would not help, because rclpy's
``publish`` holds the GIL while it blocks. So the ``pam_plant`` node runs the tick loop
(the ticks, the command timeout, the clock) in this child process, which talks no DDS,
and exchanges commands and samples with it through two pipes: the split a real arm's
controller makes between its real-time loop and its realtime publisher. When the node
stalls, only what it publishes is late; the physics, its stamps and its timeouts are not.

Parent side: :class:`PhysicsProcess`. Child side: ``python -m pam_hybrid_sim.physics_process
<fd_in> <fd_out>``, which takes a pickled :class:`Plant` first, then requests
(:data:`COMMANDS`, :data:`REJECT`, :data:`RESET`, :data:`RECONFIGURE`, :data:`LOCK_MEMORY`,
:data:`STOP`), and
sends a :class:`Batch` after each tick (merged while the node does not read). It exits when
told to, or when its input pipe closes (the node died).
"""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, Pipe
from typing import Any

from pam_hybrid_control import realtime
from pam_hybrid_control.model.arm import ArmModel
from pam_hybrid_sim.plant import NS_PER_S, Plant, PlantConfig, PlantStatus, Sample

__all__ = ["PhysicsProcess", "Batch", "PhysicsLoop", "PhysicsError", "NEXT_TICK",
           "MAX_BACKLOG_SAMPLES", "GIL_SWITCH_INTERVAL"]

# Requests, parent -> child: (COMMANDS, [(channel, stamp_ns | NEXT_TICK, value), ...]),
# (REJECT, reason, kind), (RESET, token), (RECONFIGURE, arm, config), (LOCK_MEMORY, bool),
# (STOP,).
COMMANDS, REJECT, RESET, RECONFIGURE, LOCK_MEMORY, STOP = (
    "commands", "reject", "reset", "reconfigure", "lock_memory", "stop")
PRESSURE_CHANNEL, TORQUE_CHANNEL = "pressure", "motor"
NEXT_TICK = None  # a command's stamp: the next tick's time (an unstamped command on the wire)
# The physics runs this far behind the wall clock [ns]: a tick is simulated once its end time
# plus this has come, so that a command that reached the node by the tick's end has reached
# the physics too (the node's executor and the pipe are the simulator's own hops, not the
# sender's lateness; on this 2-core machine they took 0.5 ms median, 2.6 ms at the 99th
# percentile, quiet). Samples are published that much later; their stamps do not change.
INTAKE_MARGIN_NS = 4_000_000
# Ticks per pass at most while catching up (requests are read between passes).
MAX_TICKS_PER_PASS = 50
# Samples kept for a node that does not read them (60 s at 250 Hz); older ones are dropped,
# counted in Batch.unsent_samples. The status and events are never dropped.
MAX_BACKLOG_SAMPLES = 15_000
READY_TIMEOUT = 60.0  # s for the child to import the model and start ticking
ANSWER_TIMEOUT = 5.0  # s for the child to answer a reset
STOP_TIMEOUT = 2.0  # s for the child to exit when told to
# s, how long a thread that wants the GIL waits for a busy one (Python's default is 5 ms,
# more than a tick). The node sets it too: its executor and its receiving thread take
# turns at every command and sample.
GIL_SWITCH_INTERVAL = 0.0005


class PhysicsError(RuntimeError):
    """The physics process did not start, did not answer, or died."""


@dataclass
class Batch:
    """What the physics process reports after a tick (or several, merged)."""

    samples: list[Sample]  # the new samples, in stamp order
    status: PlantStatus  # the plant after them
    events: list[str] = field(default_factory=list)  # Plant.pop_events() and the loop's own
    rejections: list[tuple[str, float, str]] = field(default_factory=list)  # (channel, value, why)
    max_tick_lag_ns: int = 0  # worst lateness of a tick since the last reset [ns, wall]
    unsent_samples: int = 0  # samples dropped so far because the node did not read them
    reset_answers: list[tuple[int, str]] = field(default_factory=list)  # (token, message)

    def merge(self, later: Batch) -> None:
        """Append ``later`` (the newer status and figures win)."""
        self.samples += later.samples
        self.events += later.events
        self.rejections += later.rejections
        self.reset_answers += later.reset_answers
        self.status, self.max_tick_lag_ns = later.status, later.max_tick_lag_ns
        self.unsent_samples = later.unsent_samples


def wall_ns() -> int:
    """The wall clock [ns, system time]."""
    return time.time_ns()


def physics_now_ns() -> int:
    """The physics' clock [ns]: the wall clock less :data:`INTAKE_MARGIN_NS`."""
    return time.time_ns() - INTAKE_MARGIN_NS


# --------------------------------------------------------------------------- child


def warm_up(plant: Plant) -> None:
    """Tick a copy of ``plant`` once, so that its kernels are loaded before its clock starts.

    A fresh process loads the numba kernels of a tick on its first call: 0.3-0.45 s on a
    quiet machine, over a second beside CPU burners, which the loop would otherwise count
    as a stall of its first tick (a clock jump)."""
    copy.deepcopy(plant).tick()


class PhysicsLoop:
    """The wall-clock tick loop of one :class:`Plant` (the child's main thread).

    Each tick is due once its end time has come on ``now_ns`` (the wall clock less
    :data:`INTAKE_MARGIN_NS`); the requests that came before it are applied first. A loop
    that falls more than a second behind skips the lost time (:meth:`Plant.skip_if_stalled`,
    a clock jump)."""

    def __init__(self, plant: Plant, inbox: Connection, send: Callable[[Batch], None],
                 now_ns: Callable[[], int] = physics_now_ns) -> None:
        self.plant = plant
        self._inbox = inbox
        self._send = send
        self._now_ns = now_ns
        self._events: list[str] = []
        self._rejections: list[tuple[str, float, str]] = []
        self._answers: list[tuple[int, str]] = []
        self._max_lag_ns = 0
        self._stopped = False

    def run(self) -> None:
        """Tick until told to stop or the input pipe closes."""
        plant = self.plant
        warm_up(plant)
        plant.reanchor(self._now_ns(), jump=False)
        self._report([])
        while not self._stopped:
            # Requests wait in the pipe until the tick is due: a command applies at its stamp
            # anyway, and one wake-up per tick costs a busy machine less than one per command.
            due_ns = plant.time_ns + plant.config.period_ns
            wait_s = (due_ns - self._now_ns()) / NS_PER_S
            if wait_s > 0:
                time.sleep(wait_s)
            self._take_requests()
            if not self._stopped:
                self._tick_until(self._now_ns())

    def _tick_until(self, now_ns: int) -> None:
        plant = self.plant
        lag_ns = now_ns - plant.time_ns
        self._max_lag_ns = max(self._max_lag_ns, lag_ns - plant.config.period_ns)
        if plant.skip_if_stalled(now_ns):
            self._events.append(f"plant fell {lag_ns / NS_PER_S:.2f} s behind the clock; "
                                "re-anchoring its time")
        samples = plant.advance_to(now_ns, MAX_TICKS_PER_PASS, before_tick=self._take_requests)
        if samples or self._events or self._rejections:
            self._report(samples)

    def _report(self, samples: list[Sample]) -> None:
        batch = Batch(samples, self.plant.status(), self._events + self.plant.pop_events(),
                      self._rejections, self._max_lag_ns, reset_answers=self._answers)
        self._events, self._rejections, self._answers = [], [], []
        self._send(batch)

    def _take_requests(self) -> None:
        """Apply every request already in the pipe (EOF: the node is gone, stop)."""
        try:
            while not self._stopped and self._inbox.poll(0):
                self.handle(self._inbox.recv())
        except (EOFError, OSError):
            self._stopped = True

    def handle(self, request: tuple) -> None:
        """Apply one request to the plant."""
        kind, *args = request
        plant = self.plant
        if kind == COMMANDS:
            for channel, stamp_ns, value in args[0]:
                stamp_ns = plant.next_tick_ns if stamp_ns is NEXT_TICK else stamp_ns
                apply = (plant.command_pressure if channel == PRESSURE_CHANNEL
                         else plant.command_torque)
                if not apply(None, value, stamp_ns=stamp_ns):
                    self._rejections.append((channel, value, plant.last_rejection))
        elif kind == REJECT:
            plant.reject(*args)
        elif kind == RESET:
            self._answers.append((args[0], self._reset()))
            self._report([])
        elif kind == RECONFIGURE:
            arm, config = args
            plant.reconfigure(arm, config, now_ns=self._now_ns())
        elif kind == LOCK_MEMORY:
            problem = realtime.lock_memory() if args[0] else realtime.unlock_memory()
            if problem:
                self._events.append(f"physics process: lock_memory: {problem}; page faults "
                                    "may pause the physics")
        elif kind == STOP:
            self._stopped = True
        else:
            raise ValueError(f"unknown physics request {kind!r}")

    def _reset(self) -> str:
        # The plant clock stays on its grid, locked to the wall clock: stamps keep advancing
        # by exactly dt across a reset.
        plant = self.plant
        plant.reset()
        self._max_lag_ns = 0
        return plant.reset_summary()


class BatchSender:
    """The child's sending thread: a node that does not read (blocked inside DDS, stopped)
    must not stop the physics, so batches wait here, merged, and go out when the pipe takes
    them; beyond :data:`MAX_BACKLOG_SAMPLES` the oldest samples are dropped (counted)."""

    def __init__(self, outbox: Connection) -> None:
        self._outbox = outbox
        self._pending: deque[Batch] = deque()
        self._queued_samples = 0
        self._dropped = 0
        self._ready = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="physics-sender", daemon=True)
        self._thread.start()

    def send(self, batch: Batch) -> None:
        with self._ready:
            self._pending.append(batch)
            self._queued_samples += len(batch.samples)
            for older in self._pending:  # oldest first
                excess = self._queued_samples - MAX_BACKLOG_SAMPLES
                if excess <= 0:
                    break
                drop = min(len(older.samples), excess)
                del older.samples[:drop]
                self._queued_samples -= drop
                self._dropped += drop
            self._ready.notify()

    def _run(self) -> None:
        while True:
            with self._ready:
                while not self._pending:
                    self._ready.wait()
                batch = self._pending.popleft()
                while self._pending:
                    batch.merge(self._pending.popleft())
                self._queued_samples = 0
                batch.unsent_samples = self._dropped
            try:
                self._outbox.send(batch)
            except OSError:
                return  # the node is gone; the loop sees its pipe close and stops


def child_main(argv: list[str]) -> None:
    """``python -m pam_hybrid_sim.physics_process <fd_in> <fd_out>``."""
    realtime.die_with_parent(signal.SIGKILL)  # the node's process died: so does this one
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)  # the sending thread hands back at once
    # A Ctrl-C, or a SIGTERM to the process group (timeout, a launcher), reaches this process
    # too: the node handles it and then stops this one, which runs until told to (or until
    # the node is gone: its pipe closes, or the kernel's death signal above).
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    inbox, outbox = Connection(int(argv[0]), writable=False), Connection(int(argv[1]),
                                                                          readable=False)
    try:
        plant = inbox.recv()
    except EOFError:
        return
    PhysicsLoop(plant, inbox, BatchSender(outbox).send).run()


# -------------------------------------------------------------------------- parent


class PhysicsProcess:
    """The node's handle on the physics process: requests out, batches in.

    ``on_batch(batch)`` runs in a receiving thread of this process for every batch;
    ``on_exit(code)`` runs there once if the child exits without being told to.
    """

    def __init__(self, plant: Plant, on_batch: Callable[[Batch], None],
                 on_exit: Callable[[int | None], None]) -> None:
        child_in, self._requests = Pipe(duplex=False)
        self._batches, child_out = Pipe(duplex=False)
        fds = (child_in.fileno(), child_out.fileno())
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "pam_hybrid_sim.physics_process", *map(str, fds)],
            pass_fds=fds)
        child_in.close()
        child_out.close()
        self._on_batch, self._on_exit = on_batch, on_exit
        self._lock = threading.Lock()  # requests come from the executor and from close()
        self._answers: dict[int, str] = {}
        self._answered = threading.Condition()
        self._next_token = 0
        self._closing = False
        self._send(plant)
        first = self._first_batch()
        self.status, self.max_tick_lag_ns, self.unsent_samples = first.status, 0, 0
        self._thread = threading.Thread(target=self._receive, name="physics-receiver",
                                        daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int:
        return self._proc.pid

    def commands(self, commands: list[tuple[str, int | None, float]]) -> None:
        """Queue commands ``(channel, stamp_ns, value)`` [MPa or N m] (stamp NEXT_TICK: the
        next tick)."""
        self._send((COMMANDS, commands))

    def reject(self, reason: str, kind: str) -> None:
        """Count a command the node dropped before it reached the plant."""
        self._send((REJECT, reason, kind))

    def reconfigure(self, arm: ArmModel, config: PlantConfig) -> None:
        self._send((RECONFIGURE, arm, config))

    def lock_memory(self, lock: bool) -> None:
        """Lock the child's memory in RAM (mlockall), or unlock it; a refusal comes back
        as an event."""
        self._send((LOCK_MEMORY, bool(lock)))

    def reset(self) -> str:
        """Reset the plant (Plant.reset, max tick lag cleared); its answer. PhysicsError if
        the child does not answer in ANSWER_TIMEOUT."""
        with self._answered:
            token = self._next_token
            self._next_token += 1
        self._send((RESET, token))
        with self._answered:
            if not self._answered.wait_for(lambda: token in self._answers, ANSWER_TIMEOUT):
                raise PhysicsError(f"the physics process did not answer a reset in "
                                   f"{ANSWER_TIMEOUT:g} s")
            return self._answers.pop(token)

    def close(self) -> int | None:
        """Stop the child (killed if it does not stop in STOP_TIMEOUT); its exit code."""
        self._closing = True
        try:
            self._send((STOP,))
        except PhysicsError:
            pass
        try:
            code = self._proc.wait(STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            code = self._proc.wait()
        self._thread.join(STOP_TIMEOUT)  # no batch is handled once the node goes on
        self._requests.close()
        return code

    def _send(self, request: Any) -> None:
        try:
            with self._lock:
                self._requests.send(request)
        except (OSError, ValueError) as err:
            raise PhysicsError(f"the physics process is gone: {err}") from err

    def _first_batch(self) -> Batch:
        if not self._batches.poll(READY_TIMEOUT):
            self._proc.kill()
            raise PhysicsError(f"the physics process did not start in {READY_TIMEOUT:g} s")
        try:
            return self._batches.recv()
        except EOFError:
            raise PhysicsError(f"the physics process exited at start-up (code "
                               f"{self._proc.wait()})") from None

    def _receive(self) -> None:
        while True:
            try:
                batch = self._batches.recv()
            except (EOFError, OSError):
                break
            self.status, self.max_tick_lag_ns = batch.status, batch.max_tick_lag_ns
            self.unsent_samples = batch.unsent_samples
            if batch.reset_answers:
                with self._answered:
                    self._answers.update(batch.reset_answers)
                    self._answered.notify_all()
            if not self._closing:  # the node may be tearing down its publishers
                self._on_batch(batch)
        if not self._closing:
            self._on_exit(self._proc.wait())


if __name__ == "__main__":
    # Through the module's own name: what it sends must unpickle as its classes, not as
    # ``__main__``'s.
    from pam_hybrid_sim import physics_process

    physics_process.child_main(sys.argv[1:])
    os._exit(0)  # the sender thread may be blocked on a full pipe to a dead node
