"""The wall-mode plant's physics process (no ROS): a real child process, real pipes."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from multiprocessing.connection import Pipe

import pytest

from pam_hybrid_control.config import params as P
from pam_hybrid_sim import physics_process
from pam_hybrid_sim.physics_process import (
    NEXT_TICK,
    PRESSURE_CHANNEL,
    TORQUE_CHANNEL,
    Batch,
    BatchSender,
    PhysicsProcess,
    wall_ns,
)
from pam_hybrid_sim.plant import MALFORMED, NON_FINITE, Plant, Sample

WAIT = 30.0  # s at most for what the child is expected to report


class Received:
    """What the physics process reported, collected by its receiving thread."""

    def __init__(self) -> None:
        self.batches: list[Batch] = []
        self.exits: list[int | None] = []
        self.hold = threading.Event()  # clear: the receiving thread does not read on
        self.hold.set()
        self._changed = threading.Condition()

    def on_batch(self, batch: Batch) -> None:
        self.hold.wait()
        with self._changed:
            self.batches.append(batch)
            self._changed.notify_all()

    def on_exit(self, code: int | None) -> None:
        self.exits.append(code)

    def samples(self) -> list[Sample]:
        return [s for b in list(self.batches) for s in b.samples]

    def wait_for(self, predicate: Callable[[], bool], what: str) -> None:
        with self._changed:
            assert self._changed.wait_for(predicate, WAIT), f"timed out waiting for {what}"


@pytest.fixture
def physics() -> Iterator[tuple[PhysicsProcess, Received]]:
    received = Received()
    plant = Plant.from_params(P.load_params(), now_ns=wall_ns())
    proc = PhysicsProcess(plant, received.on_batch, received.on_exit)
    try:
        yield proc, received
    finally:
        received.hold.set()
        assert proc.close() == 0
        assert received.exits == []  # told to stop: not an unexpected exit


def test_it_ticks_on_the_wall_clock_and_applies_stamped_commands(physics) -> None:
    proc, received = physics
    period_ns = proc.status.config.period_ns
    at_ns = proc.status.time_ns + 25 * period_ns  # 0.1 s ahead
    proc.commands([(PRESSURE_CHANNEL, at_ns, 0.3), (TORQUE_CHANNEL, at_ns, 0.5)])
    received.wait_for(lambda: any(s.stamp_ns > at_ns for s in received.samples()),
                      "the samples after the commands' tick")
    samples = received.samples()
    stamps = [s.stamp_ns for s in samples]
    assert {b - a for a, b in zip(stamps, stamps[1:], strict=False)} == {period_ns}
    held = {s.stamp_ns: (s.p_ref, s.tau_m) for s in samples}
    assert held[at_ns - period_ns] == (0.0, 0.0) and held[at_ns] == (0.3, 0.5)
    assert abs(stamps[-1] - wall_ns()) < 1e9  # locked to the wall clock


def test_rejections_resets_and_reconfiguration_come_back(physics) -> None:
    proc, received = physics
    proc.commands([(PRESSURE_CHANNEL, NEXT_TICK, math.nan)])
    proc.reject("a malformed message", MALFORMED)
    received.wait_for(lambda: any(b.rejections for b in received.batches)
                      and received.batches[-1].status.counters["dropped_malformed"] == 1,
                      "the rejection")
    [(channel, value, why)] = [r for b in received.batches for r in b.rejections]
    assert channel == PRESSURE_CHANNEL and math.isnan(value) and "not finite" in why
    counters = received.batches[-1].status.counters
    assert counters[f"dropped_{NON_FINITE}"] == 1 and counters["rejected_commands"] == 2
    answer = proc.reset()
    assert answer.startswith("reset to theta=") and proc.status.counters["resets"] == 1
    # An unstamped command applies at the next tick.
    proc.commands([(TORQUE_CHANNEL, NEXT_TICK, 0.25)])
    received.wait_for(lambda: any(s.tau_m == 0.25 for s in received.samples()),
                      "the unstamped command applied")
    # A new period takes effect at once: the stamps step by it from then on.
    params = P.load_params()
    slower = P.apply_overrides(params, {"model.control_period": 0.008})
    plant = Plant.from_params(slower)
    before = len(received.samples())
    proc.reconfigure(plant.arm, plant.config)
    received.wait_for(lambda: proc.status.config.period_ns == 8_000_000
                      and len(received.samples()) >= before + 10, "ticks of the new period")
    stamps = [s.stamp_ns for s in received.samples()][-4:]
    assert {b - a for a, b in zip(stamps, stamps[1:], strict=False)} == {8_000_000}


def test_a_node_that_does_not_read_does_not_stop_the_physics(physics) -> None:
    """The receiving side blocked for 2 s (as a node blocked inside DDS): the physics goes on
    ticking on time, and everything it simulated arrives afterwards, on the tick grid."""
    proc, received = physics
    received.wait_for(lambda: received.samples(), "the first samples")
    received.hold.clear()
    time.sleep(2.0)  # the fault's length, not a wait for anything
    received.hold.set()
    now = wall_ns()
    received.wait_for(lambda: received.samples()[-1].stamp_ns >= now, "the samples of the stall")
    stamps = [s.stamp_ns for s in received.samples()]
    assert {b - a for a, b in zip(stamps, stamps[1:], strict=False)} == {
        proc.status.config.period_ns}
    assert proc.status.counters["clock_jumps"] == 0
    assert proc.max_tick_lag_ns < 1e9  # never as far behind as a clock jump


def test_the_first_tick_loads_its_kernels_before_the_clock_starts(monkeypatch) -> None:
    """A fresh child loads a tick's numba kernels on its first call (over 1 s beside CPU
    burners): that happens on a copy, before the loop's clock starts, so the first ticks
    are on time instead of a clock jump."""
    real_tick = Plant.tick
    first_call = threading.Event()

    def tick_slow_the_first_time(self: Plant) -> Sample:
        if not first_call.is_set():
            first_call.set()
            time.sleep(1.2)  # the length of a kernel load on a busy machine
        return real_tick(self)

    monkeypatch.setattr(Plant, "tick", tick_slow_the_first_time)
    plant = Plant.from_params(P.load_params(), now_ns=wall_ns())
    inbox, requests = Pipe(duplex=False)
    batches: list[Batch] = []
    changed = threading.Condition()

    def send(batch: Batch) -> None:
        with changed:
            batches.append(batch)
            changed.notify_all()

    loop = physics_process.PhysicsLoop(plant, inbox, send)
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    try:
        with changed:
            assert changed.wait_for(lambda: sum(len(b.samples) for b in batches) >= 10, WAIT)
    finally:
        requests.close()  # EOF: the loop stops
        thread.join(WAIT)
    stamps = [s.stamp_ns for b in batches for s in b.samples]
    assert first_call.is_set()
    assert batches[-1].status.counters["clock_jumps"] == 0
    assert {b - a for a, b in zip(stamps, stamps[1:], strict=False)} == {plant.config.period_ns}


def test_the_sender_merges_what_waits_and_drops_only_the_oldest_samples(monkeypatch) -> None:
    monkeypatch.setattr(physics_process, "MAX_BACKLOG_SAMPLES", 10)
    plant = Plant.from_params(P.load_params())
    reader, writer = Pipe(duplex=False)
    sender = BatchSender(writer)
    # The sending thread is free to send the first batch at once; later ones wait for it.
    for k in range(20):
        sample = plant.sample._replace(stamp_ns=k)
        sender.send(Batch([sample, sample._replace(stamp_ns=k + 1000)], plant.status(),
                          events=[f"event {k}"]))
    batches = []
    while sum(len(b.events) for b in batches) < 20:
        assert reader.poll(WAIT)
        batches.append(reader.recv())
    events = [e for b in batches for e in b.events]
    assert events == [f"event {k}" for k in range(20)]  # events are never dropped
    kept = sum(len(b.samples) for b in batches)
    assert batches[-1].unsent_samples == 40 - kept
    assert kept >= 10 and [s.stamp_ns for s in batches[-1].samples][-2:] == [19, 1019]
