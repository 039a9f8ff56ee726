"""Start the simulated arm, the planner and the monitor with the package's parameters.

    ros2 launch pam_hybrid pam_hybrid.launch.py
    ros2 launch pam_hybrid pam_hybrid.launch.py namespace:=arm1 record_dir:=/tmp/throws
    ros2 launch pam_hybrid pam_hybrid.launch.py params_file:=my_overrides.yaml use_sim_time:=false

Arguments: ``params_file`` (default: the installed ``config/pam_hybrid.yaml``),
``record_dir`` (the monitor's record folder), ``use_sim_time`` (planner and monitor
follow the plant's ``/clock``; default ``auto``: true when the plant runs
``clock.mode: lockstep`` with that params file, the packaged default, false for
``clock.mode: wall``), ``namespace`` (all three nodes, their topics and services).
The plant never runs on sim time: it publishes ``/clock``. Then
``ros2 service call /pam_planner/plan_throw std_srvs/srv/Trigger`` (with the namespace
in front when one is given).
"""

import os
from collections.abc import Mapping

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "pam_hybrid"
SIM_TIME_CHOICES = {"auto": None, "true": True, "false": False}


def plant_runs_lockstep(params_file: str, namespace: str) -> bool:
    """Whether the plant, in ``namespace``, runs ``clock.mode: lockstep`` with ``params_file``:
    the value of the last section of the file that applies to it (rcl's rule: later wins),
    else the packaged default the plant declares."""
    import yaml

    from pam_hybrid_control.config import params as P
    from pam_hybrid_control.ros.params_files import node_key_pattern

    full_name = "/" + "/".join(part for part in (namespace.strip("/"), P.PLANT_NODE) if part)
    mode = P.load_params().plant["clock.mode"]
    with open(params_file) as handle:
        document = yaml.safe_load(handle) or {}
    for key, section in document.items():
        if node_key_pattern(str(key)).match(full_name) and isinstance(section, dict):
            mode = P.flatten(section.get("ros__parameters") or {}).get("clock.mode", mode)
    return mode == "lockstep"


def sim_time_of(choice: str, params_file: str, namespace: str) -> bool:
    """The ``use_sim_time`` of planner and monitor for the launch argument ``choice``
    (auto | true | false; auto: as the plant's clock mode implies)."""
    if choice.lower() not in SIM_TIME_CHOICES:
        raise ValueError(f"use_sim_time:={choice!r}: expected one of "
                         + ", ".join(SIM_TIME_CHOICES))
    explicit = SIM_TIME_CHOICES[choice.lower()]
    return plant_runs_lockstep(params_file, namespace) if explicit is None else explicit


def dds_environment(environ: "Mapping[str, str]") -> dict[str, str]:
    """The DDS variables the nodes get on top of ``environ``: under
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` without a Fast DDS profile of the user's, the
    package's (UDP on 127.0.0.1, no shared memory; docs/reliability.md, "DDS transport").
    Any other range is left alone: that profile would hide the nodes' data from other hosts."""
    from pam_hybrid_control.config import dds

    if environ.get(dds.DISCOVERY_RANGE_VARIABLE) != dds.DISCOVERY_RANGE:
        return {}
    return dds.local_dds_environment(environ)


def _nodes(context) -> list[Node]:
    """The three nodes, with the launch arguments resolved (``context``: the LaunchContext)."""
    params_file = LaunchConfiguration("params_file").perform(context)
    namespace = LaunchConfiguration("namespace").perform(context)
    sim_time = sim_time_of(LaunchConfiguration("use_sim_time").perform(context),
                           params_file, namespace)
    record_dir = LaunchConfiguration("record_dir").perform(context)

    dds_env = dds_environment(os.environ)

    def node(executable: str, name: str, extra: dict | None = None) -> Node:
        return Node(package=PACKAGE, executable=executable, name=name, namespace=namespace,
                    output="screen", emulate_tty=True, additional_env=dds_env,
                    parameters=[params_file, extra or {}])

    return [
        node("plant", "pam_plant"),
        node("planner", "pam_planner", {"use_sim_time": sim_time}),
        node("monitor", "pam_monitor", {"use_sim_time": sim_time, "record_dir": record_dir}),
    ]


def generate_launch_description() -> LaunchDescription:
    from pam_hybrid_control.config.params import default_params_path

    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=str(default_params_path()),
                              description="ROS params file with the sections of all three nodes"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of the nodes, their topics and services"),
        DeclareLaunchArgument("use_sim_time", default_value="auto",
                              choices=[*SIM_TIME_CHOICES, "True", "False"],
                              description="planner and monitor run on the plant's /clock; auto: "
                                          "when the params file's plant clock.mode is lockstep"),
        DeclareLaunchArgument("record_dir", default_value="runs",
                              description="folder of the monitor's throw records"),
        OpaqueFunction(function=_nodes),
    ])
