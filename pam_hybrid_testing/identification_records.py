"""Synthetic records for the identification tests: commands run on the simulated plant
(no ROS), and record folders written as the monitor writes them."""

import csv
import io
import json
from pathlib import Path

import numpy as np

from pam_hybrid_control.analysis.tracking import CSV_COLUMNS, ThrowPlan, ThrowTracker
from pam_hybrid_control.config.params import Params, apply_overrides
from pam_hybrid_sim.plant import Plant


def run_plant(base: Params, overrides: dict, commands: np.ndarray, seed: int = 0):
    """Commands (N, 2) on the simulated plant, stamped for its ticks: measured states
    (N+1, 3) with the pressure sensor's noise, and the plant's PAM torque (N+1,)."""
    plant = Plant.from_params(apply_overrides(base, {**overrides, "seed": seed}))
    t0, dt = plant.time_ns, plant.config.period_ns
    samples = [plant.sample]
    for k, (p_ref, tau_m) in enumerate(commands):
        plant.command_pressure(None, p_ref, stamp_ns=t0 + k * dt)
        plant.command_torque(None, tau_m, stamp_ns=t0 + k * dt)
        samples.append(plant.tick())
    states = np.array([[s.theta, s.theta_dot, s.pressure] for s in samples])
    return states, np.array([s.tau_p for s in samples])


def throw_like(period: float, n: int = 750) -> np.ndarray:
    """A throw's kind of commands: the motor swinging the arm, a terminal valve burst
    (the muscle never vents inside the horizon)."""
    t = np.arange(n) * period
    commands = np.zeros((n, 2))
    commands[:, 1] = 1.5 * np.sin(2 * np.pi * 0.8 * t) * np.minimum(1.0, t)
    commands[n - 50:, 0] = 0.8
    return commands


def write_record(folder: Path, base: Params, commands: np.ndarray, states: np.ndarray,
                 tau_p: np.ndarray, summary_extra: dict | None = None,
                 drop: tuple | set = ()) -> Path:
    """A record folder as the monitor writes it: the tracker fed with the commands and
    the samples, its rows as tracking.csv and its summary as summary.json."""
    n = commands.shape[0]
    period = base.model["model.control_period"]
    plan = ThrowPlan("t0", "pressure", "feedforward", 100.0, period, n, n // 2, (0.0, 0.0),
                     (0.0, 0.0), np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1),
                     np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1))
    tracker = ThrowTracker(plan, base.model["model.tau_motor_max"])
    for k in range(n + 1):
        stamp = 100.0 + k * period
        if k < n:
            tracker.add_pressure_command(stamp, commands[k, 0])
            tracker.add_motor_command(stamp, commands[k, 1])
        if k in drop:
            continue
        tracker.add_joint_state(stamp, states[k, 0], states[k, 1],
                                tau_p[k] + (commands[k, 1] if k < n else 0.0))
        tracker.add_pressure(stamp, states[k, 2])
    tracker.close("finished")
    folder.mkdir(parents=True)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(CSV_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for row in tracker.rows():
        writer.writerow({k: "" if v is None else repr(v) if isinstance(v, float) else v
                         for k, v in row.items() if k in CSV_COLUMNS})
    (folder / "tracking.csv").write_text(text.getvalue())
    (folder / "summary.json").write_text(json.dumps({**tracker.summary(),
                                                     **(summary_extra or {})}))
    return folder
