"""Messages already delivered to a subscription, taken ahead of the executor.

After a late timer callback rclpy's executor runs the timer first (it yields
ready timers before subscriptions) and the queued messages only afterwards,
one per wait. A timer that judges "what has arrived" (the plant's command
intake, the planner's silence check) would then act on a stale view; taking
the delivered messages itself first keeps it current. Call it only from the
subscription's own callback group (here: the node's default, mutually
exclusive one), so that it never races the executor's own take.

A failure to take is never silent: it is logged once per reason and counted in
:func:`take_errors`. Only an rclpy without the take API disables taking for the
rest of the process (every message still arrives, through the executor, later).
"""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any

from rclpy.exceptions import InvalidHandle
from rclpy.logging import get_logger

from pam_hybrid_control.ros.rclpy_compat import TakeUnsupported, deliver, take_message

__all__ = ["take_delivered", "take_errors", "UNSUPPORTED"]

# The reason under which an rclpy without the take API is counted.
UNSUPPORTED = "unsupported"


class _TakeState:
    """Process-wide: whether taking works, and the failures so far by reason."""

    def __init__(self) -> None:
        self.supported = True
        self.errors: Counter[str] = Counter()
        self.lock = threading.Lock()

    def failed(self, reason: str, detail: str, logger: Any) -> None:
        with self.lock:
            self.errors[reason] += 1
            first = self.errors[reason] == 1
        if first:
            logger.error(f"take_delivered: {detail}"
                         + ("; messages now wait for the executor" if reason == UNSUPPORTED
                            else "; counted, later ones of this kind are not logged"))


_STATE = _TakeState()


def take_errors() -> dict[str, int]:
    """Failed takes so far, by reason (``unsupported``, or the exception's type name)."""
    with _STATE.lock:
        return dict(_STATE.errors)


def take_delivered(subscription: Any, limit: int, logger: Any = None) -> int:
    """Run ``subscription``'s callback for each message already delivered to it (at most
    ``limit``); the number taken.

    Returns early, silently, once the subscription is destroyed (at shutdown). Any other
    failure to take is logged once per reason on ``logger`` (default: the
    ``pam_hybrid.take_delivered`` logger), counted, and ends this call; only an rclpy
    that lacks the take API turns taking off for good. An exception raised by the
    callback itself propagates, as it would from the executor.
    """
    if not _STATE.supported:
        return 0
    log = logger if logger is not None else get_logger("pam_hybrid.take_delivered")
    taken_count = 0
    for _ in range(limit):
        try:
            taken = take_message(subscription)
        except InvalidHandle:  # destroyed at shutdown: nothing left to take
            return taken_count
        except TakeUnsupported as err:
            _STATE.supported = False
            _STATE.failed(UNSUPPORTED, str(err), log)
            return taken_count
        except Exception as err:  # an rcl error while taking: said and counted, not hidden
            _STATE.failed(type(err).__name__, f"taking from "
                          f"'{getattr(subscription, 'topic_name', '?')}' failed: "
                          f"{type(err).__name__}: {err}", log)
            return taken_count
        if taken is None:
            break
        deliver(subscription, taken)
        taken_count += 1
    return taken_count
