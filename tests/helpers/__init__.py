"""Test helpers: deterministic camera frames, ROS processes, random models, waiting."""
