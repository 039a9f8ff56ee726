"""Executing a plan: time-stamped commands and the feedback law (pure Python, no ROS).

Every command carries the time it is meant to take effect, ``start + k dt``,
and is sent ``lead`` seconds before it: transport and timer jitter then no
longer delay the feed-forward, which matters because the best plans are sharp
(docs/model.md section 6). The plant holds, at each instant, the newest
command whose stamp has come. After the last planned command the stream ends
with the safe command (valve vented, no torque), stamped at the horizon.

Execution modes (``execution.mode``):

* ``feedforward``: the planned P_ref and tau_m;
* ``feedforward_scaled``: the paper's practice, planned inputs times
  ``ff_gain_pressure`` and ``ff_gain_motor`` (its Fig. 6: 1.3 and 1.4);
* ``feedback``: ``u_k = u_plan,k + K_k (x_k - x_plan,k)``, saturated to the box,
  with either the iLQG's own gains (``feedback_gains: plan``) or TV-LQR gains
  that hold the whole trajectory (``tracking``, the default; see
  ``Plan.tracking_gains``). Command k is computed before it applies, from a
  measurement at least one period old. Plain gains would use that old error as
  if it were now; with ``feedback_prediction`` the law first predicts x_k from
  the measurement with the model and the commands already sent (the delay is
  then compensated, not ignored). A measurement older than
  ``max_measurement_age`` falls back to feed-forward for that tick. The iLQG's
  own gains on P_ref reach 1e4-1e5 MPa per rad across the dead-zone edge and
  make valve feedback bang the muscle between zero and tens of N m;
  ``feedback_valve: false`` leaves the valve feed-forward.

What ends a running throw early is :mod:`pam_hybrid_control.execution.supervision`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

SAFE_COMMAND = (0.0, 0.0)  # P_ref [MPa], tau_m [N m]
# The modes whose commands carry the feedback correction (mpc: around the plan in force).
FEEDBACK_MODES = ("feedback", "mpc")
# A command is due this little [s] before its release time: times are float seconds, whose
# resolution at today's epoch is ~0.24 us, and a lockstep plant's /clock lands exactly on
# a release time (missing it there stalls the plant until its wait timeout).
RELEASE_TOLERANCE = 1e-5

Step = Callable[[np.ndarray, np.ndarray], np.ndarray]  # x_k, u_k -> x_k+1 (the model)


@dataclass(frozen=True)
class ExecutionConfig:
    """How a plan is executed: the feedback law's ``execution.*`` parameters (no defaults
    here: config/pam_hybrid.yaml is their one home)."""

    mode: str  # one of config.params.EXECUTION_MODES
    ff_gain_pressure: float  # [-]
    ff_gain_motor: float  # [-]
    predict: bool  # delay-aware feedback
    valve_feedback: bool  # feedback on P_ref too
    max_measurement_age: float  # s

    @classmethod
    def from_values(cls, values: dict) -> ExecutionConfig:
        """From validated planner parameters (flat dotted names)."""
        return cls(mode=values["execution.mode"],
                   ff_gain_pressure=values["execution.ff_gain_pressure"],
                   ff_gain_motor=values["execution.ff_gain_motor"],
                   predict=values["execution.feedback_prediction"],
                   valve_feedback=values["execution.feedback_valve"],
                   max_measurement_age=values["execution.max_measurement_age"])


@dataclass
class ExecutionStats:
    """What the feedback did during one throw."""

    commands: int = 0
    feedback: int = 0  # commands with a feedback correction
    saturations: int = 0  # commands clipped to the box
    stale_measurements: int = 0  # feedback ticks that fell back to feed-forward

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Controller:
    """Command k of a plan: states ``x_plan`` (N+1, 3), controls ``u_plan`` (N, 2),
    gains (N, 2, 3), box ``u_min``/``u_max`` (N, 2), the model's ``step`` of one
    ``period`` [s]."""

    x_plan: np.ndarray
    u_plan: np.ndarray
    gains: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    step: Step
    period: float  # s
    config: ExecutionConfig
    stats: ExecutionStats = field(default_factory=ExecutionStats)
    # Periods [ticks] by which the plant applies a command later than its stamp, beyond
    # what the plan assumes (an input delay the model does not know; mpc estimates it):
    # command k then carries the plan's step k + delay, so that the arm still follows
    # the plan on time.
    delay: int = 0

    def __post_init__(self) -> None:
        self.sent = np.array(self.u_plan, float)  # commands as sent (by stamp), for the prediction
        self.released = 0  # commands 0 .. released - 1 have been computed (sent)

    @property
    def horizon(self) -> int:
        return self.u_plan.shape[0]

    def command(self, k: int, measured: tuple[int, np.ndarray] | None) -> tuple[float, float]:
        """Command k [MPa, N m] (stamped for step k, applying at step k + delay);
        ``measured`` = (step index j of the measurement, x_j)."""
        if k >= self.horizon:
            return SAFE_COMMAND
        a = k + self.delay  # the step it applies at
        if a >= self.horizon:  # after the plan's end: the safe command, on time
            u = clipped = np.array(SAFE_COMMAND)
        else:
            cfg = self.config
            u = self.u_plan[a].copy()
            if cfg.mode == "feedforward_scaled":
                u *= (cfg.ff_gain_pressure, cfg.ff_gain_motor)
            elif cfg.mode in FEEDBACK_MODES:
                u += self._correction(k, a, measured)
            clipped = np.minimum(np.maximum(u, self.u_min[a]), self.u_max[a])
        if np.any(np.abs(clipped - u) > 1e-9):
            self.stats.saturations += 1
        self.sent[k] = clipped
        self.released = max(self.released, k + 1)
        self.stats.commands += 1
        return float(clipped[0]), float(clipped[1])

    def _correction(self, k: int, a: int, measured: tuple[int, np.ndarray] | None
                    ) -> np.ndarray:
        """The feedback correction of command k, which applies at step a."""
        if measured is None or not np.all(np.isfinite(measured[1])):
            self.stats.stale_measurements += 1
            return np.zeros(2)
        j, x = measured
        j = min(max(j, 0), k)  # before the start the arm rests at x_plan[0]
        if (k - j) * self.period > self.config.max_measurement_age + 1e-9:
            self.stats.stale_measurements += 1
            return np.zeros(2)
        if self.config.predict:
            error = self.predict(x, j, a) - self.x_plan[a]
        else:
            error = x - self.x_plan[j]
        self.stats.feedback += 1
        correction = self.gains[a] @ error
        if not self.config.valve_feedback:
            correction[0] = 0.0
        return correction

    def applied(self, i: int, delay: int | None = None) -> np.ndarray:
        """The command (2,) the plant applies from step i on, if it applies each command
        ``delay`` (default: :attr:`delay`) steps after its stamp: the one stamped
        i - delay once sent, the plan's for step i before that, the rest (safe) command
        before the stream's first."""
        k = i - (self.delay if delay is None else delay)
        if k < 0:
            return np.array(SAFE_COMMAND)
        return self.sent[k] if k < self.released else self.u_plan[i]

    def predict(self, x: np.ndarray, j: int, k: int) -> np.ndarray:
        """x_k (3,) predicted from the measured x_j with the model: over the commands
        already applied, then over the plan's for those not sent yet."""
        for i in range(j, k):
            x = self.step(x, self.applied(i))
        return x


@dataclass(frozen=True)
class Command:
    """One command: index k (N = the final safe command), apply time [s], P_ref [MPa],
    tau_m [N m]."""

    index: int
    stamp: float
    p_ref: float
    tau_m: float


class CommandStream:
    """The N commands of a plan applying from ``start`` [s] every ``period`` [s],
    each released ``lead`` [s] ahead of its stamp, then the safe command.
    ``source(k)`` gives command k [MPa, N m] at its release."""

    def __init__(self, horizon: int, start: float, period: float, lead: float,
                 source: Callable[[int], tuple[float, float]]) -> None:
        self._horizon, self.source = horizon, source
        self.start, self.period, self.lead = start, period, lead
        self.next_index = 0

    @property
    def horizon(self) -> int:
        return self._horizon

    @property
    def end_time(self) -> float:
        """When the final safe command applies [s]."""
        return self.start + self.horizon * self.period

    @property
    def done(self) -> bool:
        return self.next_index > self.horizon

    def stamp(self, index: int) -> float:
        return self.start + index * self.period

    def abort_time(self, now: float) -> float:
        """When a safe command sent at ``now`` [s] to abort the stream should apply: now,
        or the stamp of the first command not yet released if later. The stream runs
        ``lead`` ahead, so a safe command stamped now would be overtaken by the commands
        already released, and one stamped before the plant's time would apply late."""
        return now if self.done else max(now, self.stamp(self.next_index))

    def lag(self, now: float) -> float:
        """How far [s] ``now`` is past the time of the next unreleased command (negative:
        not due yet; -inf once every command is out)."""
        return -math.inf if self.done else now - self.stamp(self.next_index)

    def sample_needed(self, now: float) -> float | None:
        """The stamp [s] of the sample that the next command, due at ``now`` [s], is fed
        back from: the one at its release tick, but never later than the tick before
        its own (a lockstep plant publishes the sample at t_j only once it holds the
        commands up to t_j, so waiting for a later one would wait on itself). None when
        no command is due at ``now``."""
        if self.done or now + self.lead + RELEASE_TOLERANCE < self.stamp(self.next_index):
            return None
        k = self.next_index
        release_tick = math.floor((k * self.period - self.lead) / self.period
                                  + RELEASE_TOLERANCE / self.period)
        return self.stamp(min(release_tick, k - 1))

    def due(self, now: float, limit: int | None = None) -> list[Command]:
        """Every command not yet released whose release time (stamp - lead) has come
        (the first ``limit`` of them)."""
        out = []
        last = min(self.horizon, math.floor(
            (now + self.lead + RELEASE_TOLERANCE - self.start) / self.period))
        if limit is not None:
            last = min(last, self.next_index + limit - 1)
        while self.next_index <= last:
            k = self.next_index
            p_ref, tau_m = SAFE_COMMAND if k == self.horizon else self.source(k)
            if not (math.isfinite(p_ref) and math.isfinite(tau_m)):
                p_ref, tau_m = SAFE_COMMAND  # never send a non-finite command
            out.append(Command(k, self.stamp(k), float(p_ref), float(tau_m)))
            self.next_index += 1
        return out
