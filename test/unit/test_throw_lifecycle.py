"""The monitor's throw lifecycle without ROS: opening, pre-roll, superseded and replayed
throws, every way a throw closes, and how bad messages and our own errors are counted.

Messages carry their label as bytes, so a record's content reads as a list of labels.
Times are s of the monitor's clock; the plan's times are on the same clock.
"""

from __future__ import annotations

import pytest

from pam_hybrid_control.analysis.throw_lifecycle import (
    CLOCK_STALL_LIMIT,
    FLUSH_PERIOD,
    LATE_SAMPLES_LIMIT,
    PLAN_WAIT,
    MalformedMessage,
    Received,
    Role,
    ThrowLifecycle,
    UndecodableMessage,
)

START = 100.0
PERIOD = 0.004
N = 4
END = START + N * PERIOD
SETTINGS = {"pre_roll": 1.0, "end_margin": 1.0, "close_delay": 0.1, "model.tau_motor_max": 5.0}
ERROR_TOPIC = "/tracking/error"


class FakeRecord:
    """What the lifecycle writes into a record, as labels."""

    def __init__(self, started: dict) -> None:
        self.started = started
        self.labels: list[str] = []
        self.flushes = 0
        self.ok = True
        self.partial_path = "(memory)"

    def write(self, name: str, data: bytes, log_time_ns: int, publish_time_ns=None) -> None:
        self.labels.append(data.decode() if name != ERROR_TOPIC else f"error:{data.decode()}")

    def flush(self) -> None:
        self.flushes += 1


class Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text: str) -> None:
        self.lines.append(("info", text))

    def warning(self, text: str) -> None:
        self.lines.append(("warning", text))

    def error(self, text: str) -> None:
        self.lines.append(("error", text))

    def of(self, level: str) -> list[str]:
        return [text for lvl, text in self.lines if lvl == level]


class Monitor:
    """A lifecycle with fake records; ``send`` delivers one message at a time ``now``."""

    def __init__(self, **settings) -> None:
        self.settings = SETTINGS | settings
        self.records: list[FakeRecord] = []
        self.closed = []
        self.log = Log()
        self.lifecycle = ThrowLifecycle(self.settings.__getitem__, self._open_record,
                                        self._on_sample, self.closed.append, self.log)

    def _open_record(self, plan, started) -> FakeRecord:
        self.records.append(FakeRecord(started))
        return self.records[-1]

    @staticmethod
    def _on_sample(sample):
        return ERROR_TOPIC, str(sample.k).encode(), 0

    def send(self, role: Role, content, now: float, label: str) -> None:
        def parse():
            if isinstance(content, Exception):
                raise content
            return content
        item = Received(role, f"/{role.value}", label.encode(), int(now * 1e9),
                        int(now * 1e9), parse)
        self.lifecycle.on_message(item, now)

    def plan(self, now: float, throw: str = "t1", start: float = START) -> None:
        self.send(Role.PLAN_REFERENCE, reference(start), now, f"reference:{throw}")
        self.send(Role.PLAN_PAM, pam(start), now, f"pam:{throw}")

    def event(self, kind: str, now: float, throw: str = "t1", start: float = START,
              **fields) -> None:
        body = started(throw, start) if kind == "started" else {"event": kind,
                                                                "throw_id": throw}
        self.send(Role.PLAN_EVENTS, body | fields, now, f"{kind}:{throw}")

    def joint(self, k: int, now: float, start: float = START) -> None:
        self.send(Role.JOINT_STATES, (start + k * PERIOD, 0.1 * k, 0.0, 0.0), now, f"joint:{k}")

    def run_throw(self, now: float = START, throw: str = "t1") -> None:
        """Plan, started event, every sample: a throw that only needs its finished event."""
        self.plan(now - 0.2, throw, start=now)
        self.event("started", now - 0.1, throw, start=now)
        for k in range(N + 1):
            self.joint(k, now + k * PERIOD, start=now)

    def summaries(self) -> list[dict]:
        return [closed.summary for closed in self.closed]


def reference(start: float = START) -> dict:
    return {"start": start, "joint_names": ["pam_joint"], "t": [k * PERIOD for k in range(N + 1)],
            "positions": [[0.1 * k] for k in range(N + 1)],
            "velocities": [[0.0] for _ in range(N + 1)], "effort": [[0.5] for _ in range(N + 1)]}


def pam(start: float = START) -> dict:
    return {"start": start, "joint_names": ["pam_pressure", "pam_pressure_command", "pam_torque"],
            "t": [k * PERIOD for k in range(N + 1)],
            "positions": [[2e5, 3e5, 1.0] for _ in range(N + 1)],
            "velocities": [[] for _ in range(N + 1)], "effort": [[] for _ in range(N + 1)]}


def started(throw: str = "t1", start: float = START) -> dict:
    return {"event": "started", "throw_id": throw, "mode": "pressure",
            "execution": "feedforward", "start_time": start, "period": PERIOD, "horizon": N,
            "via_index": 2, "targets": {"via": {"theta": 0.2, "theta_dot": 0.0},
                                        "final": {"theta": 0.4, "theta_dot": 0.0}}}


# -- opening -----------------------------------------------------------------------------

@pytest.mark.parametrize("order", [("reference", "pam", "started"),
                                   ("started", "reference", "pam"),
                                   ("pam", "started", "reference")])
def test_a_throw_opens_once_its_event_and_both_plan_messages_are_in(order):
    monitor = Monitor()
    messages = {"reference": (Role.PLAN_REFERENCE, reference()), "pam": (Role.PLAN_PAM, pam()),
                "started": (Role.PLAN_EVENTS, started())}
    for i, name in enumerate(order):
        assert monitor.lifecycle.open_throw_id is None
        role, content = messages[name]
        monitor.send(role, content, START - 0.3 + 0.1 * i, f"{name}:t1")
    assert monitor.lifecycle.open_throw_id == "t1" and len(monitor.records) == 1
    # The plan messages first (in arrival order), then the started event.
    plans = [f"{name}:t1" for name in order if name != "started"]
    assert monitor.records[0].labels == plans + ["started:t1"]
    assert monitor.records[0].started["throw_id"] == "t1"


def test_the_pre_roll_holds_the_last_seconds_without_other_throws_messages():
    monitor = Monitor()
    monitor.send(Role.PLAN_REFERENCE, reference(START - 10.0), START - 2.5, "reference:t0")
    monitor.event("finished", START - 2.4, throw="t0")
    monitor.plan(START - 2.0)  # older than the pre-roll, still recorded first
    monitor.send(Role.MOTOR_COMMAND, (START - 1.5, 0.1), START - 1.5, "command:stale")
    monitor.event("finished", START - 0.6, throw="t0")  # a replay of an older throw's event
    monitor.send(Role.MOTOR_COMMAND, (START, 0.5), START - 0.5, "command:ahead")
    monitor.send(Role.PAM_PRESSURE, (START - 0.4, 0.2), START - 0.4, "pressure:before")
    monitor.event("started", START - 0.1)
    assert monitor.records[0].labels == ["reference:t1", "pam:t1", "command:ahead",
                                         "pressure:before", "started:t1"]
    monitor.joint(0, START)
    assert monitor.records[0].labels[-2:] == ["joint:0", "error:0"]


def test_without_plan_pam_the_throw_opens_after_plan_wait_with_pressures_unknown():
    monitor = Monitor()
    monitor.send(Role.PLAN_REFERENCE, reference(), START - 0.5, "reference:t1")
    monitor.event("started", START - 0.4)
    monitor.lifecycle.on_timer(START - 0.4 + 0.9 * PLAN_WAIT)
    assert monitor.lifecycle.open_throw_id is None
    monitor.lifecycle.on_timer(START - 0.4 + PLAN_WAIT)
    assert monitor.lifecycle.open_throw_id == "t1"
    assert any("no plan/pam" in text for text in monitor.log.of("warning"))
    monitor.lifecycle.shutdown()
    assert monitor.summaries()[0]["planned_sum_P_MPa"] is None


def test_without_its_reference_a_throw_is_dropped_after_plan_wait_and_stays_done():
    monitor = Monitor()
    monitor.send(Role.PLAN_PAM, pam(), START - 0.5, "pam:t1")
    monitor.event("started", START - 0.4)
    monitor.lifecycle.on_timer(START - 0.4 + PLAN_WAIT)
    assert monitor.lifecycle.pending_throw_id is None and not monitor.records
    assert any("did not arrive" in text for text in monitor.log.of("error"))
    monitor.plan(START - 0.3)
    monitor.event("started", START - 0.2)  # its replay
    assert not monitor.records and monitor.lifecycle.pending_throw_id is None


def test_a_plan_of_another_start_does_not_open_the_throw():
    monitor = Monitor()
    monitor.plan(START - 0.5, start=START - 0.6 * PERIOD)  # more than half a period off
    monitor.event("started", START - 0.4)
    assert monitor.lifecycle.open_throw_id is None and monitor.lifecycle.pending_throw_id == "t1"
    monitor.plan(START - 0.3, start=START + 0.4 * PERIOD)  # the same step
    assert monitor.lifecycle.open_throw_id == "t1"


def test_a_throw_aborted_before_its_plan_came_is_never_opened():
    monitor = Monitor()
    monitor.event("started", START - 0.4)
    monitor.event("aborted", START - 0.3, reason="plant not ready")
    monitor.plan(START - 0.2)
    assert not monitor.records and monitor.lifecycle.pending_throw_id is None
    assert any("aborted before its plan" in text for text in monitor.log.of("warning"))


# -- ordering cases ----------------------------------------------------------------------

def test_a_finished_event_before_the_plan_is_kept_and_closes_the_throw():
    monitor = Monitor()
    monitor.event("started", START - 0.3)
    monitor.event("finished", START - 0.25)  # overtook the plan
    monitor.plan(START - 0.2)
    assert monitor.lifecycle.open_throw_id == "t1"
    for k in range(N + 1):
        monitor.joint(k, START + k * PERIOD)
    monitor.lifecycle.on_timer(END)  # the last sample is in: close_delay starts
    monitor.lifecycle.on_timer(END + 0.09)
    assert not monitor.closed
    monitor.lifecycle.on_timer(END + 0.1)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "finished" and summary["complete"] is True


def test_a_new_throw_supersedes_the_open_one():
    monitor = Monitor()
    monitor.run_throw(START)
    later = START + 0.5
    monitor.plan(later - 0.2, throw="t2", start=later)
    assert monitor.lifecycle.open_throw_id == "t1"  # t2's plan goes into t1's record
    monitor.event("started", later - 0.1, throw="t2", start=later)
    first, = monitor.summaries()
    assert first["throw_id"] == "t1" and first["end_reason"] == "aborted"
    assert first["aborted_reason"] == "superseded by throw t2" and first["samples"] == N + 1
    assert monitor.lifecycle.open_throw_id == "t2" and len(monitor.records) == 2
    assert monitor.records[0].labels[-2:] == ["reference:t2", "pam:t2"]
    # t2's record holds its plan (heard while t1 was open) and its event.
    assert monitor.records[1].labels == ["reference:t2", "pam:t2", "started:t2"]
    monitor.event("started", later, throw="t1")  # a replay of the superseded throw
    assert monitor.lifecycle.open_throw_id == "t2" and len(monitor.records) == 2


def test_progress_events_open_close_and_join_no_record():
    monitor = Monitor()
    progress = {"event": "progress", "throw_id": "", "stage": "motor_only",
                "start": "motor_only", "iteration": 3, "cost": 9.1, "elapsed_s": 0.5}
    monitor.send(Role.PLAN_EVENTS, progress, START - 0.5, "progress:idle")
    monitor.plan(START - 0.2)
    monitor.event("started", START - 0.1)
    assert monitor.records[0].labels == ["reference:t1", "pam:t1", "started:t1"]
    for k in range(N + 1):
        monitor.joint(k, START + k * PERIOD)
        monitor.send(Role.PLAN_EVENTS, dict(progress, iteration=k), START + k * PERIOD,
                     f"progress:{k}")
    monitor.lifecycle.on_timer(END + 1.0)
    assert monitor.lifecycle.open_throw_id == "t1" and not monitor.closed  # no finished yet
    assert not [label for label in monitor.records[0].labels if label.startswith("progress")]
    monitor.event("finished", END + 1.0)
    monitor.lifecycle.on_timer(END + 1.2)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "finished" and len(monitor.records) == 1


def test_replayed_started_events_of_handled_throws_are_ignored():
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.event("started", START + 0.01)  # replayed while open: not even recorded
    assert len(monitor.records) == 1 and "started:t1" not in monitor.records[0].labels[3:]
    monitor.event("finished", END + 0.01)
    monitor.lifecycle.on_timer(END + 0.2)
    assert len(monitor.closed) == 1
    monitor.plan(END + 0.3)  # the transient-local plan and event, replayed once more
    monitor.event("started", START + 0.2)
    assert len(monitor.records) == 1 and monitor.lifecycle.pending_throw_id is None


def test_a_salvaged_throw_or_one_over_before_it_was_heard_is_not_recorded():
    monitor = Monitor()
    monitor.lifecycle.mark_done("salvaged")
    monitor.plan(START - 0.2, throw="salvaged")
    monitor.event("started", START - 0.1, throw="salvaged")
    assert not monitor.records and monitor.lifecycle.pending_throw_id is None
    monitor.plan(END + 5.0)
    monitor.event("started", END + 5.0)  # heard 5 s after its end (a monitor restarted)
    assert not monitor.records
    assert any("ended before this monitor heard of it" in t for t in monitor.log.of("info"))


# -- closing -----------------------------------------------------------------------------

def test_a_finished_throw_missing_its_last_sample_closes_end_margin_after_the_horizon():
    monitor = Monitor()
    monitor.plan(START - 0.2)
    monitor.event("started", START - 0.1)
    monitor.joint(0, START)
    monitor.event("finished", END)
    monitor.lifecycle.on_timer(END + 1.0)  # not yet late
    monitor.lifecycle.on_timer(END + 1.01)  # late: close_delay starts
    monitor.lifecycle.on_timer(END + 1.1)
    assert not monitor.closed
    monitor.lifecycle.on_timer(END + 1.11)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "finished" and summary["missing_samples"] == N


def test_an_abort_closes_once_the_samples_up_to_its_time_are_in():
    monitor = Monitor()
    monitor.plan(START - 0.2)
    monitor.event("started", START - 0.1)
    for k in range(2):
        monitor.joint(k, START + k * PERIOD)
    monitor.event("aborted", START + 0.005, reason="stale measurements",
                  end_time=START + 2 * PERIOD)
    monitor.lifecycle.on_timer(START + 0.01)
    assert not monitor.closed  # the state the planner judged is still to come
    monitor.joint(2, START + 0.011)
    monitor.lifecycle.on_timer(START + 0.012)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "aborted" and summary["aborted_reason"] == "stale measurements"
    assert summary["samples"] == 3
    assert monitor.records[0].labels[-3:] == ["aborted:t1", "joint:2", "error:2"]


def test_an_abort_without_later_samples_closes_after_close_delay():
    monitor = Monitor()
    monitor.plan(START - 0.2)
    monitor.event("started", START - 0.1)
    monitor.event("aborted", START, reason="plant died", end_time=START + PERIOD)
    monitor.lifecycle.on_timer(START + 0.09)
    assert not monitor.closed
    monitor.lifecycle.on_timer(START + 0.1)
    assert monitor.summaries()[0]["aborted_reason"] == "plant died"


def test_without_a_finished_event_the_throw_times_out_end_margin_after_the_horizon():
    monitor = Monitor(end_margin=0.5)
    monitor.run_throw(START)
    monitor.lifecycle.on_timer(END + 0.5)
    assert not monitor.closed
    monitor.lifecycle.on_timer(END + 0.51)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "timeout" and "0.5 s after the horizon" in \
        summary["incomplete_reason"]


def test_a_throw_whose_samples_come_late_waits_for_them_up_to_a_limit():
    """No 'finished' event (the planner was killed) and the plant's samples behind the horizon
    end_margin after it (its node was held inside DDS): the record waits for the burst that
    follows, at most LATE_SAMPLES_LIMIT longer."""
    monitor = Monitor(end_margin=0.5)
    monitor.plan(START - 0.2)
    monitor.event("started", START - 0.1)
    monitor.joint(0, START)
    monitor.joint(1, START + PERIOD)  # then nothing until after the margin
    monitor.lifecycle.on_timer(END + 0.5 + 0.01)
    assert not monitor.closed
    for k in range(2, N + 1):
        monitor.joint(k, END + 2.0)
    monitor.lifecycle.on_timer(END + 2.01)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "timeout" and summary["missing_samples"] == 0
    # A plant that never catches up: closed once the limit has passed.
    monitor = Monitor(end_margin=0.5)
    monitor.plan(START - 0.2)
    monitor.event("started", START - 0.1)
    monitor.joint(0, START)
    monitor.lifecycle.on_timer(END + 0.5 + LATE_SAMPLES_LIMIT)
    assert not monitor.closed
    monitor.lifecycle.on_timer(END + 0.5 + LATE_SAMPLES_LIMIT + 0.01)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "timeout" and summary["missing_samples"] == N


def test_shutdown_stops_the_open_throw_and_a_pending_abort_keeps_its_reason():
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.lifecycle.shutdown()
    assert monitor.summaries()[0]["end_reason"] == "stopped"
    monitor.run_throw(START + 1.0, throw="t2")
    # The abort's end is still to come (its samples awaited) when the monitor stops.
    monitor.event("aborted", START + 1.01, throw="t2", reason="operator", end_time=START + 9.0)
    assert monitor.lifecycle.open_throw_id == "t2"
    monitor.lifecycle.shutdown()  # the planner's reason wins
    assert monitor.summaries()[1]["end_reason"] == "aborted"
    assert monitor.summaries()[1]["aborted_reason"] == "operator"
    monitor.lifecycle.shutdown()  # nothing open: nothing happens
    assert len(monitor.closed) == 2


def test_a_throw_on_simulated_time_closes_on_that_clock_however_long_the_wall_takes():
    # A lockstep plant's clock may run far from the wall clock, slower or faster: the
    # close_delay and end_margin count on the clock given as `now`, never on `wall`.
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.event("finished", END)
    wall = 5000.0
    for i in range(40):  # the simulated clock creeps: 40 wall steps of 1 s, 2 ms each
        monitor.lifecycle.on_timer(END + 0.002 * i, wall=wall + i)
    assert not monitor.closed  # 0.078 s of simulated time: close_delay not over
    monitor.lifecycle.on_timer(END + 0.1, wall=wall + 40)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "finished" and summary["complete"] is True


def test_a_started_event_heard_before_the_clock_is_set_is_judged_once_it_is():
    # A monitor on sim time reads 0 until the first /clock; transient-local replays come
    # at once: an old throw's must not be opened (and closed as an empty record).
    monitor = Monitor()
    monitor.plan(0.0, throw="old", start=START - 50.0)
    monitor.event("started", 0.0, throw="old", start=START - 50.0)
    monitor.lifecycle.on_timer(0.0, wall=0.0)
    assert monitor.lifecycle.pending_throw_id == "old" and not monitor.records
    assert any("before this monitor's clock was set" in t for t in monitor.log.of("info"))
    monitor.lifecycle.on_timer(START - 1.0, wall=0.05)  # the first /clock came
    assert monitor.lifecycle.pending_throw_id is None and not monitor.records
    assert any("ended 49.0 s ago" in text for text in monitor.log.of("info"))
    # A throw still to come, heard before the clock, opens once the clock is set.
    monitor = Monitor()
    monitor.event("started", 0.0)
    monitor.send(Role.PLAN_REFERENCE, reference(), 0.0, "reference:t1")
    assert not monitor.records
    monitor.lifecycle.on_timer(START - 0.5)
    assert monitor.lifecycle.pending_throw_id == "t1"  # PLAN_WAIT counts from the clock
    monitor.lifecycle.on_timer(START - 0.5 + PLAN_WAIT)
    assert monitor.lifecycle.open_throw_id == "t1"


def test_a_clock_standing_still_closes_the_throw_after_the_stall_limit_of_wall_time():
    monitor = Monitor()
    monitor.run_throw(START)  # the plant dies here: its clock stays at START + N periods
    wall = 5000.0
    monitor.lifecycle.on_timer(END, wall=wall)
    monitor.lifecycle.on_timer(END, wall=wall + 0.99 * CLOCK_STALL_LIMIT)
    assert not monitor.closed
    monitor.lifecycle.on_timer(END, wall=wall + CLOCK_STALL_LIMIT)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "timeout" and summary["complete"] is False
    assert "clock stood still" in summary["incomplete_reason"]


def test_an_abort_on_a_clock_that_stopped_closes_with_the_planners_reason():
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.event("aborted", END, reason="no joint state for 0.2 s", end_time=END + 1.0)
    monitor.lifecycle.on_timer(END, wall=0.0)
    monitor.lifecycle.on_timer(END, wall=CLOCK_STALL_LIMIT)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "aborted"
    assert summary["aborted_reason"] == "no joint state for 0.2 s"


def test_a_still_clock_closes_nothing_while_idle_or_when_it_is_the_wall_clock():
    monitor = Monitor()
    monitor.lifecycle.on_timer(START - 1.0, wall=0.0)  # idle: nothing to close
    monitor.lifecycle.on_timer(START - 1.0, wall=2 * CLOCK_STALL_LIMIT)
    monitor.run_throw(START)
    monitor.lifecycle.on_timer(START + 0.01, wall=2 * CLOCK_STALL_LIMIT + 1.0)  # it moved
    monitor.lifecycle.on_timer(START + 0.01, wall=3 * CLOCK_STALL_LIMIT)  # still < limit
    assert not monitor.closed
    monitor.lifecycle.on_timer(START + 0.01)  # no wall clock given: nothing watched
    assert not monitor.closed


def test_a_finished_throw_waits_for_the_plants_counters_up_to_its_end():
    # The plant publishes counter changes at most every 50 ms (and at 2 Hz): the late
    # commands of the last ticks come in a status stamped after the horizon.
    monitor = Monitor()
    counters = {"late_commands": 5, "clock_jumps": 0, "command_timeouts": 0}
    monitor.send(Role.DIAGNOSTICS, (START - 0.5, counters), START - 0.5, "status:before")
    monitor.run_throw(START)
    monitor.send(Role.DIAGNOSTICS, (END - PERIOD, dict(counters, late_commands=6)), END,
                 "status:mid")
    monitor.event("finished", END)
    monitor.lifecycle.on_timer(END + 0.3)
    assert not monitor.closed  # every sample is in, the counters up to the end are not
    monitor.send(Role.DIAGNOSTICS, (END + 0.01, dict(counters, late_commands=8)), END + 0.4,
                 "status:after")
    monitor.lifecycle.on_timer(END + 0.45)  # close_delay starts
    monitor.lifecycle.on_timer(END + 0.55)
    summary, = monitor.summaries()
    assert summary["complete"] is True and summary["late_commands"] == 3
    assert summary["timing"] == "degraded" and summary["timing_issues"] == {"late_commands": 3}
    assert monitor.records[0].labels[-1] == "status:after"


def test_a_status_from_before_the_throw_heard_after_it_opened_is_its_baseline():
    # Discovery may deliver the plant's status after the started event; a replay of an
    # older status must not move the baseline back.
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.send(Role.DIAGNOSTICS, (START - 0.2, {"late_commands": 4}), START + 0.001, "s1")
    monitor.send(Role.DIAGNOSTICS, (START - 0.7, {"late_commands": 1}), START + 0.002, "s0")
    monitor.send(Role.DIAGNOSTICS, (END + 0.01, {"late_commands": 6}), END + 0.01, "s2")
    monitor.event("finished", END + 0.01)
    monitor.lifecycle.on_timer(END + 0.02)
    monitor.lifecycle.on_timer(END + 0.12)
    summary, = monitor.summaries()
    assert summary["late_commands"] == 2 and summary["timing"] == "degraded"


def test_a_finished_throw_closes_at_end_margin_when_the_plant_stops_reporting():
    monitor = Monitor(end_margin=0.5)
    monitor.send(Role.DIAGNOSTICS, (START - 0.5, {"late_commands": 0}), START - 0.5, "status")
    monitor.run_throw(START)
    monitor.event("finished", END)
    monitor.lifecycle.on_timer(END + 0.5)
    monitor.lifecycle.on_timer(END + 0.51)  # late: close_delay starts
    monitor.lifecycle.on_timer(END + 0.61)
    summary, = monitor.summaries()
    assert summary["end_reason"] == "finished" and summary["samples"] == N + 1
    assert summary["timing"] == "unknown"  # no status during the throw


def test_the_open_record_is_flushed_every_flush_period():
    monitor = Monitor()
    monitor.run_throw(START)
    for i in range(5):
        monitor.lifecycle.on_timer(START + 0.1 * i * FLUSH_PERIOD)
    assert monitor.records[0].flushes == 1
    monitor.lifecycle.on_timer(START + FLUSH_PERIOD)
    assert monitor.records[0].flushes == 2


# -- errors ------------------------------------------------------------------------------

def test_malformed_messages_and_internal_errors_are_counted_apart():
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.send(Role.JOINT_STATES, MalformedMessage("no joint named 'pam_joint'"), END,
                 "joint:bad")
    monitor.send(Role.PAM_PRESSURE, MalformedMessage("empty"), END, "pressure:bad")
    monitor.send(Role.JOINT_STATES, (END, 0.4, 0.0), END + 0.001, "joint:short")  # our bug
    monitor.lifecycle.shutdown()
    summary, = monitor.summaries()
    assert summary["malformed_messages"] == 2 and summary["internal_errors"] == 1
    # Both still recorded: the bag holds what was on the wire.
    assert monitor.records[0].labels[-3:] == ["joint:bad", "pressure:bad", "joint:short"]
    warnings = [t for t in monitor.log.of("warning") if "malformed" in t]
    assert len(warnings) == 1 and "no joint named" in warnings[0]  # throttled
    errors = monitor.log.of("error")
    assert len(errors) == 1 and "Traceback" in errors[0] and "ValueError" in errors[0]


def test_an_undecodable_control_message_is_dropped_and_counted():
    monitor = Monitor()
    monitor.run_throw(START)
    monitor.send(Role.PLAN_EVENTS, UndecodableMessage("torn CDR"), END, "event:torn")
    monitor.send(Role.PLAN_EVENTS, MalformedMessage("plan event is not JSON"), END, "event:bad")
    assert monitor.records[0].labels[-1] == "event:bad"  # decodable: recorded, not used
    assert monitor.lifecycle.malformed_messages == 1
    assert any("ignored a plan event" in t for t in monitor.log.of("warning"))
