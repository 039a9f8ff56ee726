"""Test and benchmark support shared by test/ and benchmarks/ (not installed).

:mod:`~pam_hybrid_testing.ros_harness` starts real nodes as processes and drives them from an
in-process rclpy client. On top of it, the reliability scenarios of docs/reliability.md:
:mod:`~pam_hybrid_testing.cluster` (the three nodes, restartable, and the steps of a throw),
:mod:`~pam_hybrid_testing.records` (checks on record folders),
:mod:`~pam_hybrid_testing.parameter_fuzz` and :mod:`~pam_hybrid_testing.params_files` (bad
parameters at run time and at start) and :mod:`~pam_hybrid_testing.scenarios` (bad commands,
faults, load); :mod:`~pam_hybrid_testing.stalls` watches other processes' main threads for
stalls and :mod:`~pam_hybrid_testing.wire_peer` is a planner on the wire (both for the DDS
transport measurements). test/ and benchmarks/ use them; nothing in the installed packages
imports them (an import-linter contract).
"""
