"""The ROS parameter glue on in-process nodes: declaration, descriptors, validation and
types of a set through the node's real parameter services, overrides."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
import yaml
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rcl_interfaces.srv import (
    DescribeParameters,
    GetParameters,
    GetParameterTypes,
    ListParameters,
    SetParameters,
    SetParametersAtomically,
)
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_dict_from_yaml_file, parameter_value_to_python

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.parameters import ParameterStore, declare_node_parameters
from pam_hybrid_control.ros.params_files import (
    check_ros_arguments,
    node_full_name,
    node_key_pattern,
)
from pam_hybrid_control.ros.rclpy_compat import parameter_overrides
from pam_hybrid_msgs_py import MONITOR_NODE, PLANNER_NODE, PLANT_NODE
from pam_hybrid_sim.plant import check_start_state
from pam_hybrid_testing.ros_harness import START_TIMEOUT, NodeProcess, RosTestClient

_names = itertools.count()
# Not the pytest process's memory: what lock_memory does is tested on the node processes.
UNLOCKED = {"lock_memory": False}


class ParameterServices:
    """A node's real parameter services, called through the test client.

    Every request is resent until answered: a request that reaches a server before the
    server has matched the client's reader is never answered, and every call here is
    idempotent (a set of the same values twice sets them once).
    """

    def __init__(self, client: RosTestClient, full_name: str,
                 process: NodeProcess | None = None) -> None:
        self.client, self.full_name, self.process = client, full_name, process

    def call(self, srv_type: Any, service: str, **fields: Any) -> Any:
        return self.client.call_resending((srv_type, f"{self.full_name}/{service}"),
                                          lambda: srv_type.Request(**fields),
                                          START_TIMEOUT, self.process)

    def set(self, name: str, value: Any) -> SetParametersResult:
        [result] = self.call(SetParameters, "set_parameters",
                             parameters=[Parameter(name, value=value).to_parameter_msg()]
                             ).results
        return result

    def set_atomically(self, values: dict[str, Any]) -> SetParametersResult:
        return self.call(SetParametersAtomically, "set_parameters_atomically", parameters=[
            Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]).result

    def load(self, path: Path) -> dict[str, str]:
        """``ros2 param load``: the file as rclpy's loader types it, in one set_parameters
        call; the reasons of the refused parameters, by name."""
        loaded = parameter_dict_from_yaml_file(str(path))
        results = self.call(SetParameters, "set_parameters",
                            parameters=list(loaded.values())).results
        return {n: r.reason for n, r in zip(loaded, results, strict=True) if not r.successful}

    def names(self) -> list[str]:
        return sorted(self.call(ListParameters, "list_parameters").result.names)

    def values(self, names: list[str]) -> dict[str, Any]:
        values = self.call(GetParameters, "get_parameters", names=names).values
        return {n: parameter_value_to_python(v) for n, v in zip(names, values, strict=True)}

    def get(self, name: str) -> Any:
        return self.values([name])[name]

    def types(self, names: list[str]) -> dict[str, int]:
        """Each parameter's type, the same in its value and its descriptor."""
        kinds = self.call(GetParameterTypes, "get_parameter_types", names=names).types
        assert [d.type for d in self.describe(names)] == list(kinds)
        return dict(zip(names, kinds, strict=True))

    def type_of(self, name: str) -> int:
        return self.types([name])[name]

    def describe(self, names: list[str]) -> list[ParameterDescriptor]:
        return list(self.call(DescribeParameters, "describe_parameters", names=names)
                    .descriptors)


@pytest.fixture
def make_node(rclpy_context: None) -> Iterator:
    nodes: list[Node] = []

    def make(node_key: str = P.PLANT_NODE, overrides: dict | None = None, context=None,
             name: str | None = None, **kwargs) -> tuple[Node, ParameterStore]:
        node = Node(name or f"params_test_{next(_names)}", context=context,
                    parameter_overrides=[Parameter(k, value=v)
                                         for k, v in {**UNLOCKED, **(overrides or {})}.items()])
        nodes.append(node)
        return node, declare_node_parameters(node, node_key, **kwargs)

    yield make
    for node in nodes:
        node.destroy_node()


@pytest.fixture
def served(make_node, ros_client: RosTestClient) -> Iterator:
    """Factory ``served(node_key, **make_node_kwargs) -> (node, store, services)``: an
    in-process node spun by the test client's executor, its services called by it."""
    nodes: list[Node] = []

    def serve(node_key: str = P.PLANT_NODE, **kwargs) -> tuple[Node, ParameterStore,
                                                                ParameterServices]:
        node, store = make_node(node_key, **kwargs)
        ros_client.executor.add_node(node)
        nodes.append(node)
        return node, store, ParameterServices(ros_client, node.get_fully_qualified_name())

    yield serve
    for node in nodes:
        ros_client.executor.remove_node(node)


ROS_TYPE = {float: ParameterType.PARAMETER_DOUBLE, int: ParameterType.PARAMETER_INTEGER,
            bool: ParameterType.PARAMETER_BOOL, str: ParameterType.PARAMETER_STRING}


def ros_type(spec: P.Spec) -> int:
    if spec.kind is list:
        return (ParameterType.PARAMETER_STRING_ARRAY if spec.item is str
                else ParameterType.PARAMETER_DOUBLE_ARRAY)
    return ROS_TYPE[spec.kind]


@pytest.mark.parametrize("node_key", [P.PLANNER_NODE, P.PLANT_NODE, P.MONITOR_NODE])
def test_declares_every_parameter_with_defaults_and_descriptors(make_node, node_key) -> None:
    defaults = P.load_params()
    node, store = make_node(node_key)
    assert store.values == {**defaults.model, **defaults.section(node_key), **UNLOCKED}
    assert store.model_dict() == defaults.model_dict()
    for name, spec in {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[node_key]}.items():
        value = node.get_parameter(name).value
        assert (list(value) if spec.kind is list else value) == store.values[name]
        descriptor = node.describe_parameter(name)
        assert spec.description in descriptor.description
        assert spec.allowed() in descriptor.description
        if spec.unit:
            assert spec.unit in descriptor.description
        assert descriptor.type == ros_type(spec), name
        assert not descriptor.read_only, name  # every node takes every change at run time
        bounded = spec.kind in (float, int) and (spec.low, spec.high) != (None, None)
        ranges = list(descriptor.floating_point_range) + list(descriptor.integer_range)
        assert len(ranges) == bounded, name
        if bounded:
            [limits] = ranges
            assert limits.from_value == (-math.inf if spec.low is None else spec.low), name
            assert limits.to_value == (math.inf if spec.high is None else spec.high), name
            assert type(limits.from_value) is spec.kind
    assert not node.has_parameter("task.mode" if node_key != P.PLANNER_NODE else "substeps")
    params = store.as_params()
    assert params.section(node_key) == store.section and params.model == defaults.model


def test_bad_value_is_refused_with_its_name_and_everything_stays(served) -> None:
    node, store, services = served(P.PLANT_NODE)
    changes: list = []
    store.on_change(changes.append)
    for name, value in [("model.mass", -1.0), ("model.mass", "heavy"), ("model.mass", "1e400"),
                        ("mismatch.inertia_scale", 0.0), ("substeps", 0), ("substeps", 2.0),
                        ("command_timeout", float("nan")),
                        ("model.force_low_coeffs", [1.0, 2.0])]:
        old, old_type = store.values[name], services.type_of(name)
        result = services.set(name, value)
        assert not result.successful, (name, value)
        assert f"parameter '{name}'" in result.reason, result.reason
        assert services.get(name) == old and store.values[name] == old
        # rclpy alone would have recorded the refused value's type in the descriptor.
        assert services.type_of(name) == old_type, name
    assert changes == []


def test_cross_checks_see_the_whole_candidate(served) -> None:
    _, _, plant = served(P.PLANT_NODE, extra_check=check_start_state)
    result = plant.set("model.theta_upper", -1.0)
    assert not result.successful and "model.theta_upper" in result.reason
    result = plant.set("start.theta", 2.0)
    assert not result.successful and "start.theta" in result.reason

    _, pstore, planner = served(P.PLANNER_NODE)
    horizon = pstore.values["task.horizon"]
    result = planner.set("task.via_time", horizon + 0.5)
    assert not result.successful and "task.via_time" in result.reason
    # Together, atomically, the pair is consistent and accepted.
    result = planner.set_atomically({"task.horizon": horizon + 1.0,
                                     "task.via_time": horizon + 0.5})
    assert result.successful, result.reason
    assert pstore.values["task.via_time"] == horizon + 0.5
    assert pstore.as_params().planner["task.horizon"] == horizon + 1.0


@pytest.mark.parametrize("name,value,stored", [
    ("solver.tolerance", "1e-6", 1e-6),  # `ros2 param set ... 1e-6`: YAML 1.1 reads a string
    ("solver.tolerance", "2.5E-7", 2.5e-7),
    ("task.horizon", 4, 4.0),  # `ros2 param set ... task.horizon 4`: an integer
    ("solver.continuation_widths", [300, 30, 3], [300.0, 30.0, 3.0]),
    ("solver.precharge_levels_mpa", "[6.4e-1, 0.66]", [0.64, 0.66]),  # a list rclpy could not type
])
def test_any_number_spelling_is_taken_for_a_float_and_stays_a_double(
        served, name: str, value: Any, stored: Any) -> None:
    node, store, services = served(P.PLANNER_NODE)
    changes: list = []
    store.on_change(changes.append)
    result = services.set(name, value)
    assert result.successful, result.reason
    assert services.get(name) == stored == store.values[name]
    kind = ParameterType.PARAMETER_DOUBLE_ARRAY if isinstance(stored, list) \
        else ParameterType.PARAMETER_DOUBLE
    assert services.type_of(name) == kind == node.get_parameter(name).type_.value
    assert changes and all(names == [name] for names in changes)


def test_a_read_only_parameter_set_to_its_value_changes_nothing(served) -> None:
    """As ``ros2 param load`` of a dump does with rclpy's own read-only parameter."""
    node, _, services = served(P.MONITOR_NODE)
    name = "start_type_description_service"
    current = node.get_parameter(name).value
    [descriptor] = services.describe([name])
    assert descriptor.read_only
    assert services.set(name, current).successful
    assert services.set_atomically({name: current, "end_margin": 2.0}).successful
    assert services.get("end_margin") == 2.0
    refused = services.set(name, not current)
    assert not refused.successful and name in refused.reason
    assert services.get(name) == current


def test_initial_values_are_judged_and_stored_in_their_own_types(make_node) -> None:
    node, store = make_node(P.PLANNER_NODE, {"task.horizon": 4, "solver.tolerance": "1e-6",
                                             "solver.continuation_widths": [30, 3]})
    assert store.values["task.horizon"] == 4.0 and store.values["solver.tolerance"] == 1e-6
    for name in ("task.horizon", "solver.tolerance"):
        assert node.get_parameter(name).type_ == Parameter.Type.DOUBLE, name
        assert node.describe_parameter(name).type == ParameterType.PARAMETER_DOUBLE, name
    assert node.get_parameter("solver.continuation_widths").type_ == \
        Parameter.Type.DOUBLE_ARRAY
    assert node.describe_parameter("task.horizon").floating_point_range[0].to_value == \
        P.MAX_HORIZON


def test_invalid_initial_values_raise_parameter_error(make_node) -> None:
    # Out of the declared range too: the node's own reason, not rclpy's.
    with pytest.raises(P.ParameterError, match="parameter 'mismatch.friction_scale'") as err:
        make_node(P.PLANT_NODE, {"mismatch.friction_scale": -1.0}, name="bad_initial")
    assert err.value.node_name == "bad_initial"
    with pytest.raises(P.ParameterError, match="unknown parameter 'model.mas'"):
        make_node(P.PLANT_NODE, {"model.mas": 1.0})
    with pytest.raises(P.ParameterError, match="start.theta"):
        make_node(P.PLANT_NODE, {"start.theta": 5.0}, extra_check=check_start_state)
    with pytest.raises(P.ParameterError, match="parameter 'substeps'"):
        make_node(P.PLANT_NODE, {"substeps": 4000})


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


# --------------------------------------------------------------------------------------
# ros2 param dump / load through node processes. The ros2 command line is not on PyPI, so
# this does what its Jazzy verbs do, with the same calls: `dump` lists every parameter,
# gets them all and writes the nested mapping with yaml.dump (ros2param's DumpVerb);
# `load` types the file with rclpy's parameter_dict_from_yaml_file and sends one
# set_parameters request (AsyncParameterClient.load_parameter_file, which ros2param's
# load calls). rclpy re-types each loaded value from its str(), so a dumped 1.0e-07
# arrives as the string '1e-07'.

MODULES = {PLANNER_NODE: "pam_hybrid_control.ros.planner_node",
           PLANT_NODE: "pam_hybrid_sim.plant_node",
           MONITOR_NODE: "pam_hybrid_control.ros.monitor_node"}
# A float the way a person (and YAML 1.2, and rcl) writes it, which PyYAML reads as a string.
SPELLED = {PLANNER_NODE: ("solver:\n      tolerance: 1e-6\n", "solver.tolerance", 1e-6),
           PLANT_NODE: ("command_timeout: 1e-1\n", "command_timeout", 0.1),
           MONITOR_NODE: ("close_delay: 2e-1\n", "close_delay", 0.2)}


def overlay(tmp_path: Path, node: str) -> Path:
    """The node's section on top of the packaged file: memory unlocked (a test machine),
    records in ``tmp_path``, one float spelled ``1e-N``."""
    text, _, _ = SPELLED[node]
    extra = f"    record_dir: {tmp_path / 'runs'}\n" if node == MONITOR_NODE else ""
    path = tmp_path / f"{node}_overlay.yaml"
    path.write_text(f"{node}:\n  ros__parameters:\n    lock_memory: false\n{extra}    {text}")
    return path


def dump(values: dict[str, Any], node: str, path: Path) -> Path:
    """What ``ros2 param dump /node`` writes."""
    tree: dict[str, Any] = {}
    for name, value in values.items():
        *parents, leaf = name.split(".")
        branch = tree
        for part in parents:
            branch = branch.setdefault(part, {})
        branch[leaf] = value
    path.write_text(yaml.dump({f"/{node}": {"ros__parameters": tree}},
                              default_flow_style=False))
    return path


@pytest.mark.parametrize("node", [PLANNER_NODE, PLANT_NODE, MONITOR_NODE])
def test_a_dump_loads_back_and_starts_the_node(ros_client: RosTestClient, node_process,
                                                tmp_path: Path, node: str) -> None:
    first = node_process(MODULES[node], name=f"{node}_first",
                         ros_args=["--params-file", str(overlay(tmp_path, node))])
    services = ParameterServices(ros_client, f"/{node}", first)
    names = services.names()
    dumped = services.values(names)
    types = services.types(names)
    _, spelled, value = SPELLED[node]
    assert dumped[spelled] == value and types[spelled] == ParameterType.PARAMETER_DOUBLE
    path = dump(dumped, node, tmp_path / f"{node}.yaml")
    if node == PLANNER_NODE:  # written so, and loaded back as the string '1e-06'
        assert "tolerance: 1.0e-06" in path.read_text()

    # ros2 param load: after a change, the dump puts every value back, none refused.
    assert services.set("model.mass", 2.0).successful
    assert services.load(path) == {}
    assert services.values(names) == dumped and services.types(names) == types
    assert "rejected parameter change" not in first.log_text()
    first.stop()

    # The dump as the only params file of a new process of the node.
    second = node_process(MODULES[node], name=f"{node}_second", params_file=path)
    restarted = ParameterServices(ros_client, f"/{node}", second)
    assert restarted.values(names) == dumped and restarted.types(names) == types
