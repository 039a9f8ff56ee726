"""Every topic and service of pam_hybrid: names, types, units, QoS and the
conversions between the model's units and SI on the wire (REP 103).

Nodes import names from here and never spell them. Pressure is in MPa inside
the model and in Pa on every topic; :func:`pa_from_mpa` and :func:`mpa_from_pa`
are the one place where the two meet. See docs/interfaces.md.

:mod:`pam_hybrid_msgs_py.wire` holds what needs no ROS (names, units, the
command rule, JSON payloads) and is imported by the library layers; the message
types and QoS (:mod:`pam_hybrid_msgs_py.interfaces`, which imports rclpy) load
on first use of one of their names, so ``import pam_hybrid_msgs_py.wire`` stays
ROS-free.
"""

import importlib
from typing import Any

from pam_hybrid_msgs_py.wire import *  # noqa: F401,F403
from pam_hybrid_msgs_py.wire import __all__ as _WIRE


def __getattr__(name: str) -> Any:
    interfaces = importlib.import_module("pam_hybrid_msgs_py.interfaces")
    try:
        return getattr(interfaces, name)
    except AttributeError:
        raise AttributeError(f"module 'pam_hybrid_msgs_py' has no attribute {name!r}") from None


def __dir__() -> list[str]:
    interfaces = importlib.import_module("pam_hybrid_msgs_py.interfaces")
    return sorted(set(_WIRE) | set(interfaces.__all__))
