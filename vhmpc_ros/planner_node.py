"""The ``planner`` node: VH-MPC guidance over ROS 2 (the plumbing lands with the ROS nodes issue)."""

from __future__ import annotations

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class PlannerNode(Node):
    """Guidance node: odometry and waypoints in, thrust and torque setpoints out."""

    def __init__(self) -> None:
        super().__init__("planner")
        self.get_logger().info("planner node up")


def main(args: list[str] | None = None) -> None:
    """Run the planner node until shutdown (SIGINT exits cleanly with code 0)."""
    rclpy.init(args=args)
    node = None
    try:
        node = PlannerNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
