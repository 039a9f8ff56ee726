"""The offline command line: JSON output, files, and one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

PLAN_KEYS = {"mode", "status", "converged", "iterations", "solve_time_s", "cost", "cost_terms",
             "sum_P_MPa", "sum_P_ref_MPa", "sum_abs_tau_m_Nm", "max_tau_p_Nm", "via_error",
             "final_error", "strategy"}


def run_cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "pam_hybrid_control.tools.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plan")
    result = run_cli("plan", "--mode", "pressure", "--json", "--plot", str(folder / "p.png"),
                     "--save", str(folder / "p.npz"))
    return result, folder


def test_plan_json_is_one_object_with_the_documented_keys(planned):
    result, _ = planned
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)  # stdout holds the JSON and nothing else
    assert PLAN_KEYS <= set(summary)
    assert summary["mode"] == "pressure" and summary["converged"] is True
    assert set(summary["via_error"]) == {"theta", "theta_dot"}
    assert summary["strategy"]["chosen"].startswith("terminal_burst")


def test_plan_writes_the_figure_and_the_arrays(planned):
    _, folder = planned
    png = (folder / "p.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000
    data = np.load(folder / "p.npz")
    assert data["x"].shape == (751, 3) and data["u"].shape == (750, 2)
    assert data["gains"].shape == (750, 2, 3)
    assert json.loads(str(data["summary"]))["cost"] == pytest.approx(8.23, rel=0.01)


def test_plan_csv_and_overrides(tmp_path):
    out = tmp_path / "motor.csv"
    result = run_cli("plan", "--mode", "pressure", "--quiet", "--set", "model.tau_motor_max=10",
                     "--set", "solver.starts.pressure=[motor_only]", "--save", str(out))
    assert result.returncode == 0, result.stderr
    assert "cost J" in result.stdout and "motor_only" in result.stdout
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert rows.shape == (751, 7)
    assert np.abs(rows[:, 5]).max() > 2.0  # the 10 N m motor is used beyond the old limit


@pytest.mark.parametrize("args,needle", [
    (["plan", "--mode", "speed"], "invalid choice"),
    (["plan", "--set", "model.mass=-1"], "model.mass"),
    (["plan", "--set", "nonsense"], "KEY=VALUE"),
    (["plan", "--set", "model.colour=1"], "unknown parameter"),
    (["plan", "--params", "/nonexistent/params.yaml"], "cannot read"),
    (["plan", "--plot", "figure.jpg"], ".png"),
    (["compare", "--save", "x.npz"], "unrecognized"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle):
    result = run_cli(*args, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def test_compare_json_has_both_modes_and_the_paper():
    result = run_cli("compare", "--json", "--set", "solver.precharge_levels_mpa=[0.64]")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert set(data) == {"pressure", "torque", "paper"}
    assert PLAN_KEYS <= set(data["pressure"]) and PLAN_KEYS <= set(data["torque"])
    for mode in ("pressure", "torque"):
        planned, paper = data[mode], data["paper"][mode]
        # Each paper figure sits under the name of the planned figure it compares with.
        for key, value in paper.items():
            assert key in planned
            if isinstance(value, dict):
                assert set(value) <= set(planned[key])
        # The motor effort reproduces the paper's Fig. 4 to within 15 %.
        assert planned["sum_abs_tau_m_Nm"] == pytest.approx(paper["sum_abs_tau_m_Nm"], rel=0.15)
    assert data["pressure"]["sum_P_MPa"] < data["torque"]["sum_P_MPa"]
