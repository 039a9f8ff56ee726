"""launch/pam_hybrid.launch.py: the nodes, executables and arguments it declares, and
the ``use_sim_time`` that planner and monitor get from the params file's plant clock mode.

The launch packages are not on PyPI, so the file is read as Python source (ast)
here, and its launch-free functions are run on their own; where ``launch_ros`` is
importable the description is also built for real.
"""

from __future__ import annotations

import ast
import importlib.util
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from pam_hybrid_control.config.dds import fastdds_profile_path
from pam_hybrid_control.config.params import default_params_path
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


def _launch_free(tree: ast.Module, *names: str) -> dict[str, object]:
    """The module-level functions and constants ``names`` of the launch file, run without
    the launch packages (they import only the project)."""
    def wanted(statement: ast.stmt) -> bool:
        if isinstance(statement, ast.FunctionDef):
            return statement.name in names
        return isinstance(statement, ast.Assign) and any(
            getattr(target, "id", None) in names for target in statement.targets)

    body = [statement for statement in tree.body if wanted(statement)]
    namespace: dict[str, object] = {}
    exec(compile(ast.Module(body=body, type_ignores=[]), str(LAUNCH_FILE), "exec"), namespace)
    return namespace


@pytest.fixture(scope="module")
def sim_time_of(tree: ast.Module) -> Callable[[str, str, str], bool]:
    return _launch_free(tree, "SIM_TIME_CHOICES", "plant_runs_lockstep", "sim_time_of")[
        "sim_time_of"]


def _params_file(tmp_path: Path, document: dict) -> str:
    path = tmp_path / "overrides.yaml"
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    return str(path)


def _clock(mode: str) -> dict:
    return {"ros__parameters": {"clock": {"mode": mode}}}


def test_planner_and_monitor_get_the_sim_time_and_the_plant_none(tree: ast.AST) -> None:
    started = {_literal_args(c)[1]: c for c in _calls(tree, "node")}
    assert len(started[PLANT_NODE].args) == 2  # no parameters of its own: it owns /clock
    for name in (PLANNER_NODE, MONITOR_NODE):
        (extra,) = [a for a in started[name].args if isinstance(a, ast.Dict)]
        values = dict(zip([k.value for k in extra.keys], extra.values, strict=True))
        assert getattr(values["use_sim_time"], "id", None) == "sim_time"
    (declared,) = [c for c in _calls(tree, "DeclareLaunchArgument")
                   if _literal_args(c)[0] == "use_sim_time"]
    default = {k.arg: k.value for k in declared.keywords}["default_value"]
    assert default.value == "auto"


def test_the_packaged_lockstep_plant_puts_planner_and_monitor_on_sim_time(sim_time_of) -> None:
    packaged = yaml.safe_load(default_params_path().read_text())
    assert packaged[PLANT_NODE]["ros__parameters"]["clock"]["mode"] == "lockstep"
    assert sim_time_of("auto", str(default_params_path()), "") is True
    assert sim_time_of("auto", str(default_params_path()), "arm1") is True


def test_a_wall_plant_in_the_params_file_keeps_them_on_the_system_clock(
        sim_time_of, tmp_path: Path) -> None:
    wall = _params_file(tmp_path, {PLANT_NODE: _clock("wall")})
    assert sim_time_of("auto", wall, "") is False
    assert sim_time_of("True", wall, "") is True  # an explicit choice wins


def test_a_file_without_the_clock_mode_leaves_the_packaged_default(
        sim_time_of, tmp_path: Path) -> None:
    other = _params_file(tmp_path, {PLANNER_NODE: {"ros__parameters": {"seed": 3}},
                                    "/**": {"ros__parameters": {"model": {"mass": 1.7}}}})
    assert sim_time_of("auto", other, "") is True
    assert sim_time_of("false", other, "") is False


def test_the_sections_that_apply_are_rcls_the_last_one_wins(sim_time_of, tmp_path: Path) -> None:
    namespaced = _params_file(tmp_path, {f"/arm1/{PLANT_NODE}": _clock("wall")})
    assert sim_time_of("auto", namespaced, "arm1") is False
    assert sim_time_of("auto", namespaced, "/arm1") is False
    assert sim_time_of("auto", namespaced, "") is True  # /pam_plant: not that section
    later_wins = _params_file(tmp_path, {"/**": _clock("wall"), PLANT_NODE: _clock("lockstep")})
    assert sim_time_of("auto", later_wins, "") is True
    assert sim_time_of("auto", later_wins, "arm1") is False  # only /** applies there


def test_an_unknown_choice_is_refused_with_the_choices(sim_time_of) -> None:
    with pytest.raises(ValueError, match="'yes'.*auto, true, false"):
        sim_time_of("yes", str(default_params_path()), "")


def test_under_the_localhost_range_the_nodes_get_the_udp_profile(tree: ast.Module) -> None:
    (factory,) = [f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == "node"]
    (launched,) = _calls(factory, "Node")
    keywords = {k.arg: k.value for k in launched.keywords}
    assert getattr(keywords["additional_env"], "id", None) == "dds_env"
    dds_environment = _launch_free(tree, "dds_environment")["dds_environment"]
    profile = dds_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"})
    assert profile["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert Path(profile["FASTRTPS_DEFAULT_PROFILES_FILE"]) == fastdds_profile_path()
    assert fastdds_profile_path().is_file()
    own = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "FASTRTPS_DEFAULT_PROFILES_FILE": "/my.xml"}
    assert dds_environment(own)["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/my.xml"  # the user's wins
    # Another range is left alone: the profile announces 127.0.0.1 only.
    assert dds_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}) == {}
    assert dds_environment({}) == {}


def test_setup_installs_it_to_share_launch() -> None:
    setup = (REPO / "setup.py").read_text()
    assert '(f"share/{PACKAGE}/launch", ["launch/pam_hybrid.launch.py"])' in setup
    assert '"config/fastdds_udp_localhost.xml"' in setup  # the profile the launch file uses


@pytest.mark.skipif(importlib.util.find_spec("launch_ros") is None,
                    reason="launch_ros is not installed (not on PyPI); run on a ROS install")
def test_the_description_builds_with_launch_ros() -> None:  # pragma: no cover - ROS installs
    spec = importlib.util.spec_from_file_location("pam_hybrid_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    names = {getattr(e, "name", None) for e in description.entities}
    assert ARGUMENTS <= names
