"""Bad input: random parameter changes through a node's real parameter services.

Property-based (hypothesis, derandomized): every change must be accepted, leaving a valid
configuration equal to what was sent, or refused with a reason naming one of its parameters
and every value unchanged; the node must stay up (docs/reliability.md).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType as PT
from rcl_interfaces.msg import ParameterValue
from rcl_interfaces.srv import SetParameters, SetParametersAtomically

from pam_hybrid_control.config import params as P
from pam_hybrid_testing.cluster import (
    NODE_KEYS,
    NODE_NAMES,
    PERIOD,
    Cluster,
)
from pam_hybrid_testing.ros_harness import (
    RosTestClient,
)

_FIELDS = {PT.PARAMETER_BOOL: "bool_value", PT.PARAMETER_INTEGER: "integer_value",
           PT.PARAMETER_DOUBLE: "double_value", PT.PARAMETER_STRING: "string_value",
           PT.PARAMETER_BYTE_ARRAY: "byte_array_value",
           PT.PARAMETER_BOOL_ARRAY: "bool_array_value",
           PT.PARAMETER_INTEGER_ARRAY: "integer_array_value",
           PT.PARAMETER_DOUBLE_ARRAY: "double_array_value",
           PT.PARAMETER_STRING_ARRAY: "string_array_value"}
_VALID_TYPES = frozenset(_FIELDS) | {PT.PARAMETER_NOT_SET}


def pv(kind: int, value: Any = None) -> ParameterValue:
    """A ParameterValue message of ``kind`` holding ``value`` (any type byte, even invalid)."""
    msg = ParameterValue(type=kind)
    if kind in _FIELDS:
        setattr(msg, _FIELDS[kind], value)
    return msg


def pv_python(value: ParameterValue) -> Any:
    """What get_parameters would return after ``value`` was accepted."""
    if value.type == PT.PARAMETER_NOT_SET:
        return None
    got = getattr(value, _FIELDS[value.type])
    return list(got) if hasattr(got, "__len__") and not isinstance(got, str) else got


def pv_from_python(value: Any) -> ParameterValue:
    if isinstance(value, bool):
        return pv(PT.PARAMETER_BOOL, value)
    if isinstance(value, int):
        return pv(PT.PARAMETER_INTEGER, value)
    if isinstance(value, float):
        return pv(PT.PARAMETER_DOUBLE, value)
    if isinstance(value, str):
        return pv(PT.PARAMETER_STRING, value)
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return pv(PT.PARAMETER_STRING_ARRAY, value)
    if isinstance(value, list) and value and all(isinstance(v, int) and not isinstance(v, bool)
                                                for v in value):
        return pv(PT.PARAMETER_INTEGER_ARRAY, value)
    return pv(PT.PARAMETER_DOUBLE_ARRAY, [float(v) for v in value])


_NASTY_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e300, 5e-324, 0.0, -0.0,
                 -1.0, 2.0 ** 63]
_NASTY_STRINGS = ["", " ", "nan", "inf", "1.0", "pressure", "torque", "clamped", "precharge",
                  "\u00e9\u00e8", "x" * 2000, "runs/../..", "0"]

# Typos and another node's parameters: undeclared here, must be refused by name.
_UNDECLARED = ["model.mas", "task.modee", "substepz", "record_dir", "task.mode", "substeps"]


def nasty_values() -> st.SearchStrategy[ParameterValue]:
    """Wrong types, non-finite, huge, negative, empty, unset and unknown type bytes."""
    floats = st.floats(allow_nan=True, allow_infinity=True)
    return st.one_of(
        st.sampled_from(_NASTY_FLOATS).map(lambda x: pv(PT.PARAMETER_DOUBLE, x)),
        floats.map(lambda x: pv(PT.PARAMETER_DOUBLE, x)),
        st.integers(-2 ** 63, 2 ** 63 - 1).map(lambda x: pv(PT.PARAMETER_INTEGER, x)),
        st.sampled_from(_NASTY_STRINGS).map(lambda x: pv(PT.PARAMETER_STRING, x)),
        st.booleans().map(lambda x: pv(PT.PARAMETER_BOOL, x)),
        st.lists(floats, max_size=5).map(lambda x: pv(PT.PARAMETER_DOUBLE_ARRAY, x)),
        st.lists(st.integers(-10, 10), max_size=4).map(
            lambda x: pv(PT.PARAMETER_INTEGER_ARRAY, x)),
        st.lists(st.sampled_from(["motor_only", "precharge", "terminal_burst", "", "x"]),
                 max_size=4).map(lambda x: pv(PT.PARAMETER_STRING_ARRAY, x)),
        st.lists(st.booleans(), max_size=3).map(lambda x: pv(PT.PARAMETER_BOOL_ARRAY, x)),
        st.binary(max_size=3).map(
            lambda b: pv(PT.PARAMETER_BYTE_ARRAY, [bytes([c]) for c in b])),
        st.just(pv(PT.PARAMETER_NOT_SET)),
        st.integers(10, 255).map(lambda t: ParameterValue(type=t)),  # no such type
    )


_TIME_NAMES = ("task.horizon", "task.via_time", "solver.burst_min_duration",
               "solver.burst_max_duration")


def plausible_values(name: str, spec: P.Spec, default: Any) -> st.SearchStrategy[ParameterValue]:
    """Values near the allowed range, so that a good share of examples is accepted."""
    if spec.kind is float:
        options = [
            st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0, 1.1, 2.0, 10.0, -1.0]).map(
                lambda f: float(default) * f if default else f),
            st.integers(-3, 3).map(lambda i: pv(PT.PARAMETER_INTEGER, i)),
        ]
        if spec.low is not None and spec.high is not None:
            options.append(st.floats(spec.low, spec.high))
        if name in _TIME_NAMES:
            options.append(st.integers(1, 1000).map(lambda k: k * PERIOD))
        return st.one_of(options).map(
            lambda v: v if isinstance(v, ParameterValue) else pv(PT.PARAMETER_DOUBLE, float(v)))
    if spec.kind is int:
        low = int(spec.low) if spec.low is not None else -10
        high = min(int(spec.high), low + 2000) if spec.high is not None else low + 2000
        return st.integers(low - 2, high + 2).map(lambda i: pv(PT.PARAMETER_INTEGER, i))
    if spec.kind is bool:
        return st.booleans().map(lambda b: pv(PT.PARAMETER_BOOL, b))
    if spec.kind is str:
        choices = list(spec.choices) or [str(default)]
        return st.sampled_from(choices + ["", "other"]).map(
            lambda s: pv(PT.PARAMETER_STRING, s))
    if spec.kind is not list:  # a kind this fuzz does not know yet: its default, or hostile
        return st.just(pv_from_python(default))
    if spec.item is str:
        return st.lists(st.sampled_from(list(spec.choices)), max_size=4).map(
            lambda x: pv(PT.PARAMETER_STRING_ARRAY, x))
    base = [float(v) for v in default]
    return st.one_of(
        st.lists(st.sampled_from([0.5, 1.0, 2.0, -1.0]), min_size=len(base),
                 max_size=len(base)).map(lambda f: [b * x for b, x in zip(base, f, strict=True)]),
        st.lists(st.floats(-1e4, 1e4), max_size=6),
    ).map(lambda x: pv(PT.PARAMETER_DOUBLE_ARRAY, x))


def near_default(default: Any, name: str = "") -> st.SearchStrategy[ParameterValue]:
    """The default, or a number within 10 % of it (lists: every item; times: whole
    control periods)."""
    if name in _TIME_NAMES:
        return st.integers(-10, 10).map(
            lambda k: pv(PT.PARAMETER_DOUBLE, round(default / PERIOD + k) * PERIOD))
    if isinstance(default, bool) or isinstance(default, str) or \
            (isinstance(default, list) and default and isinstance(default[0], str)):
        return st.just(pv_from_python(default))
    factor = st.sampled_from([1.0, 0.9, 0.95, 1.05, 1.1])
    if isinstance(default, list):
        return factor.map(lambda f: pv(PT.PARAMETER_DOUBLE_ARRAY, [float(v) * f for v in default]))
    if isinstance(default, int):
        return st.integers(max(0, default - 2), default + 2).map(
            lambda i: pv(PT.PARAMETER_INTEGER, i))
    return factor.map(lambda f: pv(PT.PARAMETER_DOUBLE, float(default) * f))


# Pairs that must be consistent with each other (checked across parameters).
_PAIRS = {
    "planner": [("task.via_time", "task.horizon"), ("solver.burst_min_duration",
                                                    "solver.burst_max_duration"),
                ("solver.burst_max_duration", "task.horizon"),
                ("model.control_period", "task.horizon"),
                ("model.theta_lower", "model.theta_upper"),
                ("model.pressure_low_mpa", "model.pressure_high_mpa")],
    "plant": [("model.theta_lower", "model.theta_upper"), ("start.theta", "model.theta_lower"),
              ("start.theta", "model.theta_upper"),
              ("model.pressure_low_mpa", "model.pressure_high_mpa")],
}


def node_schema(name: str) -> dict[str, P.Spec]:
    return {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[NODE_KEYS[name]]}


def parameter_changes(name: str, baseline: dict[str, Any]) -> st.SearchStrategy:
    """(atomic, [(parameter, ParameterValue), ...]): a single-parameter update through
    ``set_parameters`` or a set of 1-6 through ``set_parameters_atomically``."""
    schema = node_schema(name)
    names = sorted(schema)

    def value(param: str) -> st.SearchStrategy[ParameterValue]:
        if param not in schema:
            return nasty_values()
        near = near_default(baseline[param], param)
        # Mostly near the default (so that sets of several are often accepted as a whole),
        # else around the allowed range, else hostile.
        return st.one_of(near, near, plausible_values(param, schema[param], baseline[param]),
                         nasty_values())

    @st.composite
    def change(draw: Any) -> tuple[bool, list[tuple[str, ParameterValue]]]:
        atomic = draw(st.booleans())
        if not atomic:
            chosen = [draw(st.sampled_from(names + _UNDECLARED))]
        elif draw(st.integers(0, 2)) == 0:
            chosen = list(draw(st.sampled_from(_PAIRS[name])))
        else:
            chosen = draw(st.lists(st.sampled_from(names), min_size=1, max_size=6, unique=True))
        return atomic, [(param, draw(value(param))) for param in chosen]

    return change()


def explicit_changes(name: str) -> list[tuple[bool, list[tuple[str, ParameterValue]]]]:
    """The classes the issue names, every one tried on every run."""
    num = {"planner": "task.horizon", "plant": "command_timeout"}[name]
    text = {"planner": "task.mode", "plant": "model.force_model"}[name]
    d = PT.PARAMETER_DOUBLE
    cases: list[tuple[bool, list[tuple[str, ParameterValue]]]] = [
        (False, [(num, pv(d, math.nan))]), (False, [(num, pv(d, math.inf))]),
        (False, [(num, pv(d, -math.inf))]), (False, [(num, pv(d, 1e308))]),
        (False, [(num, pv(d, -1.0))]), (False, [(num, pv(PT.PARAMETER_STRING, ""))]),
        (False, [(num, pv(PT.PARAMETER_STRING, "three"))]), (False, [(text, pv(d, 1.0))]),
        (False, [(text, pv(PT.PARAMETER_STRING, ""))]), (False, [(num, pv(PT.PARAMETER_NOT_SET))]),
        (False, [(num, ParameterValue(type=99))]), (True, [(num, ParameterValue(type=42))]),
        (False, [("model.force_low_coeffs", pv(PT.PARAMETER_DOUBLE_ARRAY, []))]),
        (False, [("model.force_low_coeffs", pv(PT.PARAMETER_DOUBLE_ARRAY, [1.0, math.nan, 2.0]))]),
        (True, [("model.theta_lower", pv(d, 1.0)), ("model.theta_upper", pv(d, 0.5))]),
        (False, [("no.such.parameter", pv(d, 1.0))]),
    ]
    if name == "planner":
        cases += [(False, [("task.via_time", pv(d, 3.5))]),  # after the horizon
                  (True, [("task.via_time", pv(d, 2.0)), ("task.horizon", pv(d, 1.8))]),
                  (False, [("task.horizon", pv(d, 3.001))]),  # not whole periods
                  (False, [("task.via_theta_dot", pv(d, 30.0))])]  # accepted: planning refuses
    return cases


def send_change(client: RosTestClient, node: str, atomic: bool,
                params: list[tuple[str, ParameterValue]]) -> list[Any]:
    msgs = [ParameterMsg(name=n, value=v) for n, v in params]
    if atomic:
        request = SetParametersAtomically.Request(parameters=msgs)
        response = client.call((SetParametersAtomically, f"/{node}/set_parameters_atomically"),
                               request, 30.0)
        return [response.result]
    response = client.call((SetParameters, f"/{node}/set_parameters"),
                           SetParameters.Request(parameters=msgs), 30.0)
    return list(response.results)


def as_stored(name: str, param: str, value: Any) -> Any:
    """What get_parameters returns once ``value`` was accepted: in the parameter's own
    type (any number spelling for a float, e.g. the string '1.0', as a float)."""
    spec = node_schema(name).get(param)
    return value if spec is None else P.typed_value(param, value, spec)


def _describe(params: list[tuple[str, ParameterValue]]) -> str:
    def text(v: ParameterValue) -> str:
        return f"type {v.type}" if v.type not in _VALID_TYPES else repr(pv_python(v))[:60]

    return ", ".join(f"{n}={text(v)}" for n, v in params)


def _validate(name: str, values: dict[str, Any]) -> None:
    """Raise ParameterError unless ``values`` is a configuration the node may run with."""
    shared = {k: values[k] for k in P.SCHEMA[P.ALL_NODES]}
    own = {k: values[k] for k in P.SCHEMA[NODE_KEYS[name]]}
    shared = P.validate_section(P.ALL_NODES, shared)
    P.validate_section(NODE_KEYS[name], own, shared)
    if name == "plant":
        from pam_hybrid_sim.plant import check_start_state

        check_start_state(shared)


def fuzz_parameters(client: RosTestClient, cluster: Cluster, name: str, examples: int,
                    explicit: bool = True) -> dict[str, Any]:
    """Throw ``examples`` random parameter changes (plus the explicit classes) at node
    ``name`` ("planner" or "plant") through its real parameter services.

    Every change must be either accepted, leaving values that ``params.validate_section``
    accepts and that equal what was sent, or refused with a reason naming a parameter of
    the change and every value unchanged; the node must stay up. An accepted change is put back (one
    atomic set) so that examples stay independent. Deterministic: hypothesis is
    derandomized (fixed seed), no example database.
    """
    node, proc = NODE_NAMES[name], cluster.procs[name]
    names = sorted(node_schema(name))
    baseline = client.get_parameters(node, names)
    _validate(name, baseline)
    stats: Counter = Counter()
    failures: list[str] = []

    def check(atomic: bool, params: list[tuple[str, ParameterValue]]) -> None:
        stats["examples"] += 1
        stats["atomic" if atomic else "single"] += 1
        what = ("atomic set " if atomic else "update ") + _describe(params)
        try:
            results = send_change(client, node, atomic, params)
        except AssertionError as err:
            failures.append(f"{what}: no answer ({err}); node running: {proc.running}")
            return
        if not proc.running:
            failures.append(f"{what}: the node died:\n{proc.log_tail(15)}")
            return
        after = client.get_parameters(node, names)
        [result] = results
        sent = {n: v for n, v in params}
        if result.successful:
            stats["accepted"] += 1
            if any(n not in names for n in sent):
                failures.append(f"{what}: an undeclared parameter was accepted")
            changed = {n: as_stored(name, n, pv_python(v)) for n, v in sent.items()}
            wrong = {n: (after.get(n), v) for n, v in changed.items() if after.get(n) != v}
            if wrong:
                failures.append(f"{what}: accepted but get_parameters says {wrong}")
            try:
                _validate(name, after)
            except P.ParameterError as err:
                failures.append(f"{what}: accepted an invalid configuration: {err}")
            restore = [(n, pv_from_python(baseline[n])) for n in sent if n in baseline]
            [back] = send_change(client, node, True, restore)
            if not back.successful:
                failures.append(f"{what}: restoring the baseline failed: {back.reason}")
        else:
            stats["rejected"] += 1
            reason = result.reason
            # The reason names a parameter of this change (a cross-check names both sides).
            if not any(n in reason for n in sent):
                failures.append(f"{what}: refused with a reason that names none of its "
                                f"parameters: {reason!r}")
            moved = {n: (baseline[n], after[n]) for n in names if after[n] != baseline[n]}
            if moved:
                failures.append(f"{what}: refused ({reason}) but values changed: {moved}")
            stats["reason:" + _reason_class(reason)] += 1

    if explicit:
        for atomic, params in explicit_changes(name):
            check(atomic, params)

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(parameter_changes(name, baseline))
    def property_(change: tuple[bool, list[tuple[str, ParameterValue]]]) -> None:
        check(*change)

    if examples > 0:
        property_()
    if not proc.running:
        failures.append(f"{name} died during the fuzz")
    else:
        final = client.get_parameters(node, names)
        if final != baseline:
            failures.append("the configuration did not return to the baseline: "
                            + str({n: final[n] for n in names if final[n] != baseline[n]}))
    return {"node": name, **stats, "failures": failures}


def _reason_class(reason: str) -> str:
    for needle, label in (("not declared", "undeclared"), ("unknown parameter type", "type byte"),
                          ("not finite", "non-finite"), ("expected", "wrong type"),
                          ("out of range", "out of range"), ("not a known value", "choice"),
                          ("got []", "empty list")):
        if needle in reason:
            return label
    return "cross-check"

