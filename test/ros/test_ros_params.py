"""The ROS parameter glue on in-process nodes: declaration, validation on set, overrides."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
import yaml
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.parameters import ParameterStore, declare_node_parameters
from pam_hybrid_control.ros.params_files import (
    check_ros_arguments,
    node_full_name,
    node_key_pattern,
)
from pam_hybrid_control.ros.rclpy_compat import parameter_overrides
from pam_hybrid_sim.plant import check_start_state

_names = itertools.count()


@pytest.fixture
def make_node(rclpy_context: None) -> Iterator:
    nodes: list[Node] = []

    def make(node_key: str = P.PLANT_NODE, overrides: dict | None = None, context=None,
             name: str | None = None, **kwargs) -> tuple[Node, ParameterStore]:
        node = Node(name or f"params_test_{next(_names)}", context=context,
                    parameter_overrides=[Parameter(k, value=v)
                                         for k, v in (overrides or {}).items()])
        nodes.append(node)
        return node, declare_node_parameters(node, node_key, **kwargs)

    yield make
    for node in nodes:
        node.destroy_node()


def test_declares_every_parameter_with_defaults_and_descriptors(make_node) -> None:
    defaults = P.load_params()
    node, store = make_node(P.PLANT_NODE)
    assert store.values == {**defaults.model, **defaults.plant}
    assert store.model_dict() == defaults.model_dict()
    for name, spec in {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[P.PLANT_NODE]}.items():
        value = node.get_parameter(name).value
        assert (list(value) if spec.kind is list else value) == store.values[name]
        descriptor = node.describe_parameter(name)
        assert spec.description in descriptor.description
        assert spec.allowed() in descriptor.description
        if spec.unit:
            assert spec.unit in descriptor.description
    coeffs = node.describe_parameter("model.force_low_coeffs")
    assert coeffs.type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert not node.has_parameter("task.mode")  # the planner's, not the plant's
    params = store.as_params()
    assert params.plant == defaults.plant and params.model == defaults.model


def test_bad_value_is_rejected_with_its_name_and_the_old_value_stays(make_node) -> None:
    node, store = make_node(P.PLANT_NODE)
    changes: list = []
    store.on_change(changes.append)
    for name, value in [("model.mass", -1.0), ("model.mass", "heavy"),
                        ("mismatch.inertia_scale", 0.0), ("substeps", 0),
                        ("command_timeout", float("nan")),
                        ("model.force_low_coeffs", [1.0, 2.0])]:
        old = store.values[name]
        [result] = node.set_parameters([Parameter(name, value=value)])
        assert not result.successful, (name, value)
        assert f"'{name}" in result.reason
        got = node.get_parameter(name).value
        assert (list(got) if isinstance(old, list) else got) == old
        assert store.values[name] == old
    assert changes == []


def test_cross_checks_see_the_whole_candidate(make_node) -> None:
    node, store = make_node(P.PLANT_NODE, extra_check=check_start_state)
    [result] = node.set_parameters([Parameter("model.theta_upper", value=-1.0)])
    assert not result.successful and "model.theta_upper" in result.reason
    [result] = node.set_parameters([Parameter("start.theta", value=2.0)])
    assert not result.successful and "start.theta" in result.reason

    planner, pstore = make_node(P.PLANNER_NODE)
    horizon = pstore.values["task.horizon"]
    [result] = planner.set_parameters([Parameter("task.via_time", value=horizon + 0.5)])
    assert not result.successful and "task.via_time" in result.reason
    # Together, atomically, the pair is consistent and accepted.
    result = planner.set_parameters_atomically([
        Parameter("task.horizon", value=horizon + 1.0),
        Parameter("task.via_time", value=horizon + 0.5)])
    assert result.successful, result.reason
    assert pstore.values["task.via_time"] == horizon + 0.5
    assert pstore.as_params().planner["task.horizon"] == horizon + 1.0


def test_good_value_is_coerced_stored_and_announced(make_node) -> None:
    node, store = make_node(P.PLANT_NODE)
    changes: list = []
    store.on_change(changes.append)
    [result] = node.set_parameters([Parameter("model.mass", value=2)])  # an int for a float
    assert result.successful, result.reason
    assert store.values["model.mass"] == 2.0 and isinstance(store.values["model.mass"], float)
    assert store.model_dict()["mass"] == 2.0
    coeffs = [1.0, -2.0, 3.0]
    [result] = node.set_parameters([Parameter("model.force_high_coeffs", value=coeffs)])
    assert result.successful, result.reason
    assert store.values["model.force_high_coeffs"] == coeffs
    assert changes == [["model.mass"], ["model.force_high_coeffs"]]


def test_invalid_initial_values_raise_parameter_error(make_node) -> None:
    with pytest.raises(P.ParameterError, match="mismatch.friction_scale") as err:
        make_node(P.PLANT_NODE, {"mismatch.friction_scale": -1.0}, name="bad_initial")
    assert err.value.node_name == "bad_initial"
    with pytest.raises(P.ParameterError, match="unknown parameter 'model.mas'"):
        make_node(P.PLANT_NODE, {"model.mas": 1.0})
    with pytest.raises(P.ParameterError, match="start.theta"):
        make_node(P.PLANT_NODE, {"start.theta": 5.0}, extra_check=check_start_state)


def test_params_file_overrides_defaults(tmp_path: Path, make_node, ros_domain: int) -> None:
    path = tmp_path / "custom.yaml"
    path.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"model": {"mass": 2.5}}},
        P.PLANT_NODE: {"ros__parameters": {"mismatch": {"force_scale": 0.9}, "substeps": 8}},
    }))
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=context)
    try:
        node, store = make_node(P.PLANT_NODE, context=context, name=P.PLANT_NODE)
        assert store.values["model.mass"] == 2.5
        assert store.values["mismatch.force_scale"] == 0.9
        assert store.values["substeps"] == 8
        assert store.values["model.inertia"] == P.load_params().model["model.inertia"]
        node.destroy_node()
    finally:
        context.try_shutdown()


@pytest.mark.parametrize("args", [[], ["pam-plant"], ["pam-plant", "--ros-args"],
                                  ["pam-plant", "-p", "substeps:=0"],
                                  ["pam-plant", "--ros-args", "--", "-p", "substeps:=0"]])
def test_only_ros_arguments_are_judged(args: list[str]) -> None:
    """A node started bare, or with a bad value outside ``--ros-args ... --`` (its own
    arguments), starts: there is nothing for rcl to read."""
    assert check_ros_arguments(args, P.PLANT_NODE) is None
    inside = [*args[:1], "--ros-args", "-p", "substeps:=0"]
    with pytest.raises(P.ParameterError, match="'substeps'"):
        check_ros_arguments(inside, P.PLANT_NODE)


@pytest.mark.parametrize("key,namespace,name,applies", [
    ("/**", "/arm1", "pam_plant", True),
    ("pam_plant", "/", "pam_plant", True),  # no leading slash: the root namespace
    ("pam_plant", "/arm1", "pam_plant", False),
    ("/arm1/pam_plant", "/arm1", "pam_plant", True),
    ("/arm2/pam_plant", "/arm1", "pam_plant", False),
    ("/arm1/*", "/arm1", "pam_plant", True),
    ("/*/pam_plant", "/arm1", "pam_plant", True),
    ("/*", "/arm1", "pam_plant", False),  # one token: the root namespace only
    ("/**/pam_plant", "/a/b", "pam_plant", True),
    ("/arm1/*", "/arm1", "pam_plant_b", True),
    ("/arm1/pam_plant", "/arm1", "pam_plant_b", False),
])
def test_params_file_keys_match_as_rcl_matches_them(tmp_path: Path, ros_domain: int, key: str,
                                                    namespace: str, name: str,
                                                    applies: bool) -> None:
    """The node keys the pre-check applies are the ones rcl applies (rcl's overrides of
    a real node), for the node's namespace and name as remapped."""
    path = tmp_path / "keyed.yaml"
    path.write_text(yaml.safe_dump({key: {"ros__parameters": {"substeps": 7}}}))
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=context)
    try:
        node = Node(name, namespace=namespace, context=context)
        rcl_applies = "substeps" in parameter_overrides(node)
        node.destroy_node()
    finally:
        context.try_shutdown()
    full_name = node_full_name(["--ros-args", "-r", f"__ns:={namespace}",
                                "-r", f"__node:={name}"], P.PLANT_NODE)
    assert full_name == f"{namespace.rstrip('/')}/{name}"
    assert rcl_applies == applies
    assert bool(node_key_pattern(key).match(full_name)) == applies
