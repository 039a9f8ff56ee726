"""Messages already delivered to a subscription, taken ahead of the executor.

After a late timer callback rclpy's executor runs the timer first (it yields
ready timers before subscriptions) and the queued messages only afterwards,
one per wait. A timer that judges "what has arrived" (the plant's command
intake, the planner's silence check) would then act on a stale view; taking
the delivered messages itself first keeps it current. Call it only from the
subscription's own callback group (here: the node's default, mutually
exclusive one), so that it never races the executor's own take.
"""

from __future__ import annotations

from typing import Any

from rclpy.subscription import Subscription


def take_delivered(subscription: Any, limit: int) -> int:
    """Run ``subscription``'s callback for each message already delivered to it (at most
    ``limit``); the number taken. Returns early (0 more) once the subscription is
    destroyed, e.g. at shutdown."""
    taken_count = 0
    for _ in range(limit):
        try:
            with subscription.handle:
                taken = subscription.handle.take_message(subscription.msg_type,
                                                         subscription.raw)
        except Exception:  # destroyed at shutdown, or an rclpy without this API
            return taken_count
        if taken is None:
            break
        # As the executor calls it: with the message info if the callback takes it.
        if subscription._callback_type is Subscription.CallbackType.MessageOnly:
            subscription.callback(taken[0])
        else:
            subscription.callback(*taken)
        taken_count += 1
    return taken_count
