"""``pam-hybrid experiment``: aggregation, table files, the figure, bad input, and one
run through the real nodes (pressure mode, feedforward vs feedback, hardware_like)."""

import csv
import io
import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest

from pam_hybrid_control.analysis.tracking import CSV_COLUMNS
from pam_hybrid_control.config import params as P
from pam_hybrid_control.tools import experiment as X
from pam_hybrid_control.tools.cli import main

JSON_KEYS = {"mode", "execution", "preset", "mean_abs_error_theta_rad",
             "max_abs_error_theta_rad", "via_error", "final_error", "sum_P_MPa", "saturations"}


def summary(mean, *, via=0.01, final=-0.02, sum_p=25.0, tau=600.0, sat=0, stats=None,
            complete=True, record="/x/throws/rec", execution="feedback"):
    """A monitor summary with the fields the runner reads."""
    return {"throw_id": f"t{mean}", "mode": "pressure", "execution": execution,
            "complete": complete, "incomplete_reason": None if complete else "aborted: x",
            "mean_abs_error_theta_rad": mean, "max_abs_error_theta_rad": 3 * mean,
            "via_error": {"theta": via, "theta_dot": 0.5 * via},
            "final_error": {"theta": final, "theta_dot": None},
            "sum_P_MPa": sum_p, "sum_abs_tau_m_Nm": tau, "saturations": sat,
            "command_timeouts": 0, "execution_stats": stats, "record_path": record,
            "period": 0.004, "horizon": 750, "via_index": 650,
            "targets": {"via": {"theta": 0.35, "theta_dot": 4.0},
                        "final": {"theta": 0.31, "theta_dot": -2.0}}}


def trials_fixture():
    """Pressure/hardware_like: feedforward 2 trials (60, 80 mrad), feedback 2 trials
    (20, 30 mrad, with the planner's stats); torque/nominal: one feedforward trial."""
    out = []
    for i, mean in enumerate((0.06, 0.08)):
        out.append(X.trial_result("pressure", "hardware_like", "feedforward", i, 5 + i,
                                  summary(mean, via=0.01 * (i + 1), execution="feedforward"),
                                  {"cached": i > 0}, record=f"throws/ff{i}"))
    for i, mean in enumerate((0.02, 0.03)):
        stats = {"commands": 750, "feedback": 750, "saturations": 2 * i + 1,
                 "stale_measurements": i}
        out.append(X.trial_result("pressure", "hardware_like", "feedback", i, 5 + i,
                                  summary(mean, sat=i, stats=stats), {"cached": True},
                                  record=f"throws/fb{i}"))
    out[0]["ff_gains"] = out[1]["ff_gains"] = [1.3, 1.4]  # as if feedforward_scaled
    out.append(X.trial_result("torque", "nominal", "feedforward", 0, 5,
                              summary(0.0009, complete=False, execution="feedforward"), {},
                              record="throws/t0"))
    return out


def test_trial_result_reads_the_summary_and_the_planner_stats():
    stats = {"commands": 750, "feedback": 740, "saturations": 3, "stale_measurements": 10}
    t = X.trial_result("pressure", "hardware_like", "feedback_plain", 2, 7,
                       summary(0.02, stats=stats), {"cached": True, "throw_id": "t0.02"})
    assert (t["mode"], t["execution"], t["preset"], t["trial"], t["seed"]) == \
        ("pressure", "feedback_plain", "hardware_like", 2, 7)
    assert t["execution_reported"] == "feedback" and t["cached_plan"] is True
    assert t["feedback_saturations"] == 3 and t["stale_fallbacks"] == 10
    assert t["via_error"] == {"theta": 0.01, "theta_dot": 0.005}
    assert t["final_error"] == {"theta": -0.02, "theta_dot": None}
    assert t["record"] == "/x/throws/rec"
    assert t["targets"] == {"via": [pytest.approx(2.6), 0.35], "final": [3.0, 0.31]}
    # No stats in the summary: taken from the finished event; none at all: empty.
    t = X.trial_result("pressure", "nominal", "feedback", 0, 0, summary(0.02), {},
                       {"event": "finished", "execution_stats": stats})
    assert t["stale_fallbacks"] == 10
    t = X.trial_result("pressure", "nominal", "feedforward", 0, 0, summary(0.02))
    assert t["feedback_saturations"] is None and t["stale_fallbacks"] is None


def test_aggregate_means_over_trials_and_the_ratio_to_feedforward():
    rows = X.aggregate(trials_fixture())
    assert [(r["mode"], r["execution"], r["preset"], r["trials"]) for r in rows] == [
        ("pressure", "feedforward", "hardware_like", 2),
        ("pressure", "feedback", "hardware_like", 2),
        ("torque", "feedforward", "nominal", 1)]
    ff, fb, torque = rows
    assert ff["mean_abs_error_theta_rad"] == pytest.approx(0.07)
    assert ff["mean_abs_error_theta_std_rad"] == pytest.approx(math.sqrt(2) * 0.01)
    assert ff["max_abs_error_theta_rad"] == pytest.approx(0.21)
    assert ff["via_error"]["theta"] == pytest.approx(0.015)
    assert ff["final_error"]["theta_dot"] is None  # never measured: stays empty
    assert ff["feedback_saturations"] is None and ff["error_ratio_to_feedforward"] == 1.0
    assert fb["mean_abs_error_theta_rad"] == pytest.approx(0.025)
    assert fb["error_ratio_to_feedforward"] == pytest.approx(0.025 / 0.07)
    assert fb["feedback_saturations"] == pytest.approx(2.0)
    assert fb["stale_fallbacks"] == pytest.approx(0.5)
    assert fb["saturations"] == pytest.approx(0.5)
    assert fb["seeds"] == [5, 6] and fb["records"] == ["throws/fb0", "throws/fb1"]
    assert ff["complete"] and not torque["complete"]
    assert ff["incomplete_trials"] == 0 and torque["incomplete_trials"] == 1
    assert ff["ff_gains"] == [1.3, 1.4] and fb["ff_gains"] is None
    assert torque["mean_abs_error_theta_std_rad"] is None  # one trial: no spread
    assert torque["error_ratio_to_feedforward"] is None  # 1 mrad feed-forward: no ratio
    # Each row beside the paper's figure for its own cost mode (the modes' figures differ).
    assert [r["paper_mean_abs_error_theta_rad"] for r in rows] == \
        [X.PAPER_MEAN_ERROR_RAD[r["mode"]] for r in rows]
    assert ff["paper_mean_abs_error_theta_rad"] != torque["paper_mean_abs_error_theta_rad"]


def test_an_incomplete_trial_stays_out_of_the_means_of_a_cell_with_complete_ones():
    trials = trials_fixture()[:2]
    trials[1] = dict(trials[1], complete=False, mean_abs_error_theta_rad=0.5)
    (row,) = X.aggregate(trials)
    assert row["trials"] == 1 and row["incomplete_trials"] == 1 and not row["complete"]
    assert row["mean_abs_error_theta_rad"] == pytest.approx(0.06)
    assert row["seeds"] == [5, 6]  # both throws are still listed


def test_csv_round_trips_in_si_units_with_empty_cells_for_the_unmeasured():
    rows = X.aggregate(trials_fixture())
    parsed = list(csv.DictReader(io.StringIO(X.table_csv(rows))))
    assert len(parsed) == 3
    assert float(parsed[1]["mean_abs_error_theta_rad"]) == rows[1]["mean_abs_error_theta_rad"]
    assert float(parsed[0]["via_error_theta_rad"]) == pytest.approx(0.015)
    assert parsed[0]["final_error_theta_dot_rad_s"] == ""
    assert parsed[0]["feedback_saturations"] == ""
    assert parsed[2]["complete"] == "False"
    assert parsed[0]["ff_gains"] == "1.3 / 1.4" and parsed[1]["ff_gains"] == ""
    trials = list(csv.DictReader(io.StringIO(X.table_csv(trials_fixture(), X.TRIAL_COLUMNS))))
    assert [t["seed"] for t in trials] == ["5", "6", "5", "6", "5"]
    assert trials[3]["record"] == "throws/fb1" and trials[3]["stale_fallbacks"] == "1"


def test_markdown_and_text_tables_show_mrad_and_the_paper():
    rows = X.aggregate(trials_fixture())
    md = X.table_markdown(rows).splitlines()
    table = [line for line in md if line.startswith("|")]
    assert len(table) == 2 + len(rows)
    # Every line has every column (an escaped \| is text inside a cell).
    assert len({len(re.findall(r"(?<!\\)\|", line)) for line in table}) == 1
    assert "| 70.00 ± 14.14 |" in table[2] and "| 25.00 ± 7.07 | 0.36 |" in table[3]
    assert "| NO |" in table[4]
    assert "50 mrad" in md[-1] and "70 mrad" in md[-1] and "K_p = 1.3" in md[-1]
    text = X.table_text(rows)
    assert "70.00 ± 14.14" in text and "feedback" in text and "0.05 rad" in text


def test_json_rows_are_strict_json_with_the_documented_keys():
    rows = X.aggregate(trials_fixture())
    rows[0]["sum_P_MPa"] = float("nan")
    data = json.loads(X.json_rows(rows))
    assert isinstance(data, list) and len(data) == 3
    assert all(JSON_KEYS <= set(row) for row in data)
    assert data[0]["sum_P_MPa"] is None
    assert set(data[0]["via_error"]) == {"theta", "theta_dot"}


def test_cells_put_the_cost_mode_outermost_without_duplicates():
    config = X.ExperimentConfig(modes=("torque", "pressure", "torque"),
                                presets=("hardware_like",), executions=("feedback",
                                                                        "feedforward"))
    assert config.cells() == [("torque", "hardware_like", "feedback"),
                              ("torque", "hardware_like", "feedforward"),
                              ("pressure", "hardware_like", "feedback"),
                              ("pressure", "hardware_like", "feedforward")]
    assert len(X.ExperimentConfig().cells()) == 12
    assert X.planner_settings("feedback_plain") == {"execution.mode": "feedback",
                                                    "execution.feedback_prediction": False}
    assert X.planner_settings("feedforward_scaled") == {"execution.mode": "feedforward_scaled"}
    # (K_p, K_m): K_p scales the valve, K_m the motor; "paper" takes the mode's own pair.
    assert X.ff_gain_settings((1.1, 1.2), "torque") == {"execution.ff_gain_pressure": 1.1,
                                                        "execution.ff_gain_motor": 1.2}
    paper = {mode: X.ff_gain_settings("paper", mode) for mode in P.COST_MODES}
    assert paper == {mode: X.ff_gain_settings(X.PAPER_FF_GAINS[mode], mode)
                     for mode in P.COST_MODES}
    assert paper["pressure"] != paper["torque"]
    assert X.ff_gain_settings("planner", "torque") == {}


def write_tracking(folder, amplitude, *, missing=()):
    """A tracking.csv like the monitor's: a planned swing and a measured one off by
    ``amplitude`` rad; steps in ``missing`` have no measurement."""
    folder.mkdir(parents=True)
    t = np.arange(751) * 0.004
    planned = 0.35 * np.sin(np.pi * t / 3.0)
    measured = planned + amplitude * np.sin(2 * np.pi * t / 3.0)
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(CSV_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for k in range(751):
        seen = k not in missing
        writer.writerow({"k": k, "t_s": t[k], "stamp_s": 100 + t[k] if seen else "",
                         "theta_planned_rad": planned[k],
                         "theta_measured_rad": measured[k] if seen else "",
                         "error_theta_rad": measured[k] - planned[k] if seen else ""})
    (folder / "tracking.csv").write_text(out.getvalue())


def test_folder_appears_complete_with_tables_and_figure(tmp_path):
    folder = X.ExperimentFolder(tmp_path, "2026-01-01T00-00-00.000Z_experiment")
    trials = trials_fixture()
    for t, amplitude in zip(trials, (0.06, 0.08, 0.02, 0.03, 0.001), strict=True):
        write_tracking(folder.path / t["record"], amplitude, missing={0, 400})
    assert [p.name for p in tmp_path.iterdir()] == [folder.path.name]
    assert folder.path.name.startswith(".") and not folder.path.name.endswith(".partial")
    X.write_results(folder, X.ExperimentConfig(trials=2, seed=5), trials,
                    X.aggregate(trials), wall_time_s=12.5)
    assert not folder.final.exists()  # nothing under the final name before finalise
    final = folder.finalise()
    assert sorted(p.name for p in tmp_path.iterdir()) == [final.name]
    assert {"table.csv", "table.md", "trials.csv", "experiment.json", "tracking.png",
            "throws"} <= {p.name for p in final.iterdir()}
    data = json.loads((final / "experiment.json").read_text())
    assert data["config"]["trials"] == 2 and len(data["rows"]) == 3 and len(data["trials"]) == 5
    assert data["wall_time_s"] == 12.5
    png = (final / "tracking.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 40000
    with pytest.raises(FileExistsError):
        X.ExperimentFolder(tmp_path, final.name)


def test_figure_series_takes_the_first_trial_of_each_cell(tmp_path):
    trials = trials_fixture()
    for t, amplitude in zip(trials, (0.06, 0.08, 0.02, 0.03, 0.001), strict=True):
        write_tracking(tmp_path / t["record"], amplitude, missing={5})
    del trials[4]["record"]  # a throw whose record could not be written
    series = X.figure_series(trials, tmp_path)
    assert set(series) == {("pressure", "hardware_like")}
    runs = series[("pressure", "hardware_like")]
    assert list(runs) == ["feedforward", "feedback"]
    error = np.array(runs["feedback"]["theta_measured_rad"]) - \
        np.array(runs["feedback"]["theta_planned_rad"])
    assert np.isnan(error[5]) and np.nanmax(np.abs(error)) == pytest.approx(0.02, rel=1e-3)
    with pytest.raises(ValueError):
        X.plot_experiment({}, tmp_path / "empty.png")


def test_read_tracking_csv_rejects_a_file_without_the_angle(tmp_path):
    path = tmp_path / "tracking.csv"
    path.write_text("k,t_s\n0,0.0\n")
    with pytest.raises(ValueError, match="theta_planned_rad"):
        X.read_tracking_csv(path)


@pytest.mark.parametrize("args,needle", [
    (["--trials", "0"], "--trials"),
    (["--preset", "lunar"], "invalid choice"),
    (["--execution", "open_loop"], "invalid choice"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**31 - 1), "--trials", "2"], "--seed"),
    (["--ff-gains", "1.3"], "--ff-gains"),
    (["--ff-gains", "1.3", "nan"], "--ff-gains"),
    (["--ff-gains", "1.3", "1.4", "1.5"], "--ff-gains"),
    (["--ff-gains", "hand"], "--ff-gains"),
    (["--extra-delay-ticks", "-3"], "--extra-delay-ticks"),
    (["--retries", "-1"], "--retries"),
    (["--params", "/nonexistent/params.yaml"], "cannot read"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, capsys, tmp_path):
    assert main(["experiment", "--record-dir", str(tmp_path), *args]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], captured.err
    assert captured.out == "" and list(tmp_path.iterdir()) == []  # nothing started


# ------------------------------------------------------------------ through the real nodes

def test_feedback_halves_the_hardware_like_error_through_the_nodes(tmp_path):
    """One seeded trial, pressure mode, hardware_like plant: the runner's JSON table
    has feedback at most half of feed-forward's mean error, and the folder holds
    the tables, the figure and both throw records."""
    result = subprocess.run(
        [sys.executable, "-m", "pam_hybrid_control.tools.cli", "experiment", "--mode", "pressure",
         "--preset", "hardware_like", "--execution", "feedforward", "feedback",
         "--seed", "3", "--json", "--record-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=1500)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads(result.stdout)  # stdout holds the JSON and nothing else
    assert [(r["execution"], r["preset"], r["mode"]) for r in rows] == [
        ("feedforward", "hardware_like", "pressure"), ("feedback", "hardware_like", "pressure")]
    ff, fb = rows
    assert all(JSON_KEYS <= set(r) and r["trials"] == 1 and r["complete"] for r in rows)
    assert ff["mean_abs_error_theta_rad"] > 0.01  # the mismatch is there
    assert fb["mean_abs_error_theta_rad"] <= 0.5 * ff["mean_abs_error_theta_rad"]
    assert fb["stale_fallbacks"] is not None
    (folder,) = [p for p in tmp_path.iterdir() if p.name.endswith("_experiment")]
    assert {"table.csv", "table.md", "trials.csv", "tracking.png"} <= \
        {p.name for p in folder.iterdir()}
    for row in rows:
        (record,) = row["records"]
        assert (folder / record / "tracking.csv").is_file()
    trials = list(csv.DictReader(open(folder / "trials.csv")))
    assert trials[1]["cached_plan"] == "True"  # planned once, for the first throw
    assert "[2/2] pressure mode, hardware_like, feedback" in result.stderr
    (wall_line,) = [line for line in result.stderr.splitlines()
                    if line.startswith("experiment wall time: ")]
    wall_time_s = json.loads((folder / "experiment.json").read_text())["wall_time_s"]
    assert wall_line == f"experiment wall time: {wall_time_s:.1f} s" and wall_time_s > 0
