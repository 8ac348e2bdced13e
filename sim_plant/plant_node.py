"""The ``plant`` node: the simulated quadrotor over ROS 2 (the plumbing lands with the ROS nodes issue)."""

from __future__ import annotations

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class PlantNode(Node):
    """Simulated quadrotor: thrust and torque setpoints in, odometry out."""

    def __init__(self) -> None:
        super().__init__("plant")
        self.get_logger().info("plant node up")


def main(args: list[str] | None = None) -> None:
    """Run the plant node until shutdown (SIGINT exits cleanly with code 0)."""
    rclpy.init(args=args)
    node = None
    try:
        node = PlantNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
