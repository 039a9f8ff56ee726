"""The params-file / -p pre-check (no ROS): which sections apply, number spellings."""

from __future__ import annotations

from pathlib import Path

import pytest

from pam_hybrid_control.config import params as P
from pam_hybrid_control.ros.params_files import check_ros_arguments, node_full_name

PLANNER_FILE = """\
{key}:
  ros__parameters:
    solver:
      tolerance: {tolerance}
"""


def args_for(path: Path, *extra: str) -> list[str]:
    return ["pam-planner", "--ros-args", "--params-file", str(path), *extra]


@pytest.mark.parametrize("spelling", ["1e-6", "1.0e-6", "'1e-6'", "1"])
def test_rcl_number_spellings_pass_the_pre_check(tmp_path: Path, spelling: str) -> None:
    """rcl reads 1e-6 as a double; PyYAML, which the pre-check uses, as a string."""
    path = tmp_path / "planner.yaml"
    path.write_text(PLANNER_FILE.format(key=P.PLANNER_NODE, tolerance=spelling))
    check_ros_arguments(args_for(path, "-p", f"solver.stage_tolerance:={spelling}"),
                        P.PLANNER_NODE)
    path.write_text(PLANNER_FILE.format(key=P.PLANNER_NODE, tolerance="1e-6x"))
    with pytest.raises(P.ParameterError, match="parameter 'solver.tolerance'"):
        check_ros_arguments(args_for(path), P.PLANNER_NODE)


def test_only_the_sections_of_the_node_as_remapped_are_judged(tmp_path: Path) -> None:
    path = tmp_path / "arms.yaml"
    path.write_text(PLANNER_FILE.format(key=f"/arm2/{P.PLANNER_NODE}", tolerance="abc"))
    in_arm1 = ["-r", "__ns:=/arm1"]
    check_ros_arguments(args_for(path, *in_arm1), P.PLANNER_NODE)  # arm2's: not judged
    with pytest.raises(P.ParameterError, match="parameter 'solver.tolerance'") as err:
        check_ros_arguments(args_for(path, "-r", "__ns:=/arm2"), P.PLANNER_NODE)
    assert err.value.node_name == P.PLANNER_NODE
    path.write_text(PLANNER_FILE.format(key="/arm1/planner_b", tolerance="abc"))
    with pytest.raises(P.ParameterError) as err:
        check_ros_arguments(args_for(path, *in_arm1, "-r", "__node:=planner_b"),
                            P.PLANNER_NODE)
    assert err.value.node_name == "planner_b"


@pytest.mark.parametrize("remaps,full_name", [
    ([], "/pam_planner"),
    (["-r", "__ns:=/arm1"], "/arm1/pam_planner"),
    (["--remap", "__ns:=arm1"], "/arm1/pam_planner"),
    (["-r", "pam_planner:__ns:=/arm1"], "/arm1/pam_planner"),  # a remap aimed at this node
    (["-r", "pam_plant:__ns:=/arm1"], "/pam_planner"),  # ... and at another
    (["-r", "__ns:=/a/b", "-r", "__node:=p2"], "/a/b/p2"),
    (["-r", "joint_states:=/arm1/joint_states"], "/pam_planner"),  # a topic remap
])
def test_the_node_full_name_follows_the_remaps(remaps: list[str], full_name: str) -> None:
    assert node_full_name(remaps, P.PLANNER_NODE) == full_name
