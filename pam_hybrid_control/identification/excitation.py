"""A designed excitation: commands that pin every parameter identification fits.

Throws alone may leave parameters unexcited (a pressure-mode throw never vents the
muscle inside its horizon). The excitation is three overlapping parts:

* **motor steps** throughout: a seeded sequence of torque levels of alternating
  sign, up to a fraction of the motor's limit, held 0.1-0.35 s each (shorter than
  half the hanging arm's swing, so they do not pump it up), for the inertia, the
  viscous and the Coulomb friction;
* **valve steps below the muscle's threshold** (at most 90 % of the lowest
  threshold pressure over the movable range): fill and vent curves of the pressure
  that move nothing, for the valve's time constants;
* **muscle pulses**: P held just below the threshold, then P_ref ramped through
  it to a little above the threshold at rest (the muscle pulls, the arm swings up;
  the rising threshold of a rising arm limits the pull), then P_ref = 0 (the muscle
  vents from above its threshold), for the force scale and the vent time.

Safety is checked in simulation, not assumed: the design is simulated with the
current model and with every combination of perturbed ones (force x0.8/x1.2,
inertia x0.8/x1.25, friction x0.5/x2, fill time x0.7/x1.4) and must keep the arm
inside the movable range with a margin and below a speed limit; otherwise the
pulses' excess over the threshold, then the motor amplitude, shrink until it does
(or :class:`ExcitationError` says it cannot).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from pam_hybrid_control.identification.simulate import Integration, simulate
from pam_hybrid_control.model.arm import (
    P_REF,
    TAU_MOTOR,
    THETA,
    THETA_DOT,
    ArmModel,
    threshold_pressure,
)

# Pressure levels [fraction of the lowest threshold pressure] and hold times [s] of
# the valve steps that move nothing.
VALVE_STEPS = ((1.0, 0.5), (0.5, 0.5), (0.9, 0.4), (0.0, 0.8))
SAFE_VALVE_FRACTION = 0.9
PRECHARGE_BELOW = 0.015  # MPa under the lowest threshold, before a pulse
PRECHARGE_TIME, RAMP_TIME, VENT_TIME = 0.4, 0.3, 0.8  # s, the phases of a pulse
MOTOR_DWELL = (0.1, 0.35)  # s, shortest and longest hold (shorter than the swing's half period)
RANGE_MARGIN = 0.05  # rad, kept from the movable range's ends
SPEED_LIMIT = 6.0  # rad/s
SHRINK = 0.75  # factor on the amplitudes per unsafe try
TRIES = 8
PERTURBATIONS = {"inertia": (0.8, 1.25), "friction": (0.5, 2.0), "force_scale": (0.8, 1.2),
                 "tau_fill": (0.7, 1.4)}


class ExcitationError(ValueError):
    """No safe excitation of the requested kind exists for this model."""


@dataclass(frozen=True)
class ExcitationDesign:
    """``pulses``: muscle pulses; ``torque_fraction``: motor amplitude over its limit;
    ``pulse_excess`` [MPa]: how far the pulses' P_ref ends above the threshold at
    rest; ``seed``: of the motor sequence."""

    pulses: int = 2
    torque_fraction: float = 0.5
    pulse_excess: float = 0.02
    seed: int = 0

    def validate(self) -> None:
        if not 0 <= self.pulses <= 20:
            raise ValueError(f"--pulses must be in 0..20, got {self.pulses}")
        if not 0.0 <= self.torque_fraction <= 1.0:
            raise ValueError(f"--torque-fraction must be in 0..1, got {self.torque_fraction}")
        if not 0.0 < self.pulse_excess <= 0.1:
            raise ValueError(f"--pulse-excess must be in (0, 0.1] MPa, got {self.pulse_excess}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class Excitation:
    """Commands (N, 2) [MPa, N m] from the start state ``x0``, the states the model
    predicts (N+1, 3), and the amplitudes the safety check left."""

    commands: np.ndarray
    predicted: np.ndarray
    x0: np.ndarray
    torque_amplitude: float  # N m
    pulse_excess: float  # MPa
    worst_theta: tuple[float, float]  # rad, lowest and highest angle over the perturbed models
    worst_speed: float  # rad/s

    @property
    def horizon(self) -> int:
        return int(self.commands.shape[0])


def _thresholds(arm: ArmModel) -> tuple[float, float]:
    """Lowest and highest threshold pressure [MPa] over the movable range."""
    angles = np.linspace(arm.theta_lower, arm.theta_upper, 45)
    values = [threshold_pressure(float(a), arm) for a in angles]
    return min(values), max(values)


def _valve(arm: ArmModel, period: float, pulses: int, pulse_excess: float) -> np.ndarray:
    low, high = _thresholds(arm)
    schedule = [(SAFE_VALVE_FRACTION * low * f, t) for f, t in VALVE_STEPS]
    rest = threshold_pressure(0.0, arm)
    parts = [np.full(int(round(t / period)), level) for level, t in schedule]
    for _ in range(pulses):
        # A ramp through the threshold: P follows P_ref one fill time behind, so the peak
        # excess over the threshold depends little on the fill time itself.
        ramp = int(round(RAMP_TIME / period))
        parts += [np.full(int(round(PRECHARGE_TIME / period)), low - PRECHARGE_BELOW),
                  np.linspace(low - PRECHARGE_BELOW, rest + pulse_excess, ramp),
                  np.zeros(int(round(VENT_TIME / period)))]
    return np.concatenate(parts)


def _motor(n: int, period: float, amplitude: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.zeros(n)
    k, sign = int(round(0.2 / period)), 1.0  # rest first: the start is measured at rest
    while k < n:
        hold = int(round(rng.uniform(*MOTOR_DWELL) / period))
        out[k:k + hold] = sign * amplitude * rng.uniform(0.5, 1.0)
        sign, k = -sign, k + hold
    return out


def _worst(arm: ArmModel, integration: Integration, commands: np.ndarray,
           x0: np.ndarray) -> tuple[float, float, float]:
    """Lowest and highest angle and top speed over the perturbed models."""
    lowest, highest, speed = np.inf, -np.inf, 0.0
    for factors in itertools.product(*PERTURBATIONS.values()):
        perturbed = arm._replace(**{name: getattr(arm, name) * f
                                    for name, f in zip(PERTURBATIONS, factors, strict=True)})
        states = simulate(perturbed, integration, commands, x0)
        if not np.all(np.isfinite(states)):
            return -np.inf, np.inf, np.inf
        lowest = min(lowest, float(states[:, THETA].min()))
        highest = max(highest, float(states[:, THETA].max()))
        speed = max(speed, float(np.abs(states[:, THETA_DOT]).max()))
    return lowest, highest, speed


def _safe(arm: ArmModel, worst: tuple[float, float, float]) -> bool:
    lowest, highest, speed = worst
    return lowest >= arm.theta_lower + RANGE_MARGIN and \
        highest <= arm.theta_upper - RANGE_MARGIN and speed <= SPEED_LIMIT


def design_excitation(arm: ArmModel, integration: Integration, x0: np.ndarray,
                      design: ExcitationDesign = ExcitationDesign()) -> Excitation:
    """The excitation of the module doc for the model ``arm`` from the rest state
    ``x0`` (3,), checked safe: the pulses alone first (shortened until they are), then
    with the motor (its amplitude reduced until it is); ExcitationError if neither
    gets there."""
    design.validate()
    period = integration.period
    x0 = np.asarray(x0, float)

    def commands_of(pulse_excess: float, amplitude: float) -> np.ndarray:
        valve = _valve(arm, period, design.pulses, pulse_excess)
        commands = np.zeros((valve.size, 2))
        commands[:, P_REF] = valve
        commands[:, TAU_MOTOR] = _motor(valve.size, period, amplitude, design.seed)
        return integration.clip(commands)

    pulse_excess = design.pulse_excess
    for _ in range(TRIES):
        if _safe(arm, _worst(arm, integration, commands_of(pulse_excess, 0.0), x0)):
            break
        pulse_excess *= SHRINK
    else:
        raise ExcitationError(f"no safe muscle pulse: even {pulse_excess / SHRINK:.3g} MPa "
                              "above the threshold moves a perturbed model out of the movable "
                              f"range (margin {RANGE_MARGIN} rad) or beyond {SPEED_LIMIT} rad/s")
    amplitude = design.torque_fraction * integration.tau_max
    for _ in range(TRIES):
        commands = commands_of(pulse_excess, amplitude)
        worst = _worst(arm, integration, commands, x0)
        if _safe(arm, worst):
            return Excitation(commands, simulate(arm, integration, commands, x0), x0,
                              amplitude, pulse_excess, worst[:2], worst[2])
        amplitude *= SHRINK
    raise ExcitationError(f"no safe motor amplitude: even {amplitude / SHRINK:.3g} N m moves a "
                          f"perturbed model out of the movable range [{arm.theta_lower:g}, "
                          f"{arm.theta_upper:g}] rad (margin {RANGE_MARGIN} rad) or beyond "
                          f"{SPEED_LIMIT} rad/s")
