"""take_delivered never fails silently: each failure is logged once and counted, and
only an rclpy without the take API turns taking off (on stand-in subscriptions)."""

from __future__ import annotations

from typing import Any

import pytest
from rclpy.exceptions import InvalidHandle
from rclpy.subscription import Subscription

from pam_hybrid_control.ros import queue


class Logger:
    def __init__(self) -> None:
        self.errors: list[str] = []

    def error(self, text: str) -> None:
        self.errors.append(text)


class Handle:
    """A subscription handle holding ``delivered`` messages, or raising ``fault``."""

    def __init__(self, delivered: list[Any], fault: BaseException | None = None,
                 on_enter: BaseException | None = None) -> None:
        self.delivered = list(delivered)
        self.fault = fault
        self.on_enter = on_enter

    def __enter__(self) -> Handle:
        if self.on_enter is not None:
            raise self.on_enter
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def take_message(self, msg_type: Any, raw: bool) -> tuple[Any, Any] | None:
        if self.fault is not None:
            raise self.fault
        return (self.delivered.pop(0), {"info": True}) if self.delivered else None


class Sub:
    """The attributes of rclpy's Subscription that taking uses."""

    def __init__(self, handle: Any, with_info: bool = False) -> None:
        self.handle = handle
        self.msg_type, self.raw, self.topic_name = object, False, "/joint_states"
        self.received: list[tuple[Any, ...]] = []
        self._callback_type = (Subscription.CallbackType.WithMessageInfo if with_info
                               else Subscription.CallbackType.MessageOnly)

    def callback(self, *args: Any) -> None:
        self.received.append(args)


@pytest.fixture(autouse=True)
def fresh_state(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test starts in a process where taking has never failed."""
    monkeypatch.setattr(queue, "_STATE", queue._TakeState())


def test_takes_what_was_delivered_up_to_the_limit() -> None:
    sub = Sub(Handle(["a", "b", "c"]))
    assert queue.take_delivered(sub, 2, Logger()) == 2
    assert sub.received == [("a",), ("b",)]
    with_info = Sub(Handle(["d"]), with_info=True)
    assert queue.take_delivered(with_info, 10, Logger()) == 1
    assert with_info.received == [("d", {"info": True})]
    assert queue.take_errors() == {}


def test_a_destroyed_subscription_ends_the_take_silently() -> None:
    logger = Logger()
    sub = Sub(Handle(["a"], on_enter=InvalidHandle("destroyed")))
    assert queue.take_delivered(sub, 5, logger) == 0
    assert logger.errors == [] and queue.take_errors() == {}
    assert queue.take_delivered(Sub(Handle(["b"])), 5, logger) == 1  # still on


def test_an_rcl_error_is_logged_once_counted_each_time_and_taking_goes_on() -> None:
    logger = Logger()
    broken = Sub(Handle(["a"], fault=RuntimeError("rcl_take failed: bad alloc")))
    assert queue.take_delivered(broken, 5, logger) == 0
    assert queue.take_delivered(broken, 5, logger) == 0
    assert queue.take_errors() == {"RuntimeError": 2}
    [line] = logger.errors
    assert "/joint_states" in line and "rcl_take failed: bad alloc" in line
    good = Sub(Handle(["b"]))
    assert queue.take_delivered(good, 5, logger) == 1 and good.received == [("b",)]


def test_an_rclpy_without_the_take_api_turns_taking_off_and_says_so() -> None:
    logger = Logger()
    assert queue.take_delivered(Sub(object()), 5, logger) == 0
    assert queue.take_errors() == {queue.UNSUPPORTED: 1}
    [line] = logger.errors
    assert "take_message" in line and "executor" in line
    good = Sub(Handle(["b"]))
    assert queue.take_delivered(good, 5, logger) == 0 and good.received == []
    assert len(logger.errors) == 1
