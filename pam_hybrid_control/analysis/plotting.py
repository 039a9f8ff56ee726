"""Figures of planned throws (matplotlib, Agg backend: no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from pam_hybrid_control.model.arm import P_REF, PRESSURE, TAU_MOTOR, THETA  # noqa: E402
from pam_hybrid_control.recording.files import atomic_write_with  # noqa: E402
from pam_hybrid_control.throw.cold_start import Plan  # noqa: E402

MODE_COLORS = {"pressure": "tab:blue", "torque": "tab:red"}


def plot_plans(plans: list[Plan], path: str | Path, title: str = "") -> Path:
    """The paper's Fig. 4 layout: angle with targets, P and P_ref, tau_p, tau_m,
    every plan overlaid. Writes a PNG at ``path`` (atomically) and returns it."""
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    for plan in plans:
        t_x = np.arange(plan.horizon + 1) * plan.period
        t_u = np.arange(plan.horizon) * plan.period
        color = MODE_COLORS.get(plan.mode, None)
        label = f"{plan.mode} (J = {plan.solution.cost:.3f})"
        axes[0].plot(t_x, plan.x[:, THETA], color=color, label=label)
        axes[1].plot(t_x, plan.x[:, PRESSURE], color=color, label=f"{plan.mode}: P")
        axes[1].plot(t_u, plan.u[:, P_REF], color=color, ls=":", lw=1,
                     label=f"{plan.mode}: P_ref")
        axes[2].plot(t_x, plan.pam_torque(), color=color, label=plan.mode)
        axes[3].plot(t_u, plan.u[:, TAU_MOTOR], color=color, label=plan.mode)
    if plans:
        c, dt = plans[0].spec.data.cost, plans[0].period
        axes[0].plot([c.via_index * dt], [c.via_theta], "k^", label="via target")
        axes[0].plot([plans[0].horizon * dt], [c.final_theta], "kv", label="final target")
    labels = ("angle θ [rad]", "pressure [MPa]", "PAM torque τ_p [N·m]", "motor torque τ_m [N·m]")
    for ax, label in zip(axes, labels, strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "Planned throws")
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write a figure as a PNG at ``path`` atomically (never a half-written PNG) and close it."""
    try:
        return atomic_write_with(path, lambda handle: fig.savefig(handle, dpi=110, format="png"))
    finally:
        plt.close(fig)
