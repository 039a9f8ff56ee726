"""A planner params file: the ``pam_planner`` node's section only, keyed so that it
applies to the planner in any namespace (``/**/pam_planner``).

Given to the planner after the main params file (``--params-file`` twice; the later
file and the node's own section win), its ``model.*`` values replace the shared
ones for the planner only: the planner plans with them, the plant keeps the model
of the main file (and its mismatch on top of that).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from pam_hybrid_control.config.params import (
    ALL_NODES,
    PLANNER_NODE,
    SCHEMA,
    ParameterError,
    Params,
    apply_overrides,
    flatten,
)

PLANNER_KEY = f"/**/{PLANNER_NODE}"  # the planner in any namespace


def planner_params_text(values: Mapping[str, Any], comments: Sequence[str] = ()) -> str:
    """The YAML of a planner params file with the dotted ``values`` (nested as ROS
    expects), ``comments`` as ``#`` lines on top."""
    tree: dict[str, Any] = {}
    for name, value in values.items():
        node = tree
        *parents, leaf = name.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = float(value) if isinstance(value, float) else value
    header = "".join(f"# {line}\n" for line in comments)
    return header + yaml.safe_dump({PLANNER_KEY: {"ros__parameters": tree}}, sort_keys=False)


def _applies_to_planner(key: str) -> bool:
    last = str(key).rstrip("/").rsplit("/", 1)[-1]
    return last in (PLANNER_NODE, "*", "**")


def read_planner_overlay(path: str | Path) -> dict[str, Any]:
    """The dotted values that a params file gives the planner (its sections keyed
    ``pam_planner`` in any namespace, or ``/**``), later sections winning. Raises
    ParameterError for a file that cannot be read or is not a params file."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except OSError as err:
        raise ParameterError(f"cannot read planner params file {path}: {err.strerror}") \
            from None
    except yaml.YAMLError as err:
        raise ParameterError(f"planner params file {path} is not valid YAML: {err}") from None
    if not isinstance(document, dict):
        raise ParameterError(f"planner params file {path}: expected a mapping of node names")
    values: dict[str, Any] = {}
    for key, section in document.items():
        if not _applies_to_planner(key):
            continue
        parameters = section.get("ros__parameters") if isinstance(section, dict) else None
        if not isinstance(parameters, dict):
            raise ParameterError(f"planner params file {path}: '{key}' needs a "
                                 "'ros__parameters' mapping")
        values.update(flatten(parameters))
    if not values:
        raise ParameterError(f"planner params file {path}: no section for {PLANNER_NODE} "
                             f"(key it {PLANNER_KEY})")
    unknown = sorted(set(values) - set(SCHEMA[ALL_NODES]) - set(SCHEMA[PLANNER_NODE]))
    if unknown:
        raise ParameterError(f"planner params file {path}: '{unknown[0]}' is not a parameter "
                             f"of {PLANNER_NODE}")
    return values


def with_planner_overlays(params: Params, paths: Sequence[str | Path]) -> Params:
    """What the planner runs with: ``params`` plus each overlay file in turn (validated;
    a key the planner does not know is a ParameterError naming it and the file)."""
    for path in paths:
        try:
            params = apply_overrides(params, read_planner_overlay(path))
        except ParameterError as err:
            if str(path) in str(err):
                raise
            raise ParameterError(f"{path}: {err}") from None
    return params
