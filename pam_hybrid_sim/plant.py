"""The simulated plant: executes stamped commands on the shared model (no ROS).

The physics is the model's (:mod:`pam_hybrid_control.model`): its RK4 step at
``substeps`` per control period, inputs held, the valve lag's time constant
taken afresh at every substep, the exact force law. Around it, the plant's own
physics lives here: hard joint stops (between substeps), command limits, a
command timeout, the measurement noise, the clock-jump rule and a deliberately
mismatched model for experiments (:class:`Mismatch`).

Time. The plant keeps its own clock in integer nanoseconds,
``time_ns = anchor_ns + ticks * period_ns``: a tick advances it by exactly one
control period, never by a measured interval, so stamps are exact and a
command stamped for a tick applies at that tick however late the caller runs.

Commands carry the time they apply at. Per channel (P_ref, tau_m) the plant
holds, zero-order, the newest command whose stamp has come at
``time - extra_delay_ticks * period`` by the held-command rule
:func:`pam_hybrid_msgs_py.wire.command_due` (which absorbs the float rounding of
stamps; whoever reconstructs what the plant applied uses the same rule). A sample
stamped ``t`` reports the state at ``t`` and the inputs held from ``t`` on, so
it lines up with the plan's ``(x_k, u_k)``.

Unstamped commands. On the wire a command stamped 0 (sec = nanosec = 0: what ``ros2
topic pub`` sends) applies at the next tick: the node stamps it with
:attr:`Plant.next_tick_ns` as it arrives (:data:`UNSTAMPED`; the Plant itself takes any
time, 0 included). A lockstep plant refuses one whose tick lies inside a throw's window
(:meth:`Lockstep.unstamped_problem`): it would stand in for the throw's own command of
that tick.

Dropped commands. A command never applied is counted under its reason
(:data:`DROP_REASONS`: ``dropped_<reason>``) and in the total ``rejected_commands``.

Late commands. A command that arrives after the tick it was due at has been
simulated (the node takes it at a later tick) is counted in ``late_commands``, with
the worst lateness since the last reset in :attr:`Plant.max_command_lateness_ns`.

Lockstep (:class:`Lockstep`). In ``clock.mode: lockstep`` the plant owns time: it
advances a tick only when the commands of that tick are in (inside the newest plan's
window), else at ``clock.real_time_factor`` times the wall pace; a stream that stops
for ``clock.wait_timeout`` of wall time sends it to the safe state. The decision takes
the wall time and the arrivals as arguments, so it is tested without ROS.

Units: rad, rad/s, N m, MPa (model units; the node converts to Pa on the wire).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from pam_hybrid_control.config.params import CLOCK_MODES, MAX_HORIZON, ParameterError, Params
from pam_hybrid_control.model.arm import (
    FORCE_AFFINE,
    FORCE_CLAMPED,
    PRESSURE,
    THETA,
    THETA_DOT,
    ArmModel,
    ForceLaw,
    arm_model_from_params,
    hard_stops,
    pam_torque,
    plant_force_law,
)
from pam_hybrid_control.model.integrators import rk4_step
from pam_hybrid_msgs_py.wire import STAMP_TOLERANCE_NS, command_due, mpa_from_pa

__all__ = ["UNSTAMPED", "DROP_REASONS", "MALFORMED", "NON_FINITE", "STAMPED_AHEAD", "STALE",
           "UNSTAMPED_IN_WINDOW", "PlantConfig", "Mismatch", "Sample", "Counters", "Plant",
           "MAX_COMMAND_LEAD_NS", "CLOCK_JUMP_LAG_NS", "plant_arm", "check_start_state",
           "CLOCK_MODES", "LOCKSTEP", "WALL", "TICK", "WAIT", "TIME_OUT", "Step", "Window",
           "Lockstep", "PACE_CATCH_UP_NS", "PlantStatus"]

NS_PER_S = 1_000_000_000
# The stamp of a hand-published command (a zero header stamp): apply at the next tick.
UNSTAMPED = 0
# Why a command is dropped, each counted as ``dropped_<reason>`` (and in rejected_commands).
MALFORMED, NON_FINITE, STAMPED_AHEAD, STALE, UNSTAMPED_IN_WINDOW = DROP_REASONS = (
    "malformed", "non_finite", "stamped_ahead", "stale", "unstamped_in_window")
# A command stamped further ahead than this is refused: silence is measured from the
# newest stamp (a plan may be sent ahead as a whole), so one command stamped years
# ahead, by a sender with a wrong clock, would otherwise disable the command timeout.
# No plan is longer than the longest horizon the schema allows.
MAX_COMMAND_LEAD_NS = int(MAX_HORIZON * NS_PER_S)
# A plant this far behind its clock (the process stalled) skips the lost time instead of
# catching it up tick by tick: a burst of catch-up ticks would apply the commands late.
CLOCK_JUMP_LAG_NS = NS_PER_S
P_REF_CHANNEL, TAU_CHANNEL = 0, 1
LOCKSTEP, WALL = CLOCK_MODES  # clock.mode: the plant owns time / follows the wall clock
# Lockstep, idle: a plant this far (wall time) behind its real-time-factor pace resumes the
# pace from now instead of catching up in a burst (nothing waits for idle ticks).
PACE_CATCH_UP_NS = 100_000_000
# The noise generator's second seed word is the sample's tick index from the noise origin
# plus this (seed words are non-negative; samples before the origin have negative indices).
NOISE_INDEX_OFFSET = 1 << 62


@dataclass(frozen=True)
class PlantConfig:
    """The plant's constants besides the arm model (validated parameters)."""

    period: float  # s, control period dt
    substeps: int  # RK4 substeps per period
    command_timeout: float  # s of plant time without a command -> safe state
    extra_delay_ticks: int  # deliberate input delay, whole periods
    p_ref_max: float  # MPa, valve command limit
    tau_max: float  # N m, |tau_m| limit
    theta_lower: float  # rad, hard stop: the movable range less model.stop_margin
    theta_upper: float  # rad, hard stop: the movable range plus model.stop_margin
    pressure_noise_pa: float  # Pa, std of the measurement noise on P
    seed: int  # noise RNG seed
    start: tuple[float, float, float]  # x0 = (rad, rad/s, MPa)
    clock_mode: str = WALL  # lockstep | wall (see Lockstep)
    real_time_factor: float = 1.0  # lockstep, idle: plant s per wall s (0: as fast as possible)
    wait_timeout: float = 1.0  # s of wall time: lockstep, a tick's commands missing -> safe

    @property
    def period_ns(self) -> int:
        return int(round(self.period * NS_PER_S))

    @property
    def command_timeout_ns(self) -> int:
        return int(round(self.command_timeout * NS_PER_S))

    @property
    def wait_timeout_ns(self) -> int:
        return int(round(self.wait_timeout * NS_PER_S))

    @classmethod
    def from_sections(cls, shared: dict[str, Any], plant: dict[str, Any]) -> PlantConfig:
        """From the validated ``/**`` section (``model.*``, ``start.*``) and plant section."""
        stops = hard_stops({k.removeprefix("model."): v for k, v in shared.items()
                            if k.startswith("model.")})
        return cls(
            period=float(shared["model.control_period"]),
            substeps=int(plant["substeps"]),
            command_timeout=float(plant["command_timeout"]),
            extra_delay_ticks=int(plant["extra_delay_ticks"]),
            p_ref_max=float(shared["model.p_ref_max_mpa"]),
            tau_max=float(shared["model.tau_motor_max"]),
            theta_lower=stops[0],
            theta_upper=stops[1],
            pressure_noise_pa=Mismatch.from_section(plant).pressure_noise_pa,
            seed=int(plant["seed"]),
            start=(float(shared["start.theta"]), float(shared["start.theta_dot"]),
                   float(shared["start.pressure_mpa"])),
            clock_mode=str(plant["clock.mode"]),
            real_time_factor=float(plant["clock.real_time_factor"]),
            wait_timeout=float(plant["clock.wait_timeout"]),
        )


@dataclass(frozen=True)
class Mismatch:
    """The plant's deliberate departure from the model, for experiments (the values of
    ``mismatch.*``, or of the named preset ``presets.<name>.*``)."""

    inertia_scale: float  # [-], plant inertia = scale * model.inertia
    friction_scale: float  # [-], plant viscous friction = scale * model.friction
    force_scale: float  # [-], plant PAM force = scale * the model's (model.force_scale)
    pressure_noise_pa: float  # Pa, std of the noise on the measured pressure
    static_friction: float  # N m, Coulomb friction added to model.coulomb_friction

    @classmethod
    def from_section(cls, plant: dict[str, Any]) -> Mismatch:
        """The mismatch in force: the named preset's values, or the individual
        ``mismatch.*`` values when ``mismatch.preset`` is ``custom``."""
        preset = plant["mismatch.preset"]
        prefix = "mismatch." if preset == "custom" else f"presets.{preset}."
        return cls(**{f.name: float(plant[prefix + f.name]) for f in fields(cls)})

    def apply(self, arm: ArmModel) -> ArmModel:
        """The plant's arm: ``arm`` (the model's) with this mismatch on top of it."""
        return arm._replace(inertia=arm.inertia * self.inertia_scale,
                            friction=arm.friction * self.friction_scale,
                            force_scale=arm.force_scale * self.force_scale,
                            coulomb_friction=arm.coulomb_friction + self.static_friction)


def plant_arm(shared: dict[str, Any], plant: dict[str, Any]) -> ArmModel:
    """The plant's own ArmModel: the shared model with the mismatch applied."""
    model = {k.removeprefix("model."): v for k, v in shared.items() if k.startswith("model.")}
    return Mismatch.from_section(plant).apply(arm_model_from_params(model))


def check_start_state(values: dict[str, Any]) -> None:
    """Raise ParameterError if ``start.theta`` lies outside the movable range
    (the plant's hard stops would move it; the planner would plan from a state
    the plant cannot hold)."""
    theta = values["start.theta"]
    low, high = values["model.theta_lower"], values["model.theta_upper"]
    if not low <= theta <= high:
        raise ParameterError(f"parameter 'start.theta': {theta:g} rad lies outside the "
                             f"movable range [{low:g}, {high:g}] rad (model.theta_lower, "
                             f"model.theta_upper)")


class Sample(NamedTuple):
    """One published sample: the state at ``stamp_ns`` and the inputs held from then on."""

    stamp_ns: int  # plant time [ns]
    theta: float  # rad
    theta_dot: float  # rad/s
    pressure: float  # MPa, measured (true + noise)
    pressure_true: float  # MPa
    p_ref: float  # MPa, held valve command
    tau_m: float  # N m, held motor torque
    tau_p: float  # N m, PAM torque at this state
    effort: float  # N m, tau_m + tau_p

    @property
    def stamp(self) -> float:
        """Plant time in s (float; use ``stamp_ns`` where exactness matters)."""
        return self.stamp_ns / NS_PER_S


@dataclass
class Counters:
    """What went wrong so far (cumulative over resets, so differences over a throw work)."""

    saturations: int = 0  # commands clipped to their limits
    rejected_commands: int = 0  # commands never applied: the sum of the dropped_* below
    dropped_malformed: int = 0  # not a command of this joint (wrong joint, no effort)
    dropped_non_finite: int = 0  # value or stamp NaN / inf
    dropped_stamped_ahead: int = 0  # stamped further ahead than MAX_COMMAND_LEAD_NS
    dropped_stale: int = 0  # stamped before the current safe state began
    dropped_unstamped_in_window: int = 0  # lockstep: stamp 0 for a tick of a throw's window
    command_timeouts: int = 0  # times the command stream went silent mid-throw
    ticks: int = 0  # control periods simulated
    clock_jumps: int = 0  # times the plant fell too far behind and skipped time (lost ticks)
    resets: int = 0  # calls of reset() after construction
    late_commands: int = 0  # commands taken after the tick they were due at was simulated
    rejected_plans: int = 0  # plans (windows) refused: malformed or stamped too far ahead
    safe_state: bool = False  # holding P_ref = 0, tau_m = 0 after a timeout

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class PlantStatus(NamedTuple):
    """What the plant's diagnostics report: a snapshot of :class:`Plant` (picklable, so a
    plant in another process reports it too)."""

    counters: dict[str, Any]  # Counters.as_dict()
    time_ns: int  # plant time [ns]
    held: tuple[float, float]  # (P_ref MPa, tau_m N m) held
    pending: int  # commands queued for later ticks
    throw_active: bool  # commands are arriving
    commands_cover_until_ns: int  # see Plant.commands_cover_until_ns
    safe_since_ns: int | None  # see Plant.safe_since_ns
    max_command_lateness_ns: int  # see Plant.max_command_lateness_ns
    config: PlantConfig

    @property
    def time(self) -> float:
        """Plant time [s]."""
        return self.time_ns / NS_PER_S


class Plant:
    """The one-DoF PE-hybrid arm as a plant that executes stamped commands.

    Not thread-safe: the node calls it from one callback group.
    """

    def __init__(self, arm: ArmModel, config: PlantConfig, now_ns: int = 0) -> None:
        if arm.force_law not in (FORCE_CLAMPED, FORCE_AFFINE):
            raise ParameterError("the plant needs an exact force law (clamped or paper_affine)")
        self.counters = Counters()
        self.last_rejection = ""  # why the last refused command was refused
        self._events: list[str] = []
        self._arm = arm
        self._law = plant_force_law(arm)
        self._config = config
        self._anchor_ns = int(now_ns)
        self._ticks_since_anchor = 0
        self._period_ns = config.period_ns
        self.reset()
        self.counters.resets = 0  # the initial state is not a reset

    @classmethod
    def from_sections(cls, shared: dict[str, Any], plant: dict[str, Any],
                      now_ns: int = 0) -> Plant:
        """A plant from validated ``/**`` and plant sections (see :mod:`params`)."""
        check_start_state(shared)
        return cls(plant_arm(shared, plant), PlantConfig.from_sections(shared, plant), now_ns)

    @classmethod
    def from_params(cls, params: Params, now_ns: int = 0) -> Plant:
        return cls.from_sections(params.model, params.plant, now_ns)

    # ------------------------------------------------------------------ state

    @property
    def arm(self) -> ArmModel:
        return self._arm

    @property
    def config(self) -> PlantConfig:
        return self._config

    @property
    def time_ns(self) -> int:
        """Plant time [ns]: anchor + ticks * period, exactly."""
        return self._anchor_ns + self._ticks_since_anchor * self._period_ns

    @property
    def time(self) -> float:
        return self.time_ns / NS_PER_S

    @property
    def state(self) -> np.ndarray:
        """True state [theta rad, theta_dot rad/s, P MPa] (a copy)."""
        return self._x.copy()

    @property
    def held(self) -> tuple[float, float]:
        """(P_ref MPa, tau_m N m) currently held."""
        return self._held[P_REF_CHANNEL], self._held[TAU_CHANNEL]

    @property
    def pending(self) -> int:
        """Commands queued whose stamp has not come yet."""
        return len(self._queues[0]) + len(self._queues[1])

    @property
    def throw_active(self) -> bool:
        """True while commands are arriving (a throw is running)."""
        return self._active

    @property
    def commands_cover_until_ns(self) -> int:
        """Plant time [ns] up to which the commands received cover the throw: the newest
        command's stamp, or its arrival if later; the command timeout counts from here."""
        return self._last_activity_ns

    @property
    def newest_stamps_ns(self) -> tuple[int | None, int | None]:
        """(P_ref, tau_m): the newest stamp [ns] of a command accepted on each channel since
        the last reset, or None (what :class:`Lockstep` judges arrivals by)."""
        return self._newest_ns[P_REF_CHANNEL], self._newest_ns[TAU_CHANNEL]

    @property
    def max_command_lateness_ns(self) -> int:
        """Worst lateness of a late command since the last reset [ns]: the tick it was
        taken at minus its stamp (0: none late)."""
        return self._max_lateness_ns

    @property
    def safe_since_ns(self) -> int | None:
        """Plant time [ns] of the tick at which the current safe state began, or None."""
        return self._safe_since_ns if self.counters.safe_state else None

    def status(self) -> PlantStatus:
        """A snapshot of what the diagnostics report."""
        return PlantStatus(self.counters.as_dict(), self.time_ns, self.held, self.pending,
                           self._active, self._last_activity_ns, self.safe_since_ns,
                           self._max_lateness_ns, self._config)

    def pop_events(self) -> list[str]:
        """Human-readable events since the last call (e.g. a command timeout), once each."""
        events, self._events = self._events, []
        return events

    def reset(self, x0: tuple[float, float, float] | np.ndarray | None = None,
              now_ns: int | None = None) -> Sample:
        """Back to ``x0`` (default: the configured start state; an angle outside the
        movable range is clamped to it), inputs zero, no pending commands, safe state
        cleared, noise re-seeded; re-anchor the clock at ``now_ns`` (default: keep the
        plant time and its grid). Counters are kept (cumulative)."""
        x = np.array(self._config.start if x0 is None else x0, dtype=float)
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x0 must be 3 finite numbers, got {x0!r}")
        x[THETA] = min(max(x[THETA], self._config.theta_lower), self._config.theta_upper)
        x[PRESSURE] = max(x[PRESSURE], 0.0)
        self._x = x
        if now_ns is not None:
            self._anchor_ns = int(now_ns)
            self._ticks_since_anchor = 0
        self._queues: tuple[list, list] = ([], [])
        self._seq = 0
        self._held = [0.0, 0.0]
        self._held_stamp = [-math.inf, -math.inf]
        self._newest_ns: list[int | None] = [None, None]
        self._max_lateness_ns = 0
        self._active = False
        self._last_activity_ns = self.time_ns
        self._safe_since_ns = self.time_ns
        self.counters.safe_state = False
        self.counters.resets += 1
        self.reseed()
        self._sample = self._make_sample()
        return self._sample

    def reset_summary(self) -> str:
        """What a reset says: the start state and the plant time it happened at."""
        theta, theta_dot, pressure = self._config.start
        return (f"reset to theta={theta:g} rad, theta_dot={theta_dot:g} rad/s, "
                f"P={pressure:g} MPa at t={self.time:.6f} s; pending commands cleared")

    def reanchor(self, now_ns: int, jump: bool = True) -> None:
        """Move the plant clock to ``now_ns`` keeping the state; ``jump``: time is skipped
        (after a long stall, counted in ``clock_jumps``), not the first anchoring."""
        if jump:
            self.counters.clock_jumps += 1
        self._anchor_ns = int(now_ns)
        self._ticks_since_anchor = 0  # mid-throw, the jump ends the throw with a timeout

    def skip_if_stalled(self, now_ns: int) -> bool:
        """If the plant time lags ``now_ns`` by more than :data:`CLOCK_JUMP_LAG_NS`, skip
        the lost time: re-anchor one period before ``now_ns`` (a clock jump) and return
        True; otherwise leave the catching up to :meth:`advance_to`."""
        if now_ns - self.time_ns <= CLOCK_JUMP_LAG_NS:
            return False
        self.reanchor(now_ns - self._period_ns)
        return True

    def reconfigure(self, arm: ArmModel, config: PlantConfig, now_ns: int | None = None) -> None:
        """New model/constants, keeping state, held inputs and queue. A new period
        re-anchors the clock at ``now_ns`` (ticks of the old period are kept in the
        anchor); a new seed re-seeds the noise."""
        old = self._config
        time_ns = self.time_ns
        self._arm, self._config = arm, config
        self._law = plant_force_law(arm)
        if config.period_ns != old.period_ns:
            self._anchor_ns = time_ns if now_ns is None else int(now_ns)
            self._ticks_since_anchor = 0
            self._period_ns = config.period_ns
        x = self._x
        x[THETA] = min(max(x[THETA], config.theta_lower), config.theta_upper)

    # --------------------------------------------------------------- commands

    def command_pressure(self, stamp: float | None, p_ref_mpa: float, *,
                         stamp_ns: int | None = None) -> bool:
        """Queue a valve command P_ref [MPa] that applies at ``stamp`` [s] (or exactly at
        ``stamp_ns`` [ns] if given). Returns False if rejected (non-finite); a value
        outside [0, p_ref_max] is clipped and counted."""
        return self._command(P_REF_CHANNEL, _to_ns(stamp, stamp_ns), p_ref_mpa, 0.0,
                             self._config.p_ref_max)

    def command_torque(self, stamp: float | None, tau_m: float, *,
                       stamp_ns: int | None = None) -> bool:
        """Queue a motor torque tau_m [N m] that applies at ``stamp`` [s] (or at
        ``stamp_ns`` [ns]). Returns False if rejected (non-finite); a value beyond
        +-tau_motor_max is clipped and counted."""
        return self._command(TAU_CHANNEL, _to_ns(stamp, stamp_ns), tau_m,
                             -self._config.tau_max, self._config.tau_max)

    def reject(self, reason: str, kind: str = MALFORMED) -> None:
        """Count a dropped command under ``kind`` (one of :data:`DROP_REASONS`; default: a
        message that could not even be parsed), and why (``reason``)."""
        self.counters.rejected_commands += 1
        key = f"dropped_{kind}"
        setattr(self.counters, key, getattr(self.counters, key) + 1)
        self.last_rejection = reason

    @property
    def next_tick_ns(self) -> int:
        """The time [ns] of the next tick: the stamp an unstamped command gets."""
        return self.time_ns + self._period_ns

    def reseed(self, origin_ns: int | None = None) -> None:
        """Count the measurement noise's ticks from ``origin_ns`` [ns] (default: now; a reset
        does this), keeping the state. The noise of a sample is a function of ``seed`` and
        its tick index from the origin only (:meth:`noise_pa`), so a lockstep throw's noise
        does not depend on how many idle ticks preceded it, nor on how often a sample is
        made."""
        self._noise_origin_ns = self.time_ns if origin_ns is None else int(origin_ns)

    def noise_pa(self, time_ns: int) -> float:
        """The pressure sensor's noise [Pa] in the sample at ``time_ns``: normal with std
        ``pressure_noise_pa``, drawn from a generator seeded by (``seed``, the tick index
        from the noise origin)."""
        std = self._config.pressure_noise_pa
        if std <= 0:
            return 0.0
        index = round((time_ns - self._noise_origin_ns) / self._period_ns)
        return float(np.random.default_rng([self._config.seed, index + NOISE_INDEX_OFFSET])
                     .normal(0.0, std))

    def reject_plan(self, reason: str) -> None:
        """Count a plan (a lockstep window) that was refused, and why."""
        self.counters.rejected_plans += 1
        self.last_rejection = reason

    def _command(self, channel: int, stamp_ns: int | None, value: float,
                 low: float, high: float) -> bool:
        try:
            value = float(value)
        except (TypeError, ValueError):
            value = math.nan
        if stamp_ns is None or not math.isfinite(value):
            self.reject(f"not finite ({value!r})", NON_FINITE)
            return False
        if stamp_ns - self.time_ns > MAX_COMMAND_LEAD_NS:
            self.reject(f"stamped {(stamp_ns - self.time_ns) / NS_PER_S:.3g} s ahead "
                        f"(at most {MAX_COMMAND_LEAD_NS / NS_PER_S:g} s)", STAMPED_AHEAD)
            return False
        if self.counters.safe_state and stamp_ns < self._safe_since_ns:
            # Delivered after the timeout it should have prevented: stale, and no
            # sign that a new throw started. Never applied, so counted as dropped.
            self.reject("stamped before the safe state began", STALE)
            self._events.append("ignored a command stamped before the safe state began")
            return False
        if value < low or value > high:
            self.counters.saturations += 1
            value = min(max(value, low), high)
        heapq.heappush(self._queues[channel], (stamp_ns, self._seq, value))
        self._seq += 1
        newest = self._newest_ns[channel]
        self._newest_ns[channel] = stamp_ns if newest is None else max(newest, stamp_ns)
        # Silence is measured from the last moment a command covers: its arrival,
        # or its stamp if it was sent ahead.
        self._last_activity_ns = max(self._last_activity_ns, self.time_ns, stamp_ns)
        self._active = True
        if self.counters.safe_state:
            # A new stream after a timeout is a new throw: leave the safe state.
            self.counters.safe_state = False
            self._events.append("commands resumed: leaving the safe state")
        return True

    def _select(self) -> None:
        """Hold, per channel, the newest command whose (delayed) stamp has come; count the
        commands that were due at an earlier tick (they arrived after it was simulated)."""
        tick_ns = self.time_ns - self._config.extra_delay_ticks * self._period_ns
        for channel, queue in enumerate(self._queues):
            while queue and command_due(queue[0][0], tick_ns):
                stamp_ns, _, value = heapq.heappop(queue)
                if command_due(stamp_ns, tick_ns - self._period_ns):
                    # Late, applied now or superseded: either way not in force at its tick.
                    self.counters.late_commands += 1
                    self._max_lateness_ns = max(self._max_lateness_ns, tick_ns - stamp_ns)
                if stamp_ns >= self._held_stamp[channel]:
                    self._held[channel] = value
                    self._held_stamp[channel] = stamp_ns

    # ------------------------------------------------------------------ physics

    def settle(self) -> Sample:
        """The current sample with the inputs held from its time on, taking the commands
        that came since the last tick (state and measurement unchanged). A lockstep plant
        publishes this just before the tick, once the tick's commands are in, so that the
        sample is the same however late they came."""
        self._select()
        p_ref, tau_m = self._held
        sample = self._sample
        if (sample.p_ref, sample.tau_m) != (p_ref, tau_m):
            self._sample = sample._replace(p_ref=float(p_ref), tau_m=float(tau_m),
                                           effort=float(tau_m + sample.tau_p))
        return self._sample

    def tick(self) -> Sample:
        """Advance the physics by exactly one control period and return the new sample."""
        cfg = self._config
        self._select()  # late arrivals stamped for the current time still count
        p_ref = min(max(self._held[P_REF_CHANNEL], 0.0), cfg.p_ref_max)
        tau_m = min(max(self._held[TAU_CHANNEL], -cfg.tau_max), cfg.tau_max)
        self._x, tau_p = plant_period(self._x, np.array([p_ref, tau_m]), cfg.period / cfg.substeps,
                                      cfg.substeps, cfg.theta_lower, cfg.theta_upper, self._arm,
                                      self._law)
        self._ticks_since_anchor += 1
        self.counters.ticks += 1
        self._select()
        self._check_timeout()
        self._sample = self._make_sample(tau_p)
        return self._sample

    def advance_to(self, now_ns: int, max_ticks: int | None = None,
                   before_tick: Callable[[], None] | None = None) -> list[Sample]:
        """Tick until the plant time has caught up with ``now_ns`` (a tick is due
        once its end time has come); at most ``max_ticks`` ticks. ``before_tick()``
        runs before each tick (the node takes the commands already delivered)."""
        samples = []
        while self.time_ns + self._period_ns <= now_ns:
            if max_ticks is not None and len(samples) >= max_ticks:
                break
            if before_tick is not None:
                before_tick()
            samples.append(self.tick())
        return samples

    def _check_timeout(self) -> None:
        if not self._active:
            return
        silence = self.time_ns - self._last_activity_ns
        if silence < self._config.command_timeout_ns:
            return
        # Said without claiming a throw: one hand-published command times out the same way.
        self._end_stream(f"no command for {silence / NS_PER_S:.3f} s (command_timeout "
                         f"{self._config.command_timeout:g} s)")

    def time_out(self, waited_ns: int) -> bool:
        """Lockstep: the commands for the current tick have not come for ``waited_ns`` of
        wall time. End the stream as a plant-time timeout does: the safe state from this
        tick on (counted), unless the inputs held are the safe command already (an orderly
        end, e.g. a stream that ended with it). Returns True if the safe state began."""
        before = self.counters.command_timeouts
        self._select()  # what came for earlier ticks (late) says whether the stream ended safe
        self._end_stream(f"no command for the tick at t = {self.time:.3f} s of the throw's "
                         f"window after waiting {waited_ns / NS_PER_S:.3f} s of wall time "
                         f"(lockstep, wait timeout {self._config.wait_timeout:g} s)")
        return self.counters.command_timeouts > before

    def _end_stream(self, why: str) -> None:
        self._active = False
        self._queues = ([], [])
        self._newest_ns = [None, None]  # the dropped commands are not in any more
        if self._held == [0.0, 0.0]:
            return  # the stream ended on the safe command: an orderly end
        self._held = [0.0, 0.0]
        self._held_stamp = [self.time_ns, self.time_ns]
        self._safe_since_ns = self.time_ns
        self.counters.command_timeouts += 1
        self.counters.safe_state = True
        self._events.append(f"{why}: safe state, P_ref = 0 (vent), tau_m = 0")

    def _make_sample(self, tau_p: float | None = None) -> Sample:
        """The sample of the current state; ``tau_p`` [N m] there if known already."""
        x = self._x
        if tau_p is None:
            tau_p = pam_torque(x[PRESSURE], x[THETA], self._arm, self._law)[0]
        measured = x[PRESSURE] + mpa_from_pa(self.noise_pa(self.time_ns))
        p_ref, tau_m = self._held
        return Sample(self.time_ns, float(x[THETA]), float(x[THETA_DOT]), float(measured),
                      float(x[PRESSURE]), float(p_ref), float(tau_m), float(tau_p),
                      float(tau_m + tau_p))

    @property
    def sample(self) -> Sample:
        """The latest sample (after the last tick or reset)."""
        return self._sample


# --------------------------------------------------------------------- lockstep

TICK, WAIT, TIME_OUT = "tick", "wait", "time_out"


class Step(NamedTuple):
    """What a lockstep plant does next: ``action`` TICK (simulate the tick now), WAIT
    (decide again at wall time ``wake_ns``, or at an arrival) or TIME_OUT (the commands
    of this tick did not come in time: :meth:`Plant.time_out`, then decide again)."""

    action: str
    wake_ns: int | None = None  # WAIT: wall time [ns] at which the decision may change
    for_commands: bool = False  # WAIT: the plant waits for the commands of a throw
    waited_ns: int = 0  # TIME_OUT: how long [ns, wall] the plant waited for them


class Window(NamedTuple):
    """Command times [ns] in which a throw's commands are expected: the newest plan's start
    (``plan/reference`` header stamp) and its last point (start + time_from_start)."""

    start_ns: int
    end_ns: int

    def holds(self, command_ns: int) -> bool:
        """``command_ns`` lies in the window (the stamp rounding tolerance either side)."""
        return self.start_ns - STAMP_TOLERANCE_NS <= command_ns <= self.end_ns + STAMP_TOLERANCE_NS

    def problem(self, time_ns: int) -> str:
        """Why a lockstep plant at plant time ``time_ns`` refuses this window, or "": it
        ends before it starts, or starts further ahead than any command may be stamped
        (a sender on another clock would otherwise hold the plant's clock for nothing)."""
        if self.end_ns < self.start_ns:
            return f"plan ends {(self.start_ns - self.end_ns) / NS_PER_S:.3g} s before it starts"
        if self.start_ns - time_ns > MAX_COMMAND_LEAD_NS:
            return (f"plan starts {(self.start_ns - time_ns) / NS_PER_S:.3g} s ahead of the "
                    f"plant's time (at most {MAX_COMMAND_LEAD_NS / NS_PER_S:g} s)")
        return ""


class Lockstep:
    """When a lockstep plant simulates its next tick, the one starting at its time t_k
    (and publishes the sample at t_k just before it; /clock = t_k came when it got there).

    Let c_k = t_k - extra_delay_ticks * period, the stamp of the commands the tick applies.

    (a) c_k outside the window (no throw streaming): at ``real_time_factor`` times the wall
        pace (the tick ending at t_k+1 is due ``period / factor`` of wall time after the
        previous one); factor 0: at once.
    (b) t_k or c_k inside the window: once both channels hold a command stamped for t_k
        (the window's end once t_k is past it) or later, within the held-command rule's
        tolerance -- so a throw's result does not depend on how fast its sender runs, even
        with an extra delay (the tick then applies the older commands stamped c_k).
    (c) inside, but those commands have not come for ``wait_timeout`` of wall time:
        TIME_OUT (the safe state), then the pace of (a) until the window ends or a newer
        command arrives. A stream that stops never stops the clock.

    The measurement noise counts its ticks from the window's start once the plan is here
    (:meth:`Plant.reseed`), so that a throw's samples, those before the window the sender
    feeds back from included, do not depend on the idle ticks before it either.

    Pure: the wall time [ns, monotonic] and the newest stamps come in as arguments.
    """

    def __init__(self, config: PlantConfig) -> None:
        self._window: Window | None = None
        self._abandoned: tuple[int | None, int | None] | None = None  # stamps at a time-out
        self._noise_window: Window | None = None  # the window the plant's noise counts from
        self._waiting: tuple[int, int] | None = None  # (t_k, wall ns the wait began)
        self._pace: tuple[int, int] | None = None  # (wall ns, plant ns) the pace runs from
        self.configure(config)

    def configure(self, config: PlantConfig) -> None:
        """New period, timeout, delay or factor (the pace restarts from the next decision)."""
        self._period_ns = config.period_ns
        self._timeout_ns = config.wait_timeout_ns
        self._delay_ns = config.extra_delay_ticks * config.period_ns
        self._factor = config.real_time_factor
        self._pace = None

    @property
    def window(self) -> Window | None:
        return self._window

    def expect(self, window: Window) -> None:
        """A new plan: its commands are expected in ``window`` (replaces the last one)."""
        self._window, self._abandoned, self._waiting = window, None, None

    def clear(self) -> None:
        """No throw expected any more (a reset)."""
        self._window, self._abandoned, self._waiting = None, None, None
        self._noise_window = None

    def next_step(self, tick_ns: int, newest: tuple[int | None, int | None],
                  wall_ns: int) -> Step:
        """The decision for the tick starting at plant time ``tick_ns``, given the newest
        command stamps received per channel (None: none) and the wall time ``wall_ns``."""
        window = self._window
        own = window is not None and window.holds(tick_ns)
        if own or (window is not None and window.holds(tick_ns - self._delay_ns)):
            if self._abandoned is not None and newest != self._abandoned:
                self._abandoned = None  # commands resumed: lockstep again
            if self._abandoned is None:
                # The commands stamped t_k, the sender's reply to the sample at t_k-1, even
                # when the tick applies older ones (an extra delay): else the plant would run
                # ahead of a feedback sender, and what it sent would depend on the race.
                awaited = tick_ns if own else window.end_ns
                return self._in_window(tick_ns, awaited, newest, wall_ns)
        self._waiting = None
        return self._paced(tick_ns, wall_ns)

    def _in_window(self, tick_ns: int, awaited_ns: int, newest: tuple[int | None, int | None],
                   wall_ns: int) -> Step:
        self._pace = None
        # Arrived: a stamp for awaited_ns (a command due then that was not due a tick before).
        if all(s is not None and not command_due(s, awaited_ns - self._period_ns)
               for s in newest):
            self._waiting = None
            return Step(TICK)
        if self._waiting is None or self._waiting[0] != tick_ns:
            self._waiting = (tick_ns, wall_ns)
        deadline = self._waiting[1] + self._timeout_ns
        if wall_ns < deadline:
            return Step(WAIT, deadline, for_commands=True)
        waited = wall_ns - self._waiting[1]
        self._waiting = None
        return Step(TIME_OUT, waited_ns=waited)

    def unstamped_problem(self, plant: Plant) -> str:
        """Why an unstamped command (stamp 0) that reaches ``plant`` now is dropped, or "":
        the tick it would apply at is one of the throw's window, whose commands the plant
        waits for (it would stand in for the throw's own command of that tick)."""
        stamp_ns = plant.next_tick_ns
        if self._window is not None and self._window.holds(stamp_ns):
            return (f"stamp 0 (apply at the next tick, t = {stamp_ns / NS_PER_S:.3f} s) inside "
                    f"the throw's window: only the throw's own stamped commands apply there")
        return ""

    def abandon(self, newest: tuple[int | None, int | None]) -> None:
        """After a TIME_OUT: pace on through the window until a command newer than
        ``newest`` (the plant's stamps after :meth:`Plant.time_out`) arrives."""
        self._abandoned = newest

    def _paced(self, tick_ns: int, wall_ns: int) -> Step:
        if self._factor <= 0.0:
            return Step(TICK)
        if self._pace is None:
            self._pace = (wall_ns, tick_ns)  # from lockstep or a wait: one period from now
        due_ns = self._pace[0] + int((tick_ns + self._period_ns - self._pace[1]) / self._factor)
        if wall_ns - due_ns > PACE_CATCH_UP_NS:  # stalled: resume the pace, no burst
            self._pace = (wall_ns - int(self._period_ns / self._factor), tick_ns)
            return Step(TICK)
        return Step(TICK) if wall_ns >= due_ns else Step(WAIT, due_ns)

    def advance(self, plant: Plant, wall_ns: Callable[[], int], max_ticks: int,
                before_step: Callable[[], None] | None = None,
                on_sample: Callable[[Sample], None] | None = None,
                on_time: Callable[[int], None] | None = None) -> tuple[list[Sample], Step]:
        """Simulate the ticks this rule allows now, at most ``max_ticks``; returns the
        samples at their starts and the step that stopped it (TICK: more is due at once).
        Each tick's sample, with the inputs it holds (:meth:`Plant.settle`), goes to
        ``on_sample(sample)`` just before the tick is simulated, and the plant's new time
        to ``on_time(time_ns)`` (the node publishes /clock) right after it: so /clock t
        comes before the plant waits for the commands of t, the sample at t once they
        are in. A TIME_OUT is applied to ``plant`` on the way. ``before_step()`` runs
        before each decision (the node takes the commands already delivered);
        ``wall_ns()`` reads the wall clock."""
        samples: list[Sample] = []
        while len(samples) < max_ticks:
            if before_step is not None:
                before_step()
            step = self.next_step(plant.time_ns, plant.newest_stamps_ns, wall_ns())
            if step.action == WAIT:
                return samples, step
            if step.action == TIME_OUT:
                plant.time_out(step.waited_ns)
                self.abandon(plant.newest_stamps_ns)
                continue
            if self._window is not None and self._window is not self._noise_window:
                plant.reseed(self._window.start_ns)  # before the sample made next
                self._noise_window = self._window
            samples.append(plant.settle())
            if on_sample is not None:
                on_sample(samples[-1])
            plant.tick()
            if on_time is not None:
                on_time(plant.time_ns)
        return samples, Step(TICK)


@njit(cache=True)
def plant_period(x: np.ndarray, u: np.ndarray, h: float, substeps: int, theta_lower: float,
                 theta_upper: float, arm: ArmModel, law: ForceLaw) -> tuple[np.ndarray, float]:
    """One control period with the inputs ``u`` (2,) held: the model's RK4 step of ``h`` [s]
    per substep (the valve lag's t_c taken afresh at each, the exact force law) and the
    hard stops [rad] between substeps. Returns the new state (3,) and tau_p [N m] there.
    One compiled call per tick: calling the model per substep cost most of a tick."""
    for _ in range(substeps):
        x = rk4_step(x, u, h, arm, law)
        if x[THETA] <= theta_lower:
            x[THETA] = theta_lower
            x[THETA_DOT] = max(x[THETA_DOT], 0.0)
        elif x[THETA] >= theta_upper:
            x[THETA] = theta_upper
            x[THETA_DOT] = min(x[THETA_DOT], 0.0)
    return x, pam_torque(x[PRESSURE], x[THETA], arm, law)[0]


def _to_ns(stamp: float | None, stamp_ns: int | None) -> int | None:
    """Stamp in s (or exact ns) -> ns; None if not a finite number."""
    if stamp_ns is not None:
        return int(stamp_ns)
    try:
        stamp = float(stamp)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(stamp):
        return None
    return int(round(stamp * NS_PER_S))
