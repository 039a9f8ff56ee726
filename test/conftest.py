"""Shared fixtures. ROS tests run on a domain of their own (see pam_hybrid_testing/ros_harness.py).

The domain is reserved and exported at import, before any test module can
call ``rclpy.init``; tests that need no ROS are unaffected.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the repo, uninstalled

from pam_hybrid_testing import ros_harness  # noqa: E402

ROS_DOMAIN_ID = ros_harness.configure_environment()


_SUITES = ("unit", "ros", "reliability")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "unit: library tests, no ROS nodes or DDS (test/unit)")
    config.addinivalue_line("markers", "ros: tests through real nodes over DDS (test/ros)")
    config.addinivalue_line("markers", "reliability: fault trials through real nodes "
                            "(test/reliability)")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark each test by the folder it lives in (``-m unit`` selects test/unit)."""
    for item in items:
        parts = Path(str(item.fspath)).parts
        for suite in _SUITES:
            if suite in parts:
                item.add_marker(getattr(pytest.mark, suite))


def pytest_report_header(config: pytest.Config) -> str:
    return f"ROS_DOMAIN_ID={ROS_DOMAIN_ID} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    """On a failure, attach the log tails of the node processes still running."""
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        for proc in ros_harness.live_processes():
            report.sections.append((f"log tail of {proc.name} ({proc.log_path})",
                                    proc.log_tail()))


@pytest.fixture(scope="session")
def default_plans() -> dict:
    """The default throw (config/pam_hybrid.yaml) planned from a cold start in both
    cost modes, once per session: ``{"pressure": Plan, "torque": Plan}``. Read-only:
    a test that needs other parameters plans its own."""
    from pam_hybrid_control.config.params import COST_MODES, load_params
    from pam_hybrid_control.throw.cold_start import plan_throw

    params = load_params()
    return {mode: plan_throw(params, mode) for mode in COST_MODES}


@pytest.fixture(scope="session")
def ros_domain() -> int:
    """This run's ROS_DOMAIN_ID (already in os.environ)."""
    return ROS_DOMAIN_ID


@pytest.fixture(scope="session")
def rclpy_context(ros_domain: int) -> Iterator[None]:
    """rclpy initialised once for the session on this run's domain, without
    signal handlers (pytest keeps its own)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield None
    finally:
        rclpy.try_shutdown()


@pytest.fixture(scope="module")
def ros_client(rclpy_context: None) -> Iterator[ros_harness.RosTestClient]:
    """An in-process test client node (one per test module)."""
    client = ros_harness.RosTestClient()
    try:
        yield client
    finally:
        client.destroy()


@pytest.fixture(scope="session")
def node_log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where node subprocesses write their logs."""
    return tmp_path_factory.mktemp("node_logs")


@pytest.fixture
def node_process(node_log_dir: Path) -> Iterator:
    """Factory ``node_process(module, **kwargs) -> NodeProcess`` (started); every
    process it started is stopped after the test."""
    started: list[ros_harness.NodeProcess] = []

    def start(module: str, **kwargs) -> ros_harness.NodeProcess:
        proc = ros_harness.NodeProcess(module, node_log_dir, **kwargs).start()
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.proc is not None and proc.returncode is None:
            proc.stop()
