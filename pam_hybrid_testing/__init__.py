"""Test and benchmark support shared by test/ and benchmarks/ (not installed).

:mod:`~pam_hybrid_testing.ros_harness` starts real nodes as processes and
drives them from an in-process rclpy client. Nothing in the package imports it.
"""
