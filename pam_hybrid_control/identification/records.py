"""A throw's record as arrays on the plan's grid: what the plant applied and measured.

A record folder (as the monitor writes it) holds ``tracking.csv``, one row per plan
step k = 0..N with the measured state and the commands in force, and
``summary.json``. This module reads the columns it needs by name (the file format
is the contract; units are in the names) into a :class:`Record`.

The applied commands are those in force at each tick, as the monitor reconstructs
them from the commands it saw (the plant's held-command rule); what the monitor
cannot see, the plant's own safe state after a command timeout or a clock jump,
makes a record unusable for identification (:func:`load_record` says so).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

TRACKING_CSV = "tracking.csv"
SUMMARY_JSON = "summary.json"
# Columns of tracking.csv read here (the monitor's names, units in them).
COLUMNS = {"t": "t_s", "theta": "theta_measured_rad", "theta_dot": "theta_dot_measured_rad_s",
           "pressure": "P_measured_MPa", "p_ref": "P_ref_commanded_MPa",
           "tau_m": "tau_m_applied_Nm", "tau_p": "tau_p_measured_Nm",
           "theta_planned": "theta_planned_rad"}
# Plant counters whose increase during a throw means it applied something else than
# the commands the record shows.
HIDDEN_INTERVENTIONS = {"command_timeouts": "the plant timed out waiting for commands "
                                            "(its safe state is not in the commands)",
                        "clock_jumps": "the plant skipped time",
                        "resets": "the plant was reset mid-throw",
                        "late_commands": "the plant applied commands at later ticks than "
                                         "their stamps (they arrived late)"}


class RecordError(ValueError):
    """A record folder that cannot be used (missing file, column, or a plant that
    applied what the record does not show)."""


@dataclass(frozen=True)
class Record:
    """One throw on its grid: N control steps of ``period`` [s].

    States (N+1,) at the ticks k = 0..N, NaN where not measured: ``theta`` [rad],
    ``theta_dot`` [rad/s], ``pressure`` [MPa, measured, with the sensor's noise],
    ``tau_p`` [N m, the plant's PAM torque]. Commands (N,) in force over step k:
    ``p_ref`` [MPa], ``tau_m`` [N m]. ``summary``: the monitor's summary.json ({}
    if absent).
    """

    name: str
    period: float
    theta: np.ndarray
    theta_dot: np.ndarray
    pressure: np.ndarray
    tau_p: np.ndarray
    p_ref: np.ndarray
    tau_m: np.ndarray
    theta_planned: np.ndarray
    summary: dict[str, Any] = field(default_factory=dict)
    path: str = ""

    @property
    def horizon(self) -> int:
        return int(self.p_ref.shape[0])

    @property
    def duration(self) -> float:
        """s, the N steps."""
        return self.horizon * self.period

    @property
    def mode(self) -> str:
        return str(self.summary.get("mode") or "")

    @property
    def execution(self) -> str:
        return str(self.summary.get("execution") or "")

    @property
    def commands(self) -> np.ndarray:
        """(N, 2) [MPa, N m]: the model's input u_k."""
        return np.column_stack([self.p_ref, self.tau_m])

    def measured_state(self, k: int) -> np.ndarray:
        """x_k measured (3,) [rad, rad/s, MPa] (NaN where not measured)."""
        return np.array([self.theta[k], self.theta_dot[k], self.pressure[k]])


def _read_columns(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            names = reader.fieldnames or []
            missing = [c for c in COLUMNS.values() if c not in names]
            if missing:
                raise RecordError(f"{path}: no column {missing[0]!r}")
            rows = list(reader)
    except OSError as err:
        raise RecordError(f"cannot read {path}: {err.strerror}") from None
    if len(rows) < 2:
        raise RecordError(f"{path}: {len(rows)} rows, a throw needs at least 2")

    def number(text: str | None) -> float:
        try:
            return float(text) if text not in ("", None) else math.nan
        except ValueError:
            return math.nan

    return {key: np.array([number(r[column]) for r in rows])
            for key, column in COLUMNS.items()}


def load_record(path: str | Path, allow_incomplete: bool = True) -> Record:
    """The record in folder ``path`` (or its tracking.csv). Raises RecordError for a
    folder without tracking.csv, a missing column, too few rows, a throw during
    which the plant intervened unseen (:data:`HIDDEN_INTERVENTIONS`) or whose commands
    the monitor did not all see; an incomplete
    throw (samples missing, aborted) is used as far as it was measured unless
    ``allow_incomplete`` is false."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    columns = _read_columns(folder / TRACKING_CSV)
    summary: dict[str, Any] = {}
    try:
        summary = json.loads((folder / SUMMARY_JSON).read_text())
    except OSError:
        pass
    except ValueError as err:
        raise RecordError(f"{folder / SUMMARY_JSON}: not JSON ({err})") from None
    for counter, why in HIDDEN_INTERVENTIONS.items():
        if summary.get(counter):
            raise RecordError(f"{folder}: {why} during this throw; its commands are not what "
                              "the plant applied")
    if not allow_incomplete and summary and not summary.get("complete"):
        raise RecordError(f"{folder}: incomplete throw ({summary.get('incomplete_reason')})")
    t = columns["t"]
    seen, sent = summary.get("motor_commands"), len(t) - 1
    if summary.get("end_reason") == "finished" and seen is not None and seen < sent:
        # A stream that ran to its end sent a command per step: the monitor lost some, so
        # its reconstruction of what the plant held is wrong somewhere.
        raise RecordError(f"{folder}: the monitor saw {seen} of the {sent} motor commands; "
                          "the commands in force are not known at every step")
    steps = np.diff(t)
    if not np.all(np.isfinite(steps)) or np.any(steps <= 0):
        raise RecordError(f"{folder}: column t_s is not increasing")
    period = float(summary.get("period") or np.median(steps))
    horizon = len(t) - 1
    # Before the first command seen the plant holds zero (it starts from a reset).
    p_ref = np.nan_to_num(columns["p_ref"][:horizon], nan=0.0)
    tau_m = np.nan_to_num(columns["tau_m"][:horizon], nan=0.0)
    return Record(name=folder.name, period=period, theta=columns["theta"],
                  theta_dot=columns["theta_dot"], pressure=columns["pressure"],
                  tau_p=columns["tau_p"], p_ref=p_ref, tau_m=tau_m,
                  theta_planned=columns["theta_planned"], summary=summary,
                  path=str(folder))


def record_from_arrays(name: str, period: float, states: np.ndarray, commands: np.ndarray,
                       tau_p: np.ndarray | None = None,
                       summary: dict[str, Any] | None = None) -> Record:
    """A :class:`Record` from measured states (N+1, 3) and applied commands (N, 2)
    (a simulation, a test)."""
    states, commands = np.asarray(states, float), np.asarray(commands, float)
    if states.shape[0] != commands.shape[0] + 1 or states.shape[1:] != (3,) \
            or commands.shape[1:] != (2,):
        raise ValueError(f"states (N+1, 3) and commands (N, 2), got {states.shape} and "
                         f"{commands.shape}")
    n_points = states.shape[0]
    return Record(name=name, period=float(period), theta=states[:, 0].copy(),
                  theta_dot=states[:, 1].copy(), pressure=states[:, 2].copy(),
                  tau_p=np.full(n_points, np.nan) if tau_p is None else np.asarray(tau_p),
                  p_ref=commands[:, 0].copy(), tau_m=commands[:, 1].copy(),
                  theta_planned=np.full(n_points, np.nan), summary=dict(summary or {}))
