"""Every topic and service of pam_hybrid: names, types, units, QoS and the
conversions between the model's units and SI on the wire (REP 103).

Nodes import names from here and never spell them. Pressure is in MPa inside
the model and in Pa on every topic; :func:`pa_from_mpa` and :func:`mpa_from_pa`
are the one place where the two meet. See docs/interfaces.md.
"""

from .interfaces import *  # noqa: F401,F403
from .interfaces import __all__  # noqa: F401
