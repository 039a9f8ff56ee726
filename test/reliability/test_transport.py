"""The DDS transport the suite (and the soak) runs on, and the tool that watches for stalls.

docs/reliability.md ("DDS transport"): Fast DDS's shared-memory transport put the plant's
main thread to sleep for 333 ms when a participant matched and for 1 s after one was killed.
The default, ``udp`` (:data:`pam_hybrid_testing.ros_harness.DEFAULT_TRANSPORT`), keeps the
LOCALHOST discovery range the project's rules require and adds the profile
config/fastdds_udp_localhost.xml (pam_hybrid_control.config.dds), so that every participant
announces UDPv4 on 127.0.0.1 only and no shared-memory port is ever opened. These tests
check that (and that plain LOCALHOST does open shared-memory ports, whatever
``FASTDDS_BUILTIN_TRANSPORTS`` says), that nodes with and without the profile still talk,
and that the stall sampler the soak relies on sees a blocked main thread.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from pam_hybrid_control.config.dds import local_dds_environment
from pam_hybrid_msgs_py import JOINT_STATES
from pam_hybrid_testing import ros_harness
from pam_hybrid_testing.ros_harness import NodeProcess, RosTestClient
from pam_hybrid_testing.stalls import StallWatch


def fastdds_shared_memory_ports(pid: int) -> list[str]:
    """The Fast DDS shared-memory ports process ``pid`` has mapped (its own and its peers'
    listening ports; opening one is what runs the health check that stalls)."""
    maps = Path(f"/proc/{pid}/maps").read_text().splitlines()
    return sorted({line.split()[-1] for line in maps if "/dev/shm/fastrtps_port" in line})


def udp_addresses(pid: int) -> set[str]:
    """The local IPv4 addresses of the UDP sockets of process ``pid``."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    addresses = set()
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[9] in inodes:
            ip = bytes.fromhex(fields[1].split(":")[0])[::-1]
            addresses.add(".".join(str(b) for b in ip))
    return addresses


# Per transport of pam_hybrid_testing.ros_harness.TRANSPORTS: shared-memory ports mapped, and
# the local addresses of the UDP sockets (None: not checked; rmw_fastrtps binds its UDP
# transport to every interface under LOCALHOST, and announces and sends on 127.0.0.1).
EXPECTED = {"udp": (False, None), "shm": (True, set()), "shm+udp": (True, None)}

PROBE = textwrap.dedent("""
    import os, rclpy
    from pam_hybrid_msgs_py import JOINT_STATES
    rclpy.init()
    node = rclpy.create_node("pam_transport_probe")
    heard = []
    JOINT_STATES.subscription(node, heard.append)
    while not heard:
        rclpy.spin_once(node, timeout_sec=0.1)
    maps = open(f"/proc/{os.getpid()}/maps").read()
    print(int("/dev/shm/fastrtps_port" in maps))
""")


def test_processes_of_a_run_use_its_transport(ros_client: RosTestClient,
                                              node_log_dir: Path) -> None:
    """The in-process client and a node subprocess use the run's transport and still talk
    (the plant's joint states arrive); with the default ``udp``: no shared-memory port;
    with ``shm+udp`` and ``shm``: shared-memory ports mapped."""
    shared_memory, addresses = EXPECTED[ros_harness.current_transport()]
    with NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant") as plant:
        ros_client.wait_for_messages(JOINT_STATES, 5, ros_harness.START_TIMEOUT, process=plant)
        assert plant.proc is not None
        for name, pid in (("client", os.getpid()), ("plant", plant.proc.pid)):
            assert bool(fastdds_shared_memory_ports(pid)) == shared_memory, name
            if addresses is not None:
                assert udp_addresses(pid) == addresses, name


def probe_opens_shared_memory(env: dict[str, str]) -> bool:
    """Whether a participant started with ``env`` maps a shared-memory port once it hears
    the plant's joint states."""
    out = subprocess.run([sys.executable, "-c", PROBE], env=env,
                         capture_output=True, text=True, timeout=120, check=True).stdout.split()
    return out[-1] == "1"


def test_plain_localhost_range_opens_shared_memory_and_the_profile_does_not(
        node_log_dir: Path) -> None:
    """Why the default transport needs the profile: beside a plant with the package's
    profile, a participant under LOCALHOST alone maps shared-memory ports (rmw_fastrtps adds
    shared memory even when Fast DDS is told to use UDPv4 only), one with the profile maps
    none; both hear the plant. They run in a domain of their own: a participant of the
    run's transport (this test process's, on ``shm+udp``) would tell the probe a
    shared-memory port of its own to write to."""
    domain, lock = ros_harness.reserve_domain()
    with lock:
        own = {**local_dds_environment(), "ROS_DOMAIN_ID": str(domain)}
        plain = ros_harness.ros_env({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                                     "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
                                     "ROS_DOMAIN_ID": str(domain)})
        plain.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
        with NodeProcess("pam_hybrid_sim.plant_node", node_log_dir, name="plant", env=own):
            assert probe_opens_shared_memory(plain)
            assert not probe_opens_shared_memory(ros_harness.ros_env(own))


def test_stall_watch_sees_a_blocked_main_thread(tmp_path: Path) -> None:
    """A process whose main thread ticks every 4 ms sleeps 0.3 s once: the sampler reports
    that sleep as one blocked stall, its main thread found in clock_nanosleep."""
    script = textwrap.dedent("""
        import sys, time
        def tick(seconds):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                time.sleep(0.004)
        sys.stdin.readline()  # the sampler watches from here
        tick(0.5)
        print(time.monotonic(), flush=True)
        time.sleep(0.3)
        tick(0.5)
    """)
    child = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdin is not None and child.stdout is not None
    with StallWatch({"child": child.pid}, tmp_path / "stalls.jsonl") as watch:
        child.stdin.write("go\n")
        child.stdin.flush()
        asleep_at = float(child.stdout.readline())
        child.wait(60)
    stalls = watch.stalls()
    [stall] = [s for s in stalls if s.start <= asleep_at + 0.01 <= s.end] or [None]
    assert stall is not None, [s.describe() for s in stalls]
    assert stall.ms >= 290.0, stall.describe()
    assert stall.kind == "blocked" and stall.main_wait.startswith("clock_nanosleep"), \
        stall.describe()
