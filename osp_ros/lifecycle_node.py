"""The occupancy node as a managed (lifecycle) node: the same work, started by transitions.

    occupancy_lifecycle_node --ros-args --params-file config/osp.params.yaml $(osp remaps nuscenes)
    ros2 lifecycle set /occupancy_node configure     # parameters, extrinsics, the model loaded
    ros2 lifecycle set /occupancy_node activate      # subscriptions, service, timers, inference

    unconfigured --configure--> inactive --activate--> active
    active --deactivate--> inactive (no subscriptions, no service, no inference; model kept)
    inactive --cleanup--> unconfigured (model dropped); any --shutdown--> finalized

The parameters are declared at construction, so `ros2 param set` (and `ros2 param list`)
work before configure; configure reads them. A failed configure (bad parameters, checkpoint,
calibration) logs the reason and leaves the node unconfigured: fix the parameters and
configure again. The cloud publisher is a lifecycle publisher: it publishes only while
active. While not active the node still reports on /diagnostics every `diagnostics.period`:
its `<node>: occupancy` status says "unconfigured" or "inactive" (level OK: the node is as it
was asked to be; a diagnostics aggregator tells it from a dead node, which reports nothing).
Topics, parameters and behaviour are those of `occupancy_node` (osp_ros/occupancy_node.py).
`ros2 launch osp_ros osp.launch.py lifecycle:=true autostart:=true` configures and activates.
"""

from __future__ import annotations

import sys
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Header

from .occupancy_node import NODE_NAME, StartupError, _OccupancyCore, run

__all__ = ["OccupancyLifecycleNode", "main"]


class OccupancyLifecycleNode(_OccupancyCore, LifecycleNode):
    """Managed variant of OccupancyNode: configure loads, activate subscribes (module doc)."""

    def __init__(self, **kwargs: Any) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self._init_core()
        try:
            self.values = self._declare()  # StartupError (a removed or mistyped parameter): the process exits 1
        except BaseException:
            self.destroy_node()
            raise
        self._phase = "unconfigured"
        self._idle_diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(float(self.values["diagnostics.period"]), self._idle_diagnose)

    def _create_cloud_publisher(self, *args: Any, **kwargs: Any) -> Any:
        return self.create_lifecycle_publisher(*args, **kwargs)

    def _create_diagnostics_publisher(self) -> Any:
        return self._idle_diag_pub  # one /diagnostics publisher for every state

    def _destroy_publisher(self, pub: Any) -> None:
        if pub is self.cloud_pub:
            self.destroy_lifecycle_publisher(pub)
        elif pub is not self._idle_diag_pub:
            self.destroy_publisher(pub)

    def idle_status(self) -> DiagnosticStatus:
        """The report while not active (the active node's own reports take over then)."""
        name = f"{self.get_fully_qualified_name()}: occupancy"
        msg = f"{self._phase} (lifecycle): no inputs, no inference"
        if self._phase != "finalized":
            msg += "; activate to start" if self._phase == "inactive" else "; configure, then activate, to start"
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=name, message=msg, hardware_id=name.split(":")[0])
        status.values = [KeyValue(key="lifecycle_state", value=self._phase)]
        return status

    def _idle_diagnose(self) -> None:
        if self._phase == "active":
            return
        self._idle_diag_pub.publish(
            DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=[self.idle_status()])
        )

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except StartupError as exc:
            self.get_logger().error(f"configure failed: {exc}")
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        self._phase = "inactive"
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._activate()
        except StartupError as exc:
            self.get_logger().error(f"activate failed: {exc}")
            self._deactivate()
            return TransitionCallbackReturn.FAILURE
        self._phase = "active"
        return super().on_activate(state)  # activates the lifecycle publisher

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._phase = "inactive"
        self.get_logger().info("inactive: no inputs, no inference")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        self._phase = "unconfigured"
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        self._phase = "finalized"
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        self._phase = "unconfigured"
        return TransitionCallbackReturn.SUCCESS  # back to unconfigured

    def destroy_node(self) -> None:
        self._stop_worker()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Console-script entry point (`occupancy_lifecycle_node`)."""
    sys.exit(run(args, node_class=OccupancyLifecycleNode))


if __name__ == "__main__":
    main()
