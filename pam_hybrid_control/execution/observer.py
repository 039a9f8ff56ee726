"""The muscle pressure as the feedback and the re-plans see it: the valve lag's own
prediction from the command, corrected a little by each measurement (pure, no ROS).

The pressure sensor's noise (2 kPa on the `mild` and `hardware_like` plants) is small
against the pressure but not against what the plans are sensitive to: near the dead
zone's edge the muscle torque changes by tens of N m per 0.1 MPa. Fed back raw, the
noise made receding-horizon execution re-plan around it: from the oracle plan on the
`hardware_like` plant, mpc kept J at 987 without noise and took it to 7155 with it. The
valve model (docs/model.md: first-order lag, fill and vent time constants) predicts the
next pressure from the command far better than 2 kPa, so the estimate follows the model
and takes only ``gain`` of each measurement's difference (a correction time of 1 / gain
periods; identification fits the valve's time constants if they are wrong).
"""

from __future__ import annotations

import math

from pam_hybrid_control.model.arm import ArmModel


class PressureObserver:
    """The filtered pressure [MPa] of consecutive samples, ``period`` [s] apart, of
    the valve of ``arm``; ``gain`` in (0, 1] (1: the raw measurement)."""

    def __init__(self, arm: ArmModel, period: float, gain: float) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"pressure filter gain must lie in (0, 1], got {gain!r}")
        self.arm, self.period, self.gain = arm, period, gain
        self._last: tuple[int, float] | None = None  # (step, estimate)
        self._innovation_squares, self._innovations = 0.0, 0

    @property
    def uncertainty(self) -> float:
        """The estimate's standard error [MPa], from the measurements' scatter about the
        predictions so far (0 before the second sample). With sensor noise of variance s^2
        and a right valve model, the innovation (measured minus predicted) has variance
        s^2 * 2 / (2 - gain) and the estimate's error s^2 * gain / (2 - gain): gain / 2 of
        the innovation's."""
        if not self._innovations:
            return 0.0
        return math.sqrt(0.5 * self.gain * self._innovation_squares / self._innovations)

    def update(self, step: int, measured: float, p_ref_before: float) -> float:
        """The estimate at ``step`` from the pressure ``measured`` there [MPa];
        ``p_ref_before`` [MPa]: the valve command applied from the step before. A sample
        that does not follow the last one restarts the estimate from the measurement."""
        last = self._last
        if last is not None and last[0] == step:
            return last[1]
        if last is None or last[0] != step - 1 or not math.isfinite(last[1]):
            estimate = measured
        else:
            predicted = self.predict(last[1], p_ref_before)
            innovation = measured - predicted
            estimate = predicted + self.gain * innovation
            if math.isfinite(innovation):
                self._innovation_squares += innovation * innovation
                self._innovations += 1
        self._last = (step, estimate)
        return estimate

    def predict(self, pressure: float, p_ref: float) -> float:
        """The pressure one period after ``pressure`` under the command ``p_ref`` [MPa]:
        the exact solution of the lag (fill or vent time constant by the direction)."""
        arm = self.arm
        t_c = arm.tau_fill if p_ref > pressure else arm.tau_vent
        return p_ref + (pressure - p_ref) * math.exp(-self.period / t_c)
