"""The ament index after install: what ``ros2 run pam_hybrid EXE`` relies on.

``ros2 run`` finds ``share/ament_index/resource_index/packages/pam_hybrid``
under a prefix on AMENT_PREFIX_PATH and executes ``<prefix>/lib/pam_hybrid/EXE``.
There is no ros2 CLI here, so these tests do the same lookup with
ament_index_python, with AMENT_PREFIX_PATH set to the virtualenv that
``make setup`` installed the project into, and start what they find as a real
process over real (localhost-only) DDS.
"""

from __future__ import annotations

import fcntl
import importlib.util
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import pytest

PACKAGE = "pam_hybrid"
PREFIX = Path(sys.prefix)
MARKER = PREFIX / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
# executable -> (module that holds its main(), node name it brings up)
EXECUTABLES = {
    "planner": ("pam_hybrid_control.planner_node", "pam_planner"),
    "plant": ("pam_hybrid_sim.plant_node", "pam_plant"),
    "monitor": ("pam_hybrid_control.monitor_node", "pam_monitor"),
}
CONSOLE_SCRIPTS = ("pam-planner", "pam-plant", "pam-monitor", "pam-hybrid")
# Generous: a node's first start may compile numba kernels, and CI is slow.
START_TIMEOUT_S = 180.0
STOP_TIMEOUT_S = 30.0

pytestmark = pytest.mark.skipif(
    not MARKER.is_file(),
    reason=f"{PACKAGE} is not installed in sys.prefix={sys.prefix} (no {MARKER}); "
           "run `make setup` and the suite with .venv/bin/python (`make test`)",
)


@pytest.fixture(autouse=True)
def ament_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    """Only the virtualenv on the index path, as after `pip install` + sourcing nothing."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", sys.prefix)


def _installed_prefix() -> Path:
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix(PACKAGE))


def _executable(exe: str) -> Path:
    return _installed_prefix() / "lib" / PACKAGE / exe


def test_index_finds_the_package() -> None:
    from ament_index_python.packages import (
        get_package_share_directory,
        get_packages_with_prefixes,
    )

    assert PACKAGE in get_packages_with_prefixes()
    assert _installed_prefix().resolve() == PREFIX.resolve()
    share = Path(get_package_share_directory(PACKAGE))
    assert f"<name>{PACKAGE}</name>" in (share / "package.xml").read_text()


def test_installed_config_is_valid() -> None:
    """The params file shipped in share/ loads and validates (nodes get it via
    --params-file, tools via default_params_path())."""
    from ament_index_python.packages import get_package_share_directory

    from pam_hybrid_control.params import default_params_path, load_params

    installed = Path(get_package_share_directory(PACKAGE)) / "config" / "pam_hybrid.yaml"
    source = Path(__file__).resolve().parent.parent / "config" / "pam_hybrid.yaml"
    if source.is_file():  # a source checkout: the installed copy must be current
        assert installed.read_bytes() == source.read_bytes(), (
            f"{installed} differs from {source}: the install is stale, run `make setup`")
    params = load_params(installed)
    assert params.planner["task.mode"] in ("pressure", "torque")
    assert default_params_path().is_file()


@pytest.mark.parametrize("exe", sorted(EXECUTABLES))
def test_executable_is_installed(exe: str) -> None:
    path = _executable(exe)
    assert path.is_file(), f"{path} missing: ros2 run {PACKAGE} {exe} would fail"
    assert os.access(path, os.X_OK), f"{path} is not executable"


@pytest.mark.parametrize("script", CONSOLE_SCRIPTS)
def test_console_script_is_installed(script: str) -> None:
    path = PREFIX / "bin" / script
    assert path.is_file() and os.access(path, os.X_OK), f"{path} missing or not executable"


# --------------------------------------------------------------------------
# Starting the executables


def _reserve_domain() -> tuple[int, IO[Any]]:
    """A ROS_DOMAIN_ID in 1..100 that no other test process on this machine holds.

    Starts at a pid-derived id and takes the first one whose lock file can be
    locked; the lock lives as long as the returned file stays open.
    """
    lock_dir = Path(tempfile.gettempdir()) / "pam_hybrid_ros_domains"
    lock_dir.mkdir(exist_ok=True)
    start = os.getpid() % 100
    for i in range(100):
        domain = 1 + (start + i) % 100
        handle = open(lock_dir / f"{domain}.lock", "w")  # held open: it is the lock
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return domain, handle
    raise RuntimeError("no free ROS_DOMAIN_ID in 1..100")


class Probe:
    """An in-process rclpy node that watches the graph of one domain."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.domain = domain
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("ament_index_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def wait_until(self, condition: Any, timeout: float,
                   proc: subprocess.Popen | None = None) -> bool:
        """Spin until ``condition()`` holds; False on timeout or if ``proc`` exits."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            if proc is not None and proc.poll() is not None:
                return bool(condition())
            self.executor.spin_once(timeout_sec=0.2)
        return bool(condition())

    def has_node(self, name: str) -> bool:
        return (name, "/") in self.node.get_node_names_and_namespaces()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture(scope="module")
def probe() -> Iterator[Probe]:
    domain, lock = _reserve_domain()
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        patch.setenv("ROS_DOMAIN_ID", str(domain))
        probe = Probe(domain)
        try:
            yield probe
        finally:
            probe.close()
            lock.close()


def _tail(log: Path, lines: int = 40) -> str:
    text = log.read_text(errors="replace") if log.exists() else ""
    return "\n".join(text.splitlines()[-lines:])


@pytest.mark.parametrize("exe", sorted(EXECUTABLES))
def test_executable_starts_its_node(exe: str, probe: Probe, tmp_path: Path) -> None:
    """Run ``lib/pam_hybrid/EXE`` as ros2 run would, with the installed params
    file: its node appears on the graph, and it exits 0 on SIGTERM and leaves."""
    module, node_name = EXECUTABLES[exe]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} does not exist yet (the {exe} node is being written)")
    from ament_index_python.packages import get_package_share_directory

    params_file = Path(get_package_share_directory(PACKAGE)) / "config" / "pam_hybrid.yaml"
    assert not probe.has_node(node_name), f"{node_name} already on domain {probe.domain}"
    env = dict(os.environ, ROS_DOMAIN_ID=str(probe.domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", AMENT_PREFIX_PATH=sys.prefix)
    log = tmp_path / f"{exe}.log"
    # cwd outside the source tree: the process must import the installed package.
    with open(log, "wb") as out:
        proc = subprocess.Popen([str(_executable(exe)), "--ros-args", "--params-file",
                                 str(params_file)], cwd=tmp_path, env=env,
                                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
    try:
        up = probe.wait_until(lambda: probe.has_node(node_name), START_TIMEOUT_S, proc)
        assert up, (f"{node_name} did not appear within {START_TIMEOUT_S:.0f} s "
                    f"(exit code {proc.poll()}); output:\n{_tail(log)}")
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{exe} did not exit within {STOP_TIMEOUT_S:.0f} s of SIGTERM; "
                        f"output:\n{_tail(log)}")
        assert code == 0, f"{exe} exited with {code} on SIGTERM; output:\n{_tail(log)}"
        gone = probe.wait_until(lambda: not probe.has_node(node_name), STOP_TIMEOUT_S)
        assert gone, f"{node_name} still on the graph after its process exited"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
