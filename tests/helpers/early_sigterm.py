"""Runs the occupancy node's main with a SIGTERM sent to itself at the start of the node's
set-up, i.e. after rclpy.init() and before spin(): the shutdown must still be clean (exit 0).

    python tests/helpers/early_sigterm.py --ros-args -p ...
"""

from __future__ import annotations

import os
import signal
import sys
import time

from osp_ros import occupancy_node

_setup = occupancy_node.OccupancyNode._setup


def _setup_after_sigterm(self) -> None:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.5)  # let rclpy's signal handler shut the context down
    _setup(self)


occupancy_node.OccupancyNode._setup = _setup_after_sigterm
sys.exit(occupancy_node.run(sys.argv))
