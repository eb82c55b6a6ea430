"""OSP: Occupancy as Set of Points, the pure PyTorch + numpy core.

Never imports ROS: everything here runs in a plain Python environment.
"""

__version__ = "0.1.0"
