"""The identification tools without ROS: ``pam-hybrid identify`` on record folders
(its JSON, its folder, the planner params file), experiment folders as input, and the
experiment's yardsticks (realized cost, oracle parameters and cache, refusals)."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from pam_hybrid_control.config.params import apply_overrides, load_params
from pam_hybrid_control.identification.records import record_from_arrays
from pam_hybrid_control.identification.simulate import Integration
from pam_hybrid_control.identification.yardsticks import realized_cost
from pam_hybrid_control.throw.cost import cost_terms
from pam_hybrid_control.throw.problem import throw_spec
from pam_hybrid_control.tools import experiment as X
from pam_hybrid_control.tools.cli import main
from pam_hybrid_control.tools.identify import expand_records
from pam_hybrid_testing.identification_records import run_plant, throw_like, write_record

BASE = load_params()
INTEGRATION = Integration.from_params(BASE)
PERIOD = INTEGRATION.period
# The plant of the records: every fitted parameter off (no Coulomb friction: the default
# fit does not fit it), with the hardware's 2 kPa of pressure-sensor noise.
VISCOUS = {"mismatch.preset": "custom", "mismatch.inertia_scale": 1.15,
           "mismatch.friction_scale": 1.3, "mismatch.force_scale": 0.92,
           "mismatch.static_friction": 0.0, "mismatch.pressure_noise_pa": 2000.0}
TRUTH = {"inertia": 0.272 * 1.15, "friction": 0.169 * 1.3, "force_scale": 0.92}


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """Two monitor-like records of the VISCOUS plant: an excitation and a throw."""
    from pam_hybrid_control.identification.excitation import design_excitation
    from pam_hybrid_control.model.arm import arm_model_from_params

    root = tmp_path_factory.mktemp("records")
    excitation = design_excitation(arm_model_from_params(BASE.model_dict()), INTEGRATION,
                                   np.zeros(3))
    paths = []
    for name, commands, seed in (("excite", excitation.commands, 3),
                                 ("throw", throw_like(PERIOD), 4)):
        states, tau_p = run_plant(BASE, VISCOUS, commands, seed)
        paths.append(write_record(root / name, BASE, commands, states, tau_p))
    return paths


def test_identify_prints_the_json_and_writes_the_planner_file(records, tmp_path, capsys):
    out = tmp_path / "fitted.yaml"
    code = main(["identify", *map(str, records), "--json", "--out", str(out),
                 "--record-dir", str(tmp_path / "runs")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    data = json.loads(captured.out)  # stdout holds the JSON and nothing else
    assert set(data) >= {"parameters", "residuals", "validation"}
    inertia = data["parameters"]["model.inertia"]
    assert inertia["value"] == pytest.approx(TRUTH["inertia"], rel=0.01)
    assert inertia["ci95"][0] <= inertia["value"] <= inertia["ci95"][1]
    assert set(data["parameters"]) == {"model.inertia", "model.friction", "model.force_scale",
                                       "model.tau_fill", "model.tau_vent"}
    assert data["residuals"]["after"]["theta_rad"] < data["residuals"]["before"]["theta_rad"]
    assert [f["held_out"] for f in data["validation"]["folds"]] == ["excite", "throw"]
    fitted = yaml.safe_load(out.read_text())
    assert list(fitted) == ["/**/pam_planner"]
    model = fitted["/**/pam_planner"]["ros__parameters"]["model"]
    assert model["friction"] == pytest.approx(TRUTH["friction"], rel=0.01)
    assert "Never give it to the plant" in out.read_text()
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.endswith("_identify")
    assert {"identification.json", "table.md", "planner_params.yaml", "fit_excite.png",
            "fit_throw.png"} <= {p.name for p in folder.iterdir()}
    assert (folder / "planner_params.yaml").read_text() == out.read_text()
    assert (folder / "fit_throw.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_identify_reports_a_table_and_the_unexcited_parameter(records, tmp_path, capsys):
    code = main(["identify", str(records[1]), "--no-plots", "--record-dir", str(tmp_path)])
    captured = capsys.readouterr()
    assert code == 0
    lines = captured.out.splitlines()
    assert lines[0].split() == ["parameter", "current", "fitted", "95", "%", "CI", "change"]
    (vent,) = [line for line in lines if line.startswith("model.tau_vent ")]
    assert "not excited" in vent
    assert any(line.startswith("warning: model.tau_vent is not excited") for line in lines)
    assert "held-out" not in captured.out  # one record: nothing to hold out


@pytest.mark.parametrize("args,needle", [
    (["identify", "/nonexistent/record"], "cannot read"),
    (["identify", "x", "--fit", "mass"], "invalid choice"),
    (["identify", "x", "--segment", "0"], "--segment"),
    (["identify", "x", "--out", "fitted.txt"], ".yaml"),
    (["excite", "--pulses", "-2"], "--pulses"),
    (["excite", "--retries", "-1"], "--retries"),
    (["experiment", "--planner-params", "/nonexistent.yaml"], "cannot read"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, capsys, tmp_path):
    assert main([*args, *(["--record-dir", str(tmp_path)] if args[0] != "excite" else [])]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], captured.err
    assert list(tmp_path.iterdir()) == []


def test_an_experiment_folder_stands_for_its_chosen_records(tmp_path):
    trials = [{"mode": m, "preset": p, "execution": e, "record": f"throws/{m}-{p}-{e}"}
              for m in ("pressure", "torque") for p in ("mild", "hardware_like")
              for e in ("feedforward", "feedback")]
    (tmp_path / "experiment.json").write_text(json.dumps({"trials": trials}))
    chosen = expand_records([str(tmp_path)], presets=["mild"], executions=["feedforward"])
    assert chosen == [tmp_path / "throws/pressure-mild-feedforward",
                      tmp_path / "throws/torque-mild-feedforward"]
    with pytest.raises(ValueError, match="different arms"):
        expand_records([str(tmp_path)], executions=["feedforward"])
    with pytest.raises(ValueError, match="no throw record"):
        expand_records([str(tmp_path)], presets=["nominal"])
    assert expand_records(["some/record"]) == [Path("some/record")]


# ---------------------------------------------------------------------------- yardsticks

def test_the_realized_cost_is_the_plans_cost_on_what_the_plant_did():
    spec = throw_spec(BASE, "pressure")
    commands = throw_like(PERIOD, spec.horizon)
    states, tau_p = run_plant(BASE, VISCOUS, commands)
    record = record_from_arrays("r", INTEGRATION.period, states, commands, tau_p)
    realized = realized_cost(record, spec.data)
    terms = cost_terms(states, commands, spec.data)
    assert realized["cost"] == pytest.approx(float(np.sum(terms)))
    assert realized["cost_terms"]["via"] == pytest.approx(terms[2])
    # Torque mode: the PAM effort is the plant's own torque, not the model's prediction.
    torque = throw_spec(BASE, "torque")
    # The model's PAM effort on the true states (the sensor's noise is not the physics').
    true_states, _ = run_plant(BASE, {**VISCOUS, "mismatch.pressure_noise_pa": 0.0}, commands)
    modelled = cost_terms(true_states, commands, torque.data)
    realized = realized_cost(record, torque.data)
    effort = torque.data.dt * torque.data.cost.w_pam * np.sum(tau_p ** 2)
    assert realized["cost_terms"]["effort_pam"] == pytest.approx(effort)
    assert realized["cost_terms"]["effort_pam"] == pytest.approx(0.92 ** 2 * modelled[0],
                                                                 rel=0.05)
    short = record_from_arrays("r", INTEGRATION.period, states[:101], commands[:100])
    with pytest.raises(ValueError, match="steps"):
        realized_cost(short, spec.data)


def test_the_oracle_plans_with_the_plants_truth_and_is_cached(tmp_path, monkeypatch):
    truth = X.oracle_params(BASE, "hardware_like")
    assert truth.model["model.inertia"] == pytest.approx(0.272 * 1.2)
    assert truth.model["model.friction"] == pytest.approx(0.169 * 1.5)
    assert truth.model["model.force_scale"] == pytest.approx(0.9)
    assert truth.planner == BASE.planner
    planned = []
    states = np.zeros((751, 3))
    states[100, 0] = -0.692  # past the plant's hard stop at -0.65 rad

    class FakePlan:  # planning takes minutes: the oracle's bookkeeping is tested here
        def __init__(self, params, mode, progress=None, cancel=None):
            planned.append((params.model["model.inertia"], mode, params.planner["cost.w_range"]))
            self.solution = SimpleNamespace(status="converged")
            self.range_weight = None
            self.x = states.copy()
            if params.planner["cost.w_range"] >= 3e6:  # the second raise stays inside
                self.x[100, 0] = -0.62
            self.u = np.zeros((750, 2))

        def summary(self):
            return {"cost": 980.0, "cost_terms": {}, "via_error": {"theta": 0.0,
                                                                   "theta_dot": -0.19},
                    "final_error": {"theta": 0.072, "theta_dot": 0.0}, "converged": True,
                    "status": "converged", "solve_time_s": 1.0, "sum_P_MPa": 1.0,
                    "sum_abs_tau_m_Nm": 1.0, "strategy": {"chosen": "motor_only"}}

    import pam_hybrid_control.throw.cold_start as cold_start
    monkeypatch.setattr(cold_start, "plan_throw", FakePlan)
    first = X.oracle_plan(BASE, "hardware_like", "torque", tmp_path)
    again = X.oracle_plan(BASE, "hardware_like", "torque", tmp_path)
    # Past the stops, then inside them with the range weight raised twice; the second
    # call came from the cache.
    assert planned == [(pytest.approx(0.3264), "torque", 1e5),
                       (pytest.approx(0.3264), "torque", 1e6),
                       (pytest.approx(0.3264), "torque", 3e6)]
    assert not first["cached"] and again["cached"]
    assert first["inside_stops"] and first["range_weight"] == 3e6
    assert first["theta_range"] == [-0.62, 0.0]
    assert first["unconstrained"]["theta_range"] == [-0.692, 0.0]
    assert first["stops"] == [pytest.approx(-0.65), pytest.approx(1.65)]
    # J* is the in-stops plan's cost under the planner's own cost (w_range 1e5), as J_exec is.
    inside = states.copy()
    inside[100, 0] = -0.62
    own = cost_terms(inside, np.zeros((750, 2)), throw_spec(X.oracle_params(BASE, "hardware_like"),
                                                            "torque").data)
    assert again["cost"] == first["cost"] == pytest.approx(float(np.sum(own)))
    assert first["unconstrained"]["cost"] == pytest.approx(
        float(np.sum(cost_terms(states, np.zeros((750, 2)), throw_spec(
            X.oracle_params(BASE, "hardware_like"), "torque").data))))
    assert "yes, with `cost.w_range` 3e+06" in X.oracle_markdown([first])
    X.oracle_plan(BASE, "mild", "torque", tmp_path)  # another truth: planned
    X.oracle_plan(apply_overrides(BASE, {"cost.torque.w_pam": 11.0}), "hardware_like",
                  "torque", tmp_path)  # another cost: planned
    assert len(planned) == 3 + 2 * 3
    rows = X.aggregate([dict(X.trial_result("torque", "hardware_like", "feedforward", 0, 0,
                                            {"complete": True}, {"cost": 900.0}),
                             realized_cost=1000.0)])
    X.attach_oracles(rows, [first])
    assert rows[0]["oracle_cost"] == first["cost"] and rows[0]["plan_cost"] == 900.0
    assert rows[0]["realized_to_oracle"] == pytest.approx(1000.0 / first["cost"])
    assert {"realized_cost", "oracle_cost"} <= set(json.loads(X.json_rows(rows))[0])


def test_a_refused_throw_is_an_incomplete_trial_with_the_predicted_miss():
    answer = {"error": "the targets are out of reach: ...", "cost": 981.0,
              "via_error": {"theta": 0.001, "theta_dot": -0.19},
              "final_error": {"theta": 0.071, "theta_dot": 0.01}}
    trial = X.refused_result("pressure", "hardware_like", "feedforward", 0, 0, answer)
    assert not trial["complete"] and trial["refused"]
    assert trial["incomplete_reason"].startswith("refused: the targets are out of reach")
    assert trial["planned_final_error"] == {"theta": 0.071, "theta_dot": 0.01}
    assert trial["plan_cost"] == 981.0 and trial["mean_abs_error_theta_rad"] is None
    (row,) = X.aggregate([trial])
    assert row["refused_trials"] == 1 and row["planned_final_error"]["theta"] == 0.071
