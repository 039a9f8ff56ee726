"""Streaming a plan as time-stamped commands (pure Python, no ROS).

Every command carries the time it is meant to take effect, ``start + k dt``,
and is sent ``lead`` seconds before it: transport and timer jitter then no
longer delay the feed-forward, which matters because the best plans are sharp
(shared/MODEL.md section 6). The plant holds, at each instant, the newest
command whose stamp has come. After the last planned command the stream ends
with the safe command (valve vented, no torque), stamped at the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAFE_COMMAND = (0.0, 0.0)  # P_ref [MPa], tau_m [N m]


@dataclass(frozen=True)
class Command:
    """One command: index k (N = the final safe command), apply time [s], P_ref [MPa],
    tau_m [N m]."""

    index: int
    stamp: float
    p_ref: float
    tau_m: float


class CommandStream:
    """The commands of a plan ``u`` (N, 2) [MPa, N m] applying from ``start`` [s]
    every ``period`` [s], each released ``lead`` [s] ahead of its stamp."""

    def __init__(self, u: np.ndarray, start: float, period: float, lead: float) -> None:
        if not np.all(np.isfinite(u)):
            raise ValueError("the plan holds non-finite controls")
        self.u = np.asarray(u, float)
        self.start, self.period, self.lead = start, period, lead
        self.next_index = 0

    @property
    def horizon(self) -> int:
        return self.u.shape[0]

    @property
    def end_time(self) -> float:
        """When the final safe command applies [s]."""
        return self.start + self.horizon * self.period

    @property
    def done(self) -> bool:
        return self.next_index > self.horizon

    def stamp(self, index: int) -> float:
        return self.start + index * self.period

    def due(self, now: float) -> list[Command]:
        """Every command not yet released whose release time (stamp - lead) has come."""
        out = []
        last = min(self.horizon, math.floor((now + self.lead - self.start) / self.period + 1e-9))
        while self.next_index <= last:
            k = self.next_index
            p_ref, tau_m = SAFE_COMMAND if k == self.horizon else self.u[k]
            out.append(Command(k, self.stamp(k), float(p_ref), float(tau_m)))
            self.next_index += 1
        return out
