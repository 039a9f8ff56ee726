"""The node tools without nodes: their text output for full and empty throws, how
the command line's ROS arguments are split and checked, and ``pam-hybrid throw``'s
progress line and Ctrl-C (with a stand-in for the ROS client)."""

import io
import os
import subprocess
import sys

import numpy as np
import pytest

from pam_hybrid_control.analysis.tracking import ThrowPlan, ThrowTracker
from pam_hybrid_control.tools.cli import split_ros_args
from pam_hybrid_control.tools.client import RosArgumentError, ThrowResult, namespace_arguments
from pam_hybrid_control.tools.demo import (
    ProgressLine,
    format_demo_table,
    format_progress,
    format_throw,
    run_throw,
)

HORIZON = 4
PLAN_ANSWER = {"throw_id": "t1", "cost": 8.23, "strategy": "terminal_burst_0.18",
               "solve_time_s": 5.1, "sum_P_MPa": 25.2}


def tracker() -> ThrowTracker:
    """A tracker of a 4-step pressure-mode plan (0.1 rad per step, 1 rad/s)."""
    n = HORIZON + 1
    plan = ThrowPlan(throw_id="t1", mode="pressure", execution="feedforward", start_time=10.0,
                     period=0.004, horizon=HORIZON, via_index=2, via_target=(0.2, 1.0),
                     final_target=(0.4, 1.0), theta=0.1 * np.arange(n),
                     theta_dot=np.ones(n), tau_m=np.full(n, 0.5), pressure=np.full(n, 0.3),
                     pressure_command=np.full(n, 0.3), tau_p=np.zeros(n))
    return ThrowTracker(plan)


def empty_throw() -> ThrowResult:
    """A throw aborted before its first sample, as the monitor summarises it."""
    t = tracker()
    t.close("aborted", "measurements stopped")
    return ThrowResult(PLAN_ANSWER, dict(t.summary(), record_path=None, record_error="disk full"))


QUIET_PLANT = {"late_commands": 0, "clock_jumps": 0, "command_timeouts": 0}


def full_throw(plant_at_end: dict | None = None, stale: int = 0) -> ThrowResult:
    """Every sample measured and finished; the plant's counters at the start are
    :data:`QUIET_PLANT`, at the end ``plant_at_end`` (default: unchanged)."""
    t = tracker()
    t.set_baseline_counters(QUIET_PLANT)
    for k in range(HORIZON + 1):
        t.add_joint_state(10.0 + 0.004 * k, 0.1 * k + 0.002, 1.0, 0.0)
        t.add_pressure(10.0 + 0.004 * k, 0.3)
    t.add_counters(plant_at_end or QUIET_PLANT)
    t.execution_stats = {"stale_measurements": stale}
    t.close("finished")
    return ThrowResult(PLAN_ANSWER, dict(t.summary(), record_path="/runs/rec"))


def test_an_empty_throw_prints_n_a_for_every_figure_it_has_not():
    text = format_throw(empty_throw())
    lines = text.splitlines()
    # No plant counters reached the tracker: whether it ran on time is not known.
    assert lines[0] == "throw t1: pressure mode, feedforward, INCOMPLETE, timing unknown"
    assert "mean |e_theta| = n/a mrad, max n/a mrad over 0 samples" in lines[2]
    assert "via error (measured - target): theta n/a rad, theta_dot n/a rad/s" in lines[3]
    assert "sum P = n/a MPa" in lines[5] and "saturations n/a" in lines[5]
    assert lines[6] == "  record: not written (disk full)"
    assert "n/a" in format_demo_table({"pressure": empty_throw()})


def test_a_full_throw_prints_its_figures():
    lines = format_throw(full_throw()).splitlines()
    assert lines[0] == "throw t1: pressure mode, feedforward, complete, timing ok"
    assert lines[1] == "  plan: J = 8.2300 (terminal_burst_0.18), solved in 5.1 s"
    assert "mean |e_theta| = 2.000 mrad, max 2.000 mrad over 5 samples" in lines[2]
    assert "theta +0.0020 rad" in lines[3]
    assert "sum P = 1.20 MPa" in lines[5]  # 4 control steps x 0.3 MPa
    assert lines[6] == "  record: /runs/rec"
    table = format_demo_table({"pressure": full_throw()}).splitlines()
    row = {line[:32].strip(): line[32:].strip() for line in table[1:]}
    assert row["mean |e_theta| [mrad]"] == "2.000" and row["planned sum P [MPa]"] == "25.20"
    assert row["complete"] == "True" and row["timing"] == "ok"
    assert table[-1].startswith("timing ")  # no line under the table for a throw on time


def test_a_degraded_throw_says_so_with_its_counts_in_one_line():
    late = full_throw(dict(QUIET_PLANT, late_commands=3, clock_jumps=1), stale=2)
    header = format_throw(late).splitlines()[0]
    assert header == ("throw t1: pressure mode, feedforward, INCOMPLETE, timing degraded "
                      "(late_commands 3, clock_jumps 1, stale_measurements 2)")
    # Late commands alone leave the throw complete: complete, yet not on time.
    header = format_throw(full_throw(dict(QUIET_PLANT, late_commands=5))).splitlines()[0]
    assert header.endswith(", complete, timing degraded (late_commands 5)")
    table = format_demo_table({"pressure": full_throw(), "torque": late}).splitlines()
    row = {line[:32].strip(): line[32:].split() for line in table[1:]}
    assert row["timing"] == ["ok", "degraded"]
    assert table[-1] == ("torque: timing degraded (late_commands 3, clock_jumps 1, "
                         "stale_measurements 2)")


@pytest.mark.parametrize("argv,ours,ros", [
    (["throw", "--mode", "torque"], ["throw", "--mode", "torque"], []),
    (["throw", "--ros-args", "-r", "__ns:=/arm1"], ["throw"], ["-r", "__ns:=/arm1"]),
    (["throw", "--ros-args", "-r", "__ns:=/a", "--", "--mode", "torque"],
     ["throw", "--mode", "torque"], ["-r", "__ns:=/a"]),
    (["demo", "--ros-args", "-r", "a:=b", "--", "--ros-args", "--log-level", "warn"],
     ["demo"], ["-r", "a:=b", "--log-level", "warn"]),
])
def test_ros_arguments_are_split_as_rcl_reads_them(argv, ours, ros):
    assert split_ros_args(argv) == (ours, ros)


def test_namespace_becomes_an_absolute_ns_remap():
    assert namespace_arguments("arm1") == ["-r", "__ns:=/arm1"]
    assert namespace_arguments("/robots/arm1") == ["-r", "__ns:=/robots/arm1"]
    assert namespace_arguments(None) == []
    with pytest.raises(RosArgumentError, match="--namespace 'arm 1'"):
        namespace_arguments("arm 1")


@pytest.mark.parametrize("args,needle", [
    (["plan", "--ros-args", "-r", "a:=b"], "--ros-args is for throw, demo, experiment"),
    (["throw", "--namespace", "9arm"], "--namespace"),
    (["throw", "--ros-args", "-r", "nonsense"], "--ros-args: "),
])
def test_bad_ros_arguments_are_one_line_and_exit_2(args, needle):
    # A process of its own: rcl's own lines would show on its stderr, and an rclpy context
    # that another test of this session initialised must not change the outcome.
    done = subprocess.run([sys.executable, "-m", "pam_hybrid_control.tools.cli", *args],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], done.stderr


# ------------------------------------------------------- pam-hybrid throw: progress, Ctrl-C

PROGRESS = {"event": "progress", "throw_id": "", "stage": "solve", "start": "terminal_burst",
            "iteration": 12, "cost": 8.23004, "elapsed_s": 3.42}


def read_terminal(master: int) -> str:
    """All that was written to a pseudo-terminal whose other end is closed."""
    chunks = []
    try:
        while chunk := os.read(master, 4096):
            chunks.append(chunk)
    except OSError:  # EIO: everything has been read (Linux)
        pass
    os.close(master)
    return b"".join(chunks).decode()


@pytest.mark.parametrize("event,line", [
    (PROGRESS, "planning: stage solve, start terminal_burst, iteration 12, J = 8.2300, 3.4 s"),
    ({"event": "progress", "throw_id": "", "iteration": 3, "cost": 41.5},
     "planning: iteration 3, J = 41.5000"),
    # What the line cannot show is left out, not shown wrong or raised on.
    ({"event": "progress", "throw_id": "t1", "iteration": 4.0, "cost": "high",
      "elapsed_s": True, "stage": ""}, "planning: ..."),
])
def test_a_progress_event_is_one_line_of_what_it_carries(event, line):
    assert format_progress(event) == line


def test_progress_rewrites_one_line_on_a_terminal_and_appends_elsewhere():
    log = io.StringIO()
    line = ProgressLine(log)
    line.show(PROGRESS)
    line.show(dict(PROGRESS, iteration=13))
    line.end()
    assert log.getvalue().splitlines() == [format_progress(PROGRESS),
                                           format_progress(dict(PROGRESS, iteration=13))]
    master, replica = os.openpty()
    with os.fdopen(replica, "w") as terminal:
        line = ProgressLine(terminal)
        line.show(PROGRESS)
        line.show(dict(PROGRESS, iteration=13))
        line.end()
        line.end()  # closed once only
    shown = read_terminal(master)
    assert shown == (f"\r{format_progress(PROGRESS)}\x1b[K"
                     f"\r{format_progress(dict(PROGRESS, iteration=13))}\x1b[K\r\n")


class FakeThrowClient:
    """What run_throw uses of a ThrowClient: the planner reports progress, then the
    throw either ends (``result``) or Ctrl-C lands while it runs; ``cancel_answer`` is
    what the planner's cancel service says (None: no such service, an exception:
    raised)."""

    cancel = "cancel client"

    def __init__(self, result=None, cancel_answer=None):
        self.result, self.cancel_answer = result, cancel_answer
        self.on_progress = None
        self.cancels = 0

    def service_name(self, client):
        assert client == self.cancel
        return "/arm1/pam_planner/cancel"

    def wait_for_nodes(self, timeout):
        pass

    def throw(self, mode, timeout):
        self.on_progress(PROGRESS)
        if self.result is None:
            raise KeyboardInterrupt
        return self.result

    def cancel_throw(self):
        self.cancels += 1
        if isinstance(self.cancel_answer, Exception):
            raise self.cancel_answer
        return self.cancel_answer


def test_a_throw_shows_its_progress_and_then_its_summary(capsys):
    progress = io.StringIO()
    client = FakeThrowClient(result=full_throw())
    assert run_throw(client, "pressure", 10.0, progress) == 0
    assert progress.getvalue() == format_progress(PROGRESS) + "\n"
    out = capsys.readouterr()
    assert out.out == format_throw(full_throw()) + "\n" and out.err == ""
    assert client.cancels == 0


@pytest.mark.parametrize("answer,told", [
    ((True, "cancelled while planning"),
     "the planner cancelled the throw (cancelled while planning)"),
    ((False, "no throw to cancel"), "the planner did not cancel: no throw to cancel"),
    (None, "the planner could not be told to cancel (no service /arm1/pam_planner/cancel)"),
    (TimeoutError("no answer from /arm1/pam_planner/cancel within 5 s"),
     "the planner could not be told to cancel (no answer from /arm1/pam_planner/cancel "
     "within 5 s)"),
])
def test_ctrl_c_asks_the_planner_to_cancel_and_exits_130_in_one_line(answer, told, capsys):
    master, replica = os.openpty()
    with os.fdopen(replica, "w") as terminal:
        client = FakeThrowClient(cancel_answer=answer)
        assert run_throw(client, None, 10.0, terminal) == 130
    shown = read_terminal(master)
    assert client.cancels == 1
    assert shown.endswith("\x1b[K\r\n")  # the progress line is closed before the message
    err = capsys.readouterr().err.splitlines()
    assert err == [f"pam-hybrid: interrupted; {told}"]
