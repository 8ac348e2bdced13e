"""The ROS layer of the planner: the node, its parameters and QoS profiles."""
