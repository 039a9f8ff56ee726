"""Start the simulated arm, the planner and the monitor with the package's parameters.

    ros2 launch pam_hybrid pam_hybrid.launch.py
    ros2 launch pam_hybrid pam_hybrid.launch.py namespace:=arm1 record_dir:=/tmp/throws
    ros2 launch pam_hybrid pam_hybrid.launch.py params_file:=my_overrides.yaml use_sim_time:=true

Arguments: ``params_file`` (default: the installed ``config/pam_hybrid.yaml``),
``record_dir`` (the monitor's record folder), ``use_sim_time`` (planner and monitor
follow the plant's ``/clock``), ``namespace`` (all three nodes, their topics and
services). Then ``ros2 service call /pam_planner/plan_throw std_srvs/srv/Trigger``
(with the namespace in front when one is given).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "pam_hybrid"


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory(PACKAGE), "config",
                                  "pam_hybrid.yaml")
    params_file = LaunchConfiguration("params_file")
    namespace = LaunchConfiguration("namespace")
    use_sim_time = LaunchConfiguration("use_sim_time")
    record_dir = LaunchConfiguration("record_dir")

    def node(executable: str, name: str, extra: dict | None = None) -> Node:
        return Node(package=PACKAGE, executable=executable, name=name, namespace=namespace,
                    output="screen", emulate_tty=True,
                    parameters=[params_file, extra or {}])

    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS params file with the sections of all three nodes"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of the nodes, their topics and services"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="planner and monitor run on the plant's /clock"),
        DeclareLaunchArgument("record_dir", default_value="runs",
                              description="folder of the monitor's throw records"),
        node("plant", "pam_plant"),
        node("planner", "pam_planner", {"use_sim_time": use_sim_time}),
        node("monitor", "pam_monitor", {"use_sim_time": use_sim_time,
                                        "record_dir": record_dir}),
    ])
