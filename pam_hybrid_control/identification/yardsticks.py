"""Yardsticks of an executed throw: its realized cost, and the oracle's parameters.

* The **realized cost** J_exec is the plan's cost (its terms, weights and targets)
  evaluated on what the plant did: the measured states and the commands it applied,
  from the record. The PAM effort of torque mode is the plant's own PAM torque (the
  record's measured tau_p), not the model's prediction of it, so that J_exec is what
  the throw cost on that plant whatever model planned it.
* The **oracle** plans once with the plant's true parameters (:func:`true_params`):
  its cost J* is the best any plan can do on that plant, the yardstick of J_exec.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pam_hybrid_control.config.params import Params, apply_overrides
from pam_hybrid_control.identification.parameters import model_overrides
from pam_hybrid_control.identification.records import Record
from pam_hybrid_control.model.arm import ArmModel
from pam_hybrid_control.throw.cost import COST_TERM_NAMES, MODE_TORQUE, cost_terms
from pam_hybrid_control.throw.problem import ThrowData


def _filled(values: np.ndarray, what: str, record: Record) -> tuple[np.ndarray, int]:
    """``values`` with missing samples interpolated linearly; (array, how many)."""
    missing = ~np.isfinite(values)
    if missing.all():
        raise ValueError(f"record {record.name}: no measured {what}")
    if not missing.any():
        return values, 0
    k = np.arange(values.size)
    out = values.copy()
    out[missing] = np.interp(k[missing], k[~missing], values[~missing])
    return out, int(missing.sum())


def realized_cost(record: Record, data: ThrowData) -> dict[str, Any]:
    """J_exec of ``record`` under the plan's cost ``data`` (the throw's
    :class:`ThrowData`): {"cost", "cost_terms": {name: value}, "interpolated_samples"}.
    Raises ValueError if the record's grid is not the plan's."""
    horizon = round(record.duration / data.dt)
    if abs(record.period - data.dt) > 1e-9 or record.horizon != horizon or \
            not 0 <= data.cost.via_index <= record.horizon:
        raise ValueError(f"record {record.name}: {record.horizon} steps of "
                         f"{record.period:g} s, the plan's cost is for steps of {data.dt:g} s "
                         f"with the via point at step {data.cost.via_index}")
    theta, a = _filled(record.theta, "angle", record)
    theta_dot, b = _filled(record.theta_dot, "velocity", record)
    pressure, c = _filled(record.pressure, "pressure", record)
    states = np.column_stack([theta, theta_dot, pressure])
    terms = cost_terms(states, np.ascontiguousarray(record.commands), data)
    interpolated = max(a, b, c)
    if data.cost.mode == MODE_TORQUE:
        tau_p, d = _filled(record.tau_p, "PAM torque", record)
        # The measured muscle torque, not the model's, is the torque-mode effort.
        effort = COST_TERM_NAMES.index("effort_pam")
        terms[effort] = data.dt * data.cost.w_pam * float(np.sum(tau_p ** 2))
        interpolated = max(interpolated, d)
    return {"cost": float(np.sum(terms)),
            "cost_terms": {name: float(v) for name, v in zip(COST_TERM_NAMES, terms,
                                                             strict=True)},
            "interpolated_samples": interpolated}


def true_params(params: Params, plant_arm: ArmModel,
                extra: Mapping[str, Any] | None = None) -> Params:
    """``params`` with the model section set to the plant's truth ``plant_arm`` (the
    model with the plant's mismatch applied): what the oracle plans with. ``extra``:
    further overrides (e.g. a raised tolerance)."""
    return apply_overrides(params, {**model_overrides(plant_arm), **(extra or {})})
