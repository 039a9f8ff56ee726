"""A running solve's progress for the people waiting on it (no ROS).

:class:`PlanningProgress` is the ``progress`` callback of
:func:`pam_hybrid_control.throw.cold_start.plan_throw` for the planner node: at most one
progress event every :data:`EVENT_INTERVAL` s of wall time (the node publishes it on
``plan/events``), a log line every :data:`LOG_INTERVAL` s, and once the plan is made one
line per start family (:meth:`PlanningProgress.family_lines`). The start families of the
cold start run in parallel threads, so the callback is thread-safe.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pam_hybrid_control.config.params import START_FAMILIES
from pam_hybrid_control.throw.cold_start import Plan
from pam_hybrid_msgs_py.wire import PROGRESS_EVENT

EVENT_INTERVAL = 0.25  # s of wall time between two progress events, at least
LOG_INTERVAL = 2.0  # s of wall time between two progress log lines, at least
# Stages of plan_throw that do not start with their family's name: the terminal burst's
# ranking solves ("ranking burst 0.120s"). A re-plan's single solve is "warm_start".
_STAGE_PREFIXES = {"ranking burst": "terminal_burst"}
WARM_START = "warm_start"


def start_family(stage: str) -> str:
    """The start family (config.params.START_FAMILIES, or ``warm_start``) of a stage or
    candidate name of plan_throw, e.g. ``precharge_0.100MPa eps=0.1N`` -> ``precharge``;
    "" if it names none."""
    for prefix, family in _STAGE_PREFIXES.items():
        if stage.startswith(prefix):
            return family
    return next((f for f in (*START_FAMILIES, WARM_START) if stage.startswith(f)), "")


@dataclass
class _Tally:
    last: float  # s, monotonic: the family's latest report


class PlanningProgress:
    """Progress callback ``(stage, iteration, cost)`` of plan_throw that sends
    ``publish(event)`` (a progress event, JSON-ready) at most every ``event_interval`` s
    and ``log(line)`` at most every ``log_interval`` s of ``clock`` (s, monotonic)."""

    def __init__(self, publish: Callable[[dict[str, Any]], None], log: Callable[[str], None],
                 event_interval: float = EVENT_INTERVAL, log_interval: float = LOG_INTERVAL,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._publish, self._log, self._clock = publish, log, clock
        self._event_interval, self._log_interval = event_interval, log_interval
        self._lock = threading.Lock()
        self.started = clock()
        self._last_event = self._last_log = -math.inf
        self._families: dict[str, _Tally] = {}
        self.events = 0  # progress events published

    def __call__(self, stage: str, iteration: int, cost: float) -> None:
        now = self._clock()
        family = start_family(stage)
        with self._lock:
            self._families.setdefault(family, _Tally(now)).last = now
            send = now - self._last_event >= self._event_interval
            say = now - self._last_log >= self._log_interval
            if send:
                self._last_event = now
                self.events += 1
            if say:
                self._last_log = now
        elapsed = now - self.started
        if send:
            self._publish(progress_event(stage, family, iteration, cost, elapsed))
        if say:
            self._log(f"  {stage}: iteration {iteration}, J = {cost:.4f} ({elapsed:.1f} s)")

    def family_lines(self, plan: Plan) -> list[str]:
        """One line per start family of ``plan``: its candidates, best cost, iterations
        and when [s of wall time since planning began] it last reported."""
        lines = []
        families: dict[str, list] = {}
        for candidate in plan.candidates:
            families.setdefault(start_family(candidate.name), []).append(candidate)
        for family, candidates in families.items():
            best = min(candidates, key=lambda c: c.cost if math.isfinite(c.cost) else math.inf)
            tally = self._families.get(family)
            span = f", last report at {tally.last - self.started:.1f} s" if tally else ""
            chosen = " (chosen)" if best.name == plan.chosen else ""
            lines.append(f"start {family or '?'}: {len(candidates)} candidate"
                         f"{'s' if len(candidates) != 1 else ''}, best {best.name} "
                         f"J = {best.cost:.4f}{chosen}, "
                         f"{sum(c.iterations for c in candidates)} iterations{span}")
        return lines


def progress_event(stage: str, family: str, iteration: int, cost: float,
                   elapsed: float) -> dict[str, Any]:
    """The progress event of plan/events: no throw id yet (the plan is not made), the
    ``stage`` and start ``family`` reporting, its ``iteration`` and ``cost``, and the
    ``elapsed`` wall time [s] since planning began."""
    return {"event": PROGRESS_EVENT, "throw_id": "", "stage": stage, "start": family,
            "iteration": int(iteration), "cost": float(cost), "elapsed_s": round(elapsed, 3)}

