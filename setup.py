"""Packaging of pam_hybrid for pip and for colcon (ament_python).

Plain setuptools, no pip needed: colcon runs this file directly. The version
has one home, package.xml.

``ros2 run pam_hybrid EXE`` looks for ``<prefix>/lib/pam_hybrid/EXE``. Under
colcon, setup.cfg puts the console scripts there; pip ignores setup.cfg's
install directories, so the shell wrappers in scripts/ travel as data files
(installed relative to the prefix, executable bit kept) and work in both.
"""

import re
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.dist import Distribution

HERE = Path(__file__).resolve().parent
PACKAGE = "pam_hybrid"
VERSION = re.search(r"<version>\s*([^<\s]+)\s*</version>",
                    (HERE / "package.xml").read_text()).group(1)
EXECUTABLES = ("planner", "plant", "monitor")


class _Distribution(Distribution):
    """Makes ``pip install -e .`` install the data files too.

    setuptools' editable_wheel installs them only if the distribution answers
    ``has_data()``, a method it does not define (it has ``has_data_files()``),
    so an editable install would silently lack the ament index marker and the
    lib/pam_hybrid wrappers. Regular installs and colcon are unaffected.
    """

    def has_data(self) -> bool:
        return bool(self.has_data_files())

setup(
    distclass=_Distribution,
    name=PACKAGE,
    version=VERSION,
    description="iLQG planning and simulated execution for a pneumatic-electric hybrid arm",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["pam_hybrid_control*", "pam_hybrid_sim*",
                                    "pam_hybrid_msgs_py*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", ["config/pam_hybrid.yaml",
                                           "config/fastdds_udp_localhost.xml"]),
        (f"share/{PACKAGE}/launch", ["launch/pam_hybrid.launch.py"]),
        (f"lib/{PACKAGE}", [f"scripts/{exe}" for exe in EXECUTABLES]),
    ],
    # colcon installs with --no-deps / --single-version-externally-managed, so on
    # a ROS install these are metadata only and the system's rclpy is used. For
    # pip they bring a working ROS 2 runtime; rclpy's wheel lacks the RMW, so it
    # is named explicitly.
    install_requires=[
        "ros-jazzy-rclpy",
        "ros-jazzy-rmw-fastrtps-cpp",
        "ros-jazzy-common-interfaces",
        "numpy",
        "scipy",
        "numba",
        "pyyaml",
        "matplotlib",
        "mcap-ros2-support",
    ],
    extras_require={"test": ["pytest", "hypothesis", "ruff", "import-linter"]},
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "pam-planner = pam_hybrid_control.ros.planner_node:main",
            "pam-plant = pam_hybrid_sim.plant_node:main",
            "pam-monitor = pam_hybrid_control.ros.monitor_node:main",
            "pam-hybrid = pam_hybrid_control.tools.cli:main",
        ],
    },
)
