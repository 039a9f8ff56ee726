"""The arm as last measured: state, the plant's stamps and the arrival times (no ROS).

The planner node writes each joint state and pressure here as it arrives; the
request logic and the running throw read it. Times are arguments (``received``,
``now``: the node's ROS clock [s], sim time under ``use_sim_time``; stamps: the
plant's clock [ns]), so that nothing here needs a clock but the wait, which is a
wall-clock guard (monotonic: a plant that is not there publishes no /clock either).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass
class LatestMeasurement:
    """The latest measured state [rad, rad/s, MPa], each part's plant stamp [ns] (0:
    none yet) and when it arrived [s, the node's clock] (-inf: never)."""

    theta: float = math.nan
    theta_dot: float = math.nan
    pressure: float = math.nan  # MPa
    joint_stamp_ns: int = 0
    pressure_stamp_ns: int = 0
    joint_received: float = -math.inf
    pressure_received: float = -math.inf
    _arrived: threading.Event = field(default_factory=threading.Event, repr=False,
                                      compare=False)

    def record_joint_state(self, theta: float, theta_dot: float, stamp_ns: int,
                           received: float) -> None:
        """A joint state [rad, rad/s] stamped ``stamp_ns`` arrived at ``received``."""
        self.theta, self.theta_dot, self.joint_received = theta, theta_dot, received
        self.joint_stamp_ns = stamp_ns
        self._arrived.set()

    def record_pressure(self, pressure: float, stamp_ns: int, received: float) -> None:
        """A pressure [MPa] stamped ``stamp_ns`` arrived at ``received``."""
        self.pressure, self.pressure_received = pressure, received
        self.pressure_stamp_ns = stamp_ns
        self._arrived.set()

    def stamped_since(self, since_ns: int) -> bool:
        """Both the joint state and the pressure are stamped at or after ``since_ns``."""
        return min(self.joint_stamp_ns, self.pressure_stamp_ns) >= since_ns

    @property
    def heard_both(self) -> bool:
        """A joint state and a pressure have arrived at least once."""
        return self.stamped_since(1)

    def age(self, now: float) -> float:
        """How long ago [s] the older of the joint state and the pressure arrived."""
        return now - min(self.joint_received, self.pressure_received)

    def silence(self, now: float) -> float:
        """How long ago [s] the latest joint state arrived."""
        return now - self.joint_received

    def state(self) -> np.ndarray:
        """x = [theta, theta_dot, P] (3,) [rad, rad/s, MPa]."""
        return np.array([self.theta, self.theta_dot, self.pressure])

    def step_in(self, start: float, period: float) -> int | None:
        """The index of the latest joint state on a plan's grid that starts at ``start``
        [s] every ``period`` [s] (negative before the start), or None before the first."""
        if self.joint_stamp_ns == 0:
            return None
        return int(round((self.joint_stamp_ns * 1e-9 - start) / period))

    def wake(self) -> None:
        """End a :meth:`wait_stamped_since` now (it looks at its ``cancel`` event again)."""
        self._arrived.set()

    def wait_stamped_since(self, since_ns: int, timeout: float,
                           cancel: threading.Event | None = None,
                           clock: Callable[[], float] = time.monotonic) -> bool:
        """Block until :meth:`stamped_since` ``since_ns`` holds (True), or ``timeout`` [s] on
        ``clock`` has passed, or ``cancel`` is set and :meth:`wake` called (False)."""
        deadline = clock() + timeout
        while True:
            self._arrived.clear()  # before the checks: an arrival after them wakes the wait
            if self.stamped_since(since_ns):
                return True
            remaining = deadline - clock()
            if (cancel is not None and cancel.is_set()) or remaining <= 0 or \
                    not self._arrived.wait(remaining):
                return False
