"""``pam-hybrid identify RECORD [RECORD ...]``: fit the model to recorded throws.

A RECORD is a throw's record folder (as the monitor writes it) or an experiment
folder, which stands for its throw records (``--preset``, ``--execution`` and
``--mode`` select among them; records of different plant presets are refused: they
are different arms). The fit is :func:`pam_hybrid_control.identification.fit.identify`
from the current model (``--params``, with ``--planner-params`` overlays on top: the
model the planner plans with).

Everything goes into ``<record_dir>/<UTC>_identify/`` (built hidden, renamed when
complete):

    identification.json   what --json prints: parameters, residuals, validation, records
    table.md              the parameter table, the residuals, the held-out check
    planner_params.yaml   the fitted model as a planner params file
    fit_<record>.png      per record: measured vs simulated angle, velocity and pressure,
                          with the current model and with the fitted one

``--out FILE`` writes the planner params file there too. It holds the pam_planner
node's section only (keyed ``/**/pam_planner``): give it to the planner, never to
the plant, whose mismatch preset is relative to the model of the main params file.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from pam_hybrid_control.config.params import Params, load_params
from pam_hybrid_control.identification.fit import FitOptions, Identification, identify
from pam_hybrid_control.identification.parameters import DEFAULT_FIT
from pam_hybrid_control.identification.planner_file import (
    planner_params_text,
    with_planner_overlays,
)
from pam_hybrid_control.identification.records import Record, load_record
from pam_hybrid_control.identification.simulate import Integration, simulate
from pam_hybrid_control.model.arm import PRESSURE, THETA, THETA_DOT, arm_model_from_params
from pam_hybrid_control.recording.files import atomic_write, atomic_write_with
from pam_hybrid_control.recording.record import record_name
from pam_hybrid_control.tools.experiment import ExperimentFolder
from pam_hybrid_msgs_py.wire import to_json

PLANNER_PARAMS = "planner_params.yaml"
TRAP = ("For the planner only (pam_planner: --params-file after the main one). Never give "
        "it to the plant: its mismatch preset is relative to the model of the main params "
        "file, so the plant would apply the mismatch on top of the fitted truth.")


@dataclass
class IdentifyConfig:
    """What ``pam-hybrid identify`` does (see the module doc)."""

    records: tuple[str, ...]
    fit: tuple[str, ...] = DEFAULT_FIT
    params_file: str | None = None
    planner_params: tuple[str, ...] = ()
    presets: tuple[str, ...] = ()
    executions: tuple[str, ...] = ()
    modes: tuple[str, ...] = ()
    options: FitOptions = FitOptions()
    validate: bool = True
    out: str | None = None
    record_dir: str = "runs"
    plots: bool = True


# ----------------------------------------------------------------------------- records

def expand_records(paths: Sequence[str], presets: Sequence[str] = (),
                   executions: Sequence[str] = (), modes: Sequence[str] = ()) -> list[Path]:
    """Record folders from ``paths``: a record folder as it is; an experiment folder as
    its throws' records that match the filters (ValueError if they come from several
    plant presets, or none match)."""
    out: list[Path] = []
    for path in map(Path, paths):
        index = path / "experiment.json"
        if not index.is_file():
            out.append(path)
            continue
        trials = json.loads(index.read_text()).get("trials", [])
        chosen = [t for t in trials if t.get("record")
                  and (not presets or t.get("preset") in presets)
                  and (not executions or t.get("execution") in executions)
                  and (not modes or t.get("mode") in modes)]
        if not chosen:
            raise ValueError(f"{path}: no throw record matches --preset/--execution/--mode")
        plants = sorted({str(t.get("preset")) for t in chosen})
        if len(plants) > 1:
            raise ValueError(f"{path}: records from the plant presets {', '.join(plants)} "
                             "are different arms; choose one with --preset")
        out += [path / t["record"] for t in chosen]
    return out


def current_model(config: IdentifyConfig) -> Params:
    """The model the fit starts from and is compared against: the params file with the
    planner overlays on top (what the planner plans with)."""
    return with_planner_overlays(load_params(config.params_file), config.planner_params)


# ----------------------------------------------------------------------------- output

def result_json(result: Identification, folder: Path | None = None,
                planner_file: Path | None = None) -> dict[str, Any]:
    """The ``--json`` object: parameters by YAML key, residuals, validation, records."""
    return {"parameters": result.parameters(), "residuals": result.residuals,
            "validation": result.validation, "records": result.records,
            "warnings": result.warnings, "elapsed_s": result.elapsed_s,
            "output": str(folder) if folder else None,
            "planner_params": str(planner_file) if planner_file else None}


def _value(value: float) -> str:
    return f"{value:.5g}" if math.isfinite(value) else "inf"


def _change(change: float) -> str:
    return "n/a" if not math.isfinite(change) else f"{change * 100:+.2f} %"


def parameter_table(result: Identification) -> list[list[str]]:
    """Rows of the parameter table: key, current, fitted, 95 % CI, change, note."""
    rows = []
    for e in result.estimates.values():
        note = "" if e.excited else f"not excited (fit gave {_value(e.fitted)}): kept"
        rows.append([e.key, _value(e.current), _value(e.value),
                     f"[{_value(e.ci95[0])}, {_value(e.ci95[1])}]", _change(e.change), note])
    return rows


_RESIDUAL_ROWS = (("theta_rad", "angle, segment predictions, RMS [mrad]", 1e3),
                  ("theta_dot_rad_s", "velocity, segment predictions, RMS [rad/s]", 1.0),
                  ("pressure_mpa", "pressure, open loop, RMS [kPa]", 1e3),
                  ("open_loop_mean_abs_error_theta_rad", "angle, open loop, mean |e| [mrad]",
                   1e3),
                  ("open_loop_max_abs_error_theta_rad", "angle, open loop, max |e| [mrad]", 1e3))


def _figure(value: float | None, scale: float) -> str:
    return "n/a" if value is None else f"{value * scale:.4g}"


def residual_table(before: dict[str, Any], after: dict[str, Any]) -> list[list[str]]:
    return [[label, _figure(before.get(key), scale), _figure(after.get(key), scale)]
            for key, label, scale in _RESIDUAL_ROWS]


def _markdown(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _aligned(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
              for r in rows]
    return "\n".join(lines)


PARAMETER_HEADERS = ("parameter", "current", "fitted", "95 % CI", "change", "")
RESIDUAL_HEADERS = ("residual", "current model", "fitted model")


def report(result: Identification, markdown: bool = False) -> str:
    """The table, the residuals, the held-out check and the warnings as text."""
    table = _markdown if markdown else _aligned
    parts = [table(PARAMETER_HEADERS, parameter_table(result)), "",
             table(RESIDUAL_HEADERS, residual_table(result.residuals["before"],
                                                    result.residuals["after"]))]
    if result.validation:
        parts += ["", "held-out check (leave one out: fitted on the others, predicting this "
                  "record):"]
        rows = [[f["held_out"], _figure(f["before"]["open_loop_mean_abs_error_theta_rad"], 1e3),
                 _figure(f["after"]["open_loop_mean_abs_error_theta_rad"], 1e3),
                 _figure(f["before"]["theta_rad"], 1e3), _figure(f["after"]["theta_rad"], 1e3)]
                for f in result.validation["folds"]]
        parts.append(table(("record held out", "open loop mean |e| [mrad], current",
                            "fitted", "segments RMS [mrad], current", "fitted"), rows))
    parts += [""] + [f"warning: {w}" for w in result.warnings]
    records = ", ".join(f"{r['name']} ({r['mode'] or '?'}, {r['execution'] or '?'}, "
                        f"{r['duration_s']:.2f} s)" for r in result.records)
    parts.append(f"{len(result.records)} record(s): {records}; fitted in "
                 f"{result.elapsed_s:.1f} s")
    return "\n".join(parts).rstrip() + "\n"


def planner_file_text(result: Identification, sources: Sequence[str]) -> str:
    """The planner params file of the fitted model, with its provenance in comments."""
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    comments = [f"pam-hybrid identify, {stamp}, from: {', '.join(sources)}", TRAP]
    for e in result.estimates.values():
        status = "" if e.excited else " (not excited by the records: the current value)"
        unit = f" {e.unit}" if e.unit else ""
        comments.append(f"{e.key}: {_value(e.value)}{unit}, 95 % CI "
                        f"[{_value(e.ci95[0])}, {_value(e.ci95[1])}]{status}")
    return planner_params_text(result.overrides(), comments)


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "-", name)


def plot_record(record: Record, before: np.ndarray, after: np.ndarray, path: Path) -> Path:
    """Measured vs simulated (open loop, current and fitted model) angle, velocity and
    pressure of one record, with the angle errors underneath. Writes a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.arange(record.horizon + 1) * record.period
    fig = Figure(figsize=(9.0, 10.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    channels = ((record.theta, THETA, "angle θ [rad]", 1.0),
                (record.theta_dot, THETA_DOT, "velocity θ̇ [rad/s]", 1.0),
                (record.pressure, PRESSURE, "pressure P [MPa]", 1.0))
    for ax, (measured, index, label, scale) in zip(axes, channels, strict=False):
        ax.plot(t, measured * scale, color="0.55", lw=3.0, label="measured")
        ax.plot(t, before[:, index] * scale, color="tab:red", ls="--", lw=1.1,
                label="simulated, current model")
        ax.plot(t, after[:, index] * scale, color="tab:blue", lw=1.1,
                label="simulated, fitted model")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    axes[3].plot(t, (before[:, THETA] - record.theta) * 1e3, color="tab:red", ls="--",
                 label="current model")
    axes[3].plot(t, (after[:, THETA] - record.theta) * 1e3, color="tab:blue",
                 label="fitted model")
    axes[3].set_ylabel("simulated − measured θ [mrad]")
    axes[3].set_xlabel("time since start [s]")
    axes[3].grid(alpha=0.3)
    axes[3].legend(fontsize=8, loc="best")
    fig.suptitle(f"{record.name}: measured vs simulated from the measured start (open loop)")
    return atomic_write_with(path, lambda handle: fig.savefig(handle, format="png"))


def _open_loop(arm: Any, integration: Integration, record: Record, start_pressure: float,
               delay_ticks: int) -> np.ndarray:
    commands = record.commands
    if delay_ticks:
        commands = np.vstack([np.zeros((delay_ticks, 2)), commands[:-delay_ticks]])
    x0 = np.array([record.theta[0], record.theta_dot[0], start_pressure])
    return simulate(arm, integration, integration.clip(commands), x0)


# ----------------------------------------------------------------------------- the tool

def _progress(text: str, quiet: bool) -> None:
    if not quiet:
        print(text, file=sys.stderr, flush=True)


def run_identify(config: IdentifyConfig, as_json: bool = False, quiet: bool = False) -> int:
    """``pam-hybrid identify``: fit, write the output folder (and ``--out``), print the
    report or the JSON; 0. A parameter the records do not pin is a warning (in the
    report and the JSON), not a failure. Raises ValueError / RecordError /
    ParameterError for bad input (the caller reports it)."""
    params = current_model(config)
    paths = expand_records(config.records, config.presets, config.executions, config.modes)
    records = [load_record(p) for p in paths]
    arm0 = arm_model_from_params(params.model_dict())
    integration = Integration.from_params(params)
    _progress(f"identify: {len(records)} record(s), fitting {', '.join(config.fit)}", quiet)
    result = identify(records, arm0, integration, config.fit, config.options, config.validate)
    folder = ExperimentFolder(config.record_dir, record_name("identify"))
    planner_text = planner_file_text(result, [str(p) for p in paths])
    folder.write(PLANNER_PARAMS, planner_text)
    if config.plots:
        for record, entry in zip(records, result.records, strict=True):
            before = _open_loop(arm0, integration, record, entry["start_pressure_current_mpa"],
                                config.options.delay_ticks)
            after = _open_loop(result.after, integration, record, entry["start_pressure_mpa"],
                               config.options.delay_ticks)
            plot_record(record, before, after, folder.path / f"fit_{_safe_name(record.name)}.png")
    final = folder.final
    out = Path(config.out) if config.out else None
    data = result_json(result, final, out or final / PLANNER_PARAMS)
    folder.write("identification.json", to_json(data, indent=1) + "\n")
    folder.write("table.md", report(result, markdown=True))
    final = folder.finalise()
    if out is not None:
        atomic_write(out, planner_text)
    if as_json:
        print(to_json(data))
    else:
        print(report(result), end="")
        print(f"identify record: {final}\nplanner params: {out or final / PLANNER_PARAMS}")
    return 0

