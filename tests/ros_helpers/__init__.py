"""Helpers for the ROS tests: deterministic camera frames and the publisher process."""
