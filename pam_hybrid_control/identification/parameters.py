"""The model parameters that identification fits: names, YAML keys, how each is
fitted and which excitation pins it."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from pam_hybrid_control.model.arm import ArmModel

VALVE, ARM = "valve", "arm"  # fitted on the pressure channel / on angle and velocity


@dataclass(frozen=True)
class Fittable:
    """One parameter identification can fit.

    ``name`` is its :class:`ArmModel` field and its ``--fit`` name, ``key`` its
    dotted YAML key; ``log``: fitted as the logarithm of its ratio to the current
    value (positive parameters), else as itself (bounded below by 0); ``stage``:
    :data:`VALVE` (the pressure channel alone) or :data:`ARM` (angle and velocity).
    ``excitation`` says what a record needs for the parameter to be pinned.
    """

    name: str
    key: str
    unit: str
    log: bool
    stage: str
    excitation: str


FITTABLE: dict[str, Fittable] = {f.name: f for f in (
    Fittable("inertia", "model.inertia", "kg m^2", True, ARM,
             "motor torque changes that accelerate the arm (e.g. pam-hybrid excite's "
             "torque steps)"),
    Fittable("friction", "model.friction", "N m s/rad", True, ARM,
             "the arm moving at speed for a while (a swing, or torque steps held long "
             "enough for the velocity to build up)"),
    Fittable("force_scale", "model.force_scale", "", True, ARM,
             "the muscle pulling: pressure above its threshold (about 0.68 MPa) while the "
             "arm's response is measured (a valve burst, or pam-hybrid excite's pulses)"),
    Fittable("tau_fill", "model.tau_fill", "s", True, VALVE,
             "valve steps up inside the horizon (P_ref above the measured pressure)"),
    Fittable("tau_vent", "model.tau_vent", "s", True, VALVE,
             "a record where the muscle vents inside the horizon (P_ref well below the "
             "pressure for a few tenths of a second, e.g. pam-hybrid excite)"),
    Fittable("coulomb_friction", "model.coulomb_friction", "N m", False, ARM,
             "slow motion with velocity reversals (small torque steps that start and "
             "stop the arm)"),
)}
DEFAULT_FIT = ("inertia", "friction", "force_scale", "tau_fill", "tau_vent")


def check_fit_names(names: Iterable[str]) -> tuple[str, ...]:
    """The ``--fit`` names in the canonical order; ValueError naming an unknown one."""
    names = tuple(dict.fromkeys(names))
    unknown = [n for n in names if n not in FITTABLE]
    if unknown:
        raise ValueError(f"--fit: unknown parameter {unknown[0]!r} (choose from "
                         f"{', '.join(FITTABLE)})")
    if not names:
        raise ValueError("--fit needs at least one parameter")
    return tuple(n for n in FITTABLE if n in names)


def with_values(arm: ArmModel, values: Mapping[str, float]) -> ArmModel:
    """``arm`` with the fitted ``values`` ({name: value}) in place."""
    return arm._replace(**{name: float(v) for name, v in values.items()})


def model_overrides(arm: ArmModel, names: Iterable[str] = FITTABLE) -> dict[str, float]:
    """The YAML keys and values of ``names`` in ``arm`` ({"model.inertia": ...})."""
    return {FITTABLE[n].key: float(getattr(arm, n)) for n in names}
