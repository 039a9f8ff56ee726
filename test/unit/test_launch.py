"""launch/pam_hybrid.launch.py: the nodes, executables and arguments it declares.

The launch packages are not on PyPI, so the file is read as Python source (ast)
here; where ``launch_ros`` is importable the description is also built for real.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

from pam_hybrid_msgs_py.wire import MONITOR_NODE, PACKAGE, PLANNER_NODE, PLANT_NODE

REPO = Path(__file__).resolve().parents[2]
LAUNCH_FILE = REPO / "launch" / "pam_hybrid.launch.py"
EXECUTABLES = {PLANT_NODE: "plant", PLANNER_NODE: "planner", MONITOR_NODE: "monitor"}
ARGUMENTS = {"params_file", "namespace", "use_sim_time", "record_dir"}


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call)
            and getattr(n.func, "id", getattr(n.func, "attr", None)) == name]


def _literal_args(call: ast.Call) -> list[object]:
    return [a.value for a in call.args if isinstance(a, ast.Constant)]


@pytest.fixture(scope="module")
def tree() -> ast.AST:
    return ast.parse(LAUNCH_FILE.read_text(), filename=str(LAUNCH_FILE))


def test_it_declares_the_documented_arguments(tree: ast.AST) -> None:
    declared = {_literal_args(c)[0] for c in _calls(tree, "DeclareLaunchArgument")}
    assert declared == ARGUMENTS
    used = {_literal_args(c)[0] for c in _calls(tree, "LaunchConfiguration")}
    assert used == ARGUMENTS  # every argument reaches the nodes


def test_it_starts_the_three_executables_under_their_node_names(tree: ast.AST) -> None:
    started = {tuple(_literal_args(c)[:2]) for c in _calls(tree, "node")}
    assert started == {(exe, name) for name, exe in EXECUTABLES.items()}
    # The executables are the ones the package installs for `ros2 run`.
    for exe in EXECUTABLES.values():
        assert (REPO / "scripts" / exe).is_file()


def test_every_node_gets_the_params_file_and_the_namespace(tree: ast.AST) -> None:
    (factory,) = [f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == "node"]
    (launched,) = _calls(factory, "Node")
    keywords = {k.arg: k.value for k in launched.keywords}
    assert getattr(keywords["package"], "id", None) == "PACKAGE"
    assert f'PACKAGE = "{PACKAGE}"' in LAUNCH_FILE.read_text()
    assert getattr(keywords["namespace"], "id", None) == "namespace"
    params = keywords["parameters"]
    assert isinstance(params, ast.List) and getattr(params.elts[0], "id", None) == "params_file"


def test_setup_installs_it_to_share_launch() -> None:
    setup = (REPO / "setup.py").read_text()
    assert '(f"share/{PACKAGE}/launch", ["launch/pam_hybrid.launch.py"])' in setup


@pytest.mark.skipif(importlib.util.find_spec("launch_ros") is None,
                    reason="launch_ros is not installed (not on PyPI); run on a ROS install")
def test_the_description_builds_with_launch_ros() -> None:  # pragma: no cover - ROS installs
    spec = importlib.util.spec_from_file_location("pam_hybrid_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    names = {getattr(e, "name", None) for e in description.entities}
    assert ARGUMENTS <= names
