"""The occupancy node as a managed (lifecycle) node: the same work, started by transitions.

    occupancy_lifecycle_node --ros-args --params-file config/osp.params.yaml $(osp remaps nuscenes)
    ros2 lifecycle set /occupancy_node configure     # parameters, extrinsics, the model loaded
    ros2 lifecycle set /occupancy_node activate      # subscriptions, service, timers, inference

    unconfigured --configure--> inactive --activate--> active
    active --deactivate--> inactive (no subscriptions, no service, no inference; model kept)
    inactive --cleanup--> unconfigured (model dropped); any --shutdown--> finalized

A failed configure (bad parameters, checkpoint, calibration) logs the reason and leaves the
node unconfigured: fix the parameters (`ros2 param set`) and configure again. The cloud
publisher is a lifecycle publisher: it publishes only while active. Topics, parameters and
behaviour are those of `occupancy_node` (osp_ros/occupancy_node.py).
"""

from __future__ import annotations

import sys
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from .occupancy_node import NODE_NAME, StartupError, _OccupancyCore, run

__all__ = ["OccupancyLifecycleNode", "main"]


class OccupancyLifecycleNode(_OccupancyCore, LifecycleNode):
    """Managed variant of OccupancyNode: configure loads, activate subscribes (module doc)."""

    def __init__(self, **kwargs: Any) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self._init_core()

    def _create_cloud_publisher(self, *args: Any, **kwargs: Any) -> Any:
        return self.create_lifecycle_publisher(*args, **kwargs)

    def _destroy_publisher(self, pub: Any) -> None:
        if pub is self.cloud_pub:
            self.destroy_lifecycle_publisher(pub)
        else:
            self.destroy_publisher(pub)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except StartupError as exc:
            self.get_logger().error(f"configure failed: {exc}")
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._activate()
        except StartupError as exc:
            self.get_logger().error(f"activate failed: {exc}")
            self._deactivate()
            return TransitionCallbackReturn.FAILURE
        return super().on_activate(state)  # activates the lifecycle publisher

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self.get_logger().info("inactive: no inputs, no inference")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS  # back to unconfigured

    def destroy_node(self) -> None:
        self._stop_worker()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Console-script entry point (`occupancy_lifecycle_node`)."""
    sys.exit(run(args, node_class=OccupancyLifecycleNode))


if __name__ == "__main__":
    main()
