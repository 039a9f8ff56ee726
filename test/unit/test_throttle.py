"""The node's cheap warning throttle (rclpy's own decides from the caller's frame on
every call, ~0.6 ms, which a flood of bad commands turned into a stall)."""

from __future__ import annotations

from pam_hybrid_control.ros.throttle import ThrottledWarnings


class Recorder:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def warning(self, message: str) -> None:
        self.lines.append(message)


def test_one_line_per_key_and_period_and_the_next_says_how_many_were_suppressed() -> None:
    clock = [0.0]
    logger = Recorder()
    warnings = ThrottledWarnings(logger, period=1.0, now=lambda: clock[0])
    assert warnings.warning("nan", "rejected nan")
    for _ in range(999):
        clock[0] += 0.0009
        assert not warnings.warning("nan", "rejected nan")
    assert warnings.warning("inf", "rejected inf")  # another key is its own
    clock[0] = 1.0
    assert warnings.warning("nan", "rejected nan")
    assert logger.lines == ["rejected nan", "rejected inf",
                            "rejected nan (and 999 more like it since the last such line)"]
