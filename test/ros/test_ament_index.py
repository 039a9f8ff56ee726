"""The ament index after install: what ``ros2 run pam_hybrid EXE`` relies on.

``ros2 run`` finds ``share/ament_index/resource_index/packages/pam_hybrid``
under a prefix on AMENT_PREFIX_PATH and executes ``<prefix>/lib/pam_hybrid/EXE``.
There is no ros2 CLI here, so these tests do the same lookup with
ament_index_python, with AMENT_PREFIX_PATH set to the install prefix alone, and
start what they find as a real process over real (localhost-only) DDS.

The install prefix is the virtualenv running the suite (``sys.prefix``) or else
the repository's ``.venv`` that ``make setup`` installs into; the wrappers in
``lib/pam_hybrid`` run that prefix's own interpreter, so the executables are
tested even when pytest runs from another one. With neither installed, every
test here fails and says what to run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pam_hybrid_msgs_py.wire import MONITOR_NODE, PACKAGE, PLANNER_NODE, PLANT_NODE
from pam_hybrid_testing.ros_harness import REPO, RosTestClient, ros_env

MARKER = Path("share") / "ament_index" / "resource_index" / "packages" / PACKAGE
# Where the package may be installed: the suite's own interpreter first, then `make setup`'s.
CANDIDATE_PREFIXES = (Path(sys.prefix), REPO / ".venv")
# executable -> the node it brings up
EXECUTABLES = {"planner": PLANNER_NODE, "plant": PLANT_NODE, "monitor": MONITOR_NODE}
CONSOLE_SCRIPTS = ("pam-planner", "pam-plant", "pam-monitor", "pam-hybrid")
# Generous: a node's first start may compile numba kernels, and CI is slow.
START_TIMEOUT_S = 180.0
STOP_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def prefix() -> Path:
    """The prefix the package is installed into; fails (naming what is missing) if none."""
    for candidate in CANDIDATE_PREFIXES:
        if (candidate / MARKER).is_file():
            return candidate
    pytest.fail(f"{PACKAGE} is not installed: no {MARKER} under "
                + " or ".join(str(p) for p in CANDIDATE_PREFIXES)
                + f" (this suite runs with {sys.executable}); run `make setup`, then the "
                "suite with .venv/bin/python (`make test`)", pytrace=False)


@pytest.fixture(autouse=True)
def ament_prefix(prefix: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Only the install prefix on the index path, as after `pip install` + sourcing nothing."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))


def _installed_prefix() -> Path:
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix(PACKAGE))


def _executable(exe: str) -> Path:
    return _installed_prefix() / "lib" / PACKAGE / exe


def test_index_finds_the_package(prefix: Path) -> None:
    from ament_index_python.packages import (
        get_package_share_directory,
        get_packages_with_prefixes,
    )

    assert PACKAGE in get_packages_with_prefixes()
    assert _installed_prefix().resolve() == prefix.resolve()
    share = Path(get_package_share_directory(PACKAGE))
    assert f"<name>{PACKAGE}</name>" in (share / "package.xml").read_text()


def test_installed_config_is_valid() -> None:
    """The params file shipped in share/ loads and validates (nodes get it via
    --params-file, tools via default_params_path())."""
    from ament_index_python.packages import get_package_share_directory

    from pam_hybrid_control.config.params import default_params_path, load_params

    installed = Path(get_package_share_directory(PACKAGE)) / "config" / "pam_hybrid.yaml"
    source = REPO / "config" / "pam_hybrid.yaml"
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
def test_console_script_is_installed(prefix: Path, script: str) -> None:
    path = prefix / "bin" / script
    assert path.is_file() and os.access(path, os.X_OK), f"{path} missing or not executable"


# --------------------------------------------------------------------------
# Starting the executables (domain and test client from conftest.py / ros_harness.py)


def _tail(log: Path, lines: int = 40) -> str:
    text = log.read_text(errors="replace") if log.exists() else ""
    return "\n".join(text.splitlines()[-lines:])


@pytest.mark.parametrize("exe", sorted(EXECUTABLES))
def test_executable_starts_its_node(exe: str, prefix: Path, ros_client: RosTestClient,
                                    ros_domain: int, tmp_path: Path) -> None:
    """Run ``lib/pam_hybrid/EXE`` as ros2 run would, with the installed params
    file: its node appears on the graph, and it exits 0 on SIGTERM and leaves."""
    from ament_index_python.packages import get_package_share_directory

    node_name = EXECUTABLES[exe]

    def on_graph() -> bool:
        return (node_name, "/") in ros_client.node.get_node_names_and_namespaces()

    params_file = Path(get_package_share_directory(PACKAGE)) / "config" / "pam_hybrid.yaml"
    assert not on_graph(), f"{node_name} already on domain {ros_domain}"
    env = ros_env({"AMENT_PREFIX_PATH": str(prefix)})
    env.pop("PYTHONPATH")  # the process must import the installed package ...
    log = tmp_path / f"{exe}.log"
    with open(log, "wb") as out:  # ... so it also runs outside the source tree
        proc = subprocess.Popen([str(_executable(exe)), "--ros-args", "--params-file",
                                 str(params_file)], cwd=tmp_path, env=env,
                                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
    try:
        ros_client.wait_until(lambda: on_graph() or proc.poll() is not None,
                              START_TIMEOUT_S, f"node {node_name} on the graph")
        assert on_graph(), (f"{exe} exited with {proc.poll()} before {node_name} appeared; "
                            f"output:\n{_tail(log)}")
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{exe} did not exit within {STOP_TIMEOUT_S:.0f} s of SIGTERM; "
                        f"output:\n{_tail(log)}")
        assert code == 0, f"{exe} exited with {code} on SIGTERM; output:\n{_tail(log)}"
        ros_client.wait_until(lambda: not on_graph(), STOP_TIMEOUT_S,
                              f"{node_name} to leave the graph after its process exited")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
