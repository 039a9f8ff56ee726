"""The DDS environment pam_hybrid's processes run in: this machine only, no shared memory.

Discovery stays on the machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) and, with the
Fast DDS profile ``config/fastdds_udp_localhost.xml``, data and discovery go over UDP on
127.0.0.1: Fast DDS's shared-memory transport, which rmw_fastrtps adds under LOCALHOST,
stays idle (docs/reliability.md, "DDS transport": its port health check put surviving
nodes to sleep for up to 1 s after a peer was killed). The demo, the experiment, the test
harness and the launch file all take their settings from here.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from pam_hybrid_control.config.params import package_file

DISCOVERY_RANGE_VARIABLE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DISCOVERY_RANGE = "LOCALHOST"
PROFILES_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"  # Fast DDS 2.x, as in Jazzy
DDS_VARIABLES = (DISCOVERY_RANGE_VARIABLE, PROFILES_VARIABLE)  # what local_dds_environment sets


def fastdds_profile_path() -> Path:
    """The package's Fast DDS participant profile (UDPv4 on 127.0.0.1)."""
    return package_file(Path("config") / "fastdds_udp_localhost.xml")


def local_dds_environment(current: Mapping[str, str] | None = None) -> dict[str, str]:
    """The variables that keep DDS on this machine and off shared memory.

    ``current``: an environment whose own Fast DDS profile, if it names one, is kept (a
    user's profile wins over the package's).
    """
    profile = (current or {}).get(PROFILES_VARIABLE) or str(fastdds_profile_path())
    return {DISCOVERY_RANGE_VARIABLE: DISCOVERY_RANGE, PROFILES_VARIABLE: profile}
