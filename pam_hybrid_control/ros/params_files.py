"""Judging ``--params-file`` files and ``-p`` values before rcl reads them.

rcl silently drops a value whose type differs from the same parameter's value in
an earlier params file (an overlay's ``command_timeout: abc`` or ``1e400``, read
as a string, leaves the base file's 0.1 in force), and prints its own error line
before ours for a file it cannot parse. :func:`check_ros_arguments` checks every
value that applies to the node with :func:`pam_hybrid_control.config.params.check_value`
first, so that every bad value ends the node with one line, whatever file it is in.

Which sections of a file apply is rcl's rule, restated here (:func:`node_key_pattern`):
a key is a fully qualified node name, without a leading slash meaning the root
namespace, in which ``*`` stands for one name token and ``**`` for any number.
"""

from __future__ import annotations

import itertools
import re
from typing import Any

import yaml

from pam_hybrid_control.config import params as P

__all__ = ["ros_arguments", "node_key_pattern", "node_full_name", "check_ros_arguments"]


def ros_arguments(args: list[str]) -> list[str]:
    """The arguments between ``--ros-args`` and ``--`` (or the end), all such groups."""
    out: list[str] = []
    inside = False
    for arg in args:
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside:
            out.append(arg)
    return out


def node_key_pattern(key: str) -> re.Pattern[str]:
    """A params-file node key (``/**``, ``pam_plant``, ``/ns/*``) as a regex on the fully
    qualified node name: ``**`` spans any number of name tokens, ``*`` one."""
    key = key if key.startswith("/") else "/" + key
    parts = []
    for token in key.split("/")[1:]:
        if token == "**":
            parts.append("(?:/[^/]+)*")
        else:
            parts.append("/" + re.escape(token).replace(r"\*", "[^/]*"))
    return re.compile("".join(parts) + "$")


def node_full_name(ros_args: list[str], default_name: str) -> str:
    """The fully qualified name a node called ``default_name`` gets from the ``__node``
    and ``__ns`` remaps among ``ros_args`` (e.g. ``/arm1/pam_planner``)."""
    name, namespace = default_name, "/"
    for flag, value in itertools.pairwise([*ros_args, ""]):  # each flag with what follows
        if flag not in ("-r", "--remap"):
            continue
        target, _, replacement = value.rpartition(":=")
        node, _, what = target.rpartition(":")  # "pam_plant:__ns": only for that node
        if node and node != default_name:
            continue
        if what == "__node":
            name = replacement
        elif what == "__ns":
            namespace = replacement if replacement.startswith("/") else "/" + replacement
    return namespace.rstrip("/") + "/" + name


def check_ros_arguments(args: list[str], node_key: str) -> None:
    """Judge every value that ``--params-file`` files and ``-p`` give the node of
    ``node_key`` (a section of :data:`params.SCHEMA`), before rcl reads them; raise
    ParameterError naming the file and the parameter, with ``node_name`` set to the
    node's (remapped) name."""
    ros_args = ros_arguments(args)
    files = [value for flag, value in itertools.pairwise([*ros_args, ""])
             if flag == "--params-file"]
    params = [value for flag, value in itertools.pairwise([*ros_args, ""])
              if flag in ("-p", "--param")]
    full_name = node_full_name(ros_args, node_key)
    schema = {**P.SCHEMA[P.ALL_NODES], **P.SCHEMA[node_key]}
    try:
        for path in files:
            _check_file(path, full_name, schema)
        for assignment in params:
            _check_assignment(assignment, schema)
    except P.ParameterError as err:
        err.node_name = full_name.rsplit("/", 1)[-1]  # type: ignore[attr-defined]
        raise


def _read_file(path: str) -> Any:
    try:
        with open(path) as handle:
            return yaml.safe_load(handle)
    except OSError as err:
        raise P.ParameterError(f"cannot read params file {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        why = getattr(err, "problem", None) or str(err).strip().splitlines()[0]
        raise P.ParameterError(f"params file {path} is not valid YAML: {why}{where}") \
            from None


def _check_file(path: str, full_name: str, schema: dict[str, P.Spec]) -> None:
    document = _read_file(path)
    if document is None:
        return
    if not isinstance(document, dict):
        raise P.ParameterError(f"params file {path}: expected a mapping of node names")
    for key, section in document.items():
        if not node_key_pattern(str(key)).match(full_name):
            continue
        values = section.get("ros__parameters") if isinstance(section, dict) else None
        if not isinstance(values, dict):
            raise P.ParameterError(f"params file {path}: '{key}' needs a "
                                   "'ros__parameters' mapping")
        for dotted, value in P.flatten(values).items():
            if dotted in schema:
                try:
                    P.check_value(dotted, value, schema[dotted])
                except P.ParameterError as err:
                    raise P.ParameterError(f"{path}: {err}") from None


def _check_assignment(assignment: str, schema: dict[str, P.Spec]) -> None:
    """One ``-p name:=value``; a name of another node's is not this node's business."""
    dotted, sep, text = assignment.partition(":=")
    if not sep or dotted not in schema:
        return
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        raise P.ParameterError(f"parameter '{dotted}': cannot parse {text!r} as a "
                               "YAML value (-p)") from None
    P.check_value(dotted, value, schema[dotted])
