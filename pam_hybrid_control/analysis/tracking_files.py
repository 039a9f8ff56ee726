"""What a tracked throw adds to its record folder: tracking.csv and tracking.png.

The record (:class:`pam_hybrid_control.recording.record.ThrowRecord`) writes whatever
files it is given; this module makes the monitor's from a tracker's
:meth:`~pam_hybrid_control.analysis.tracking.ThrowTracker.rows` and summary. The
figure uses matplotlib's Agg canvas without pyplot (no global state: safe in the
monitor's writer thread) and is imported only when a record is finalised.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

from pam_hybrid_control.analysis.tracking import CSV_COLUMNS
from pam_hybrid_control.recording.record import csv_bytes

__all__ = ["TRACKING_CSV", "TRACKING_PNG", "tracking_files", "tracking_png"]

TRACKING_CSV = "tracking.csv"  # one row per plan step (CSV_COLUMNS, units in the names)
TRACKING_PNG = "tracking.png"  # plan vs measured angle, pressure, torques and error


def tracking_files(summary: dict[str, Any], rows: Sequence[dict[str, Any]]
                   ) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The record files of a throw (name -> bytes) and its summary, which gains a
    ``plot_error`` when the figure could not be drawn (the CSV is written anyway)."""
    files = {TRACKING_CSV: csv_bytes(CSV_COLUMNS, rows)}
    png, plot_error = tracking_png(rows, summary)
    if png is not None:
        files[TRACKING_PNG] = png
    if plot_error:
        summary = dict(summary, plot_error=plot_error)
    return summary, files


def tracking_png(rows: Sequence[dict[str, Any]], summary: dict[str, Any]
                 ) -> tuple[bytes | None, str | None]:
    """tracking.png as bytes, or (None, why) if matplotlib is missing or drawing failed."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        return None, f"matplotlib unavailable: {err}"
    try:
        def col(name: str) -> list[float]:
            return [float("nan") if r.get(name) is None else r[name] for r in rows]

        t = col("t_s")
        fig = Figure(figsize=(9.0, 10.0), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(4, 1, sharex=True)
        axes[0].plot(t, col("theta_planned_rad"), "k--", label="planned")
        axes[0].plot(t, col("theta_measured_rad"), "C0", label="measured")
        axes[0].set_ylabel("theta [rad]")
        axes[1].plot(t, col("P_planned_MPa"), "k--", label="P planned")
        axes[1].plot(t, col("P_measured_MPa"), "C1", label="P measured")
        axes[1].plot(t, col("P_ref_commanded_MPa"), "C2", lw=0.8, label="P_ref commanded")
        axes[1].set_ylabel("pressure [MPa]")
        axes[2].plot(t, col("tau_m_planned_Nm"), "k--", label="tau_m planned")
        axes[2].plot(t, col("tau_m_applied_Nm"), "C3", label="tau_m applied")
        axes[2].plot(t, col("tau_p_planned_Nm"), "k:", label="tau_p planned")
        axes[2].plot(t, col("tau_p_measured_Nm"), "C4", label="tau_p measured")
        axes[2].set_ylabel("torque [N m]")
        axes[3].plot(t, [v * 1e3 for v in col("error_theta_rad")], "C5")
        axes[3].set_ylabel("e_theta [mrad]")
        axes[3].set_xlabel("time since start [s]")
        for ax in axes[:3]:
            ax.legend(loc="best", fontsize="small")
        for ax in axes:
            ax.grid(True, alpha=0.3)
        mean = summary.get("mean_abs_error_theta_rad")
        fig.suptitle(f"throw {summary.get('throw_id')} ({summary.get('mode')}, "
                     f"{summary.get('execution')}): mean |e_theta| = "
                     + (f"{mean * 1e3:.3f} mrad" if mean is not None else "n/a")
                     + ("" if summary.get("complete") else "  [incomplete]"))
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
        return buffer.getvalue(), None
    except Exception as err:  # a plotting bug must not cost the record
        return None, f"plot failed: {type(err).__name__}: {err}"
