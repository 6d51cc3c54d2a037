"""The neighbour-only protocol the ROS routers run (the same rules as the core, message by
message), and who may change a running network (signed control). No torch, no rclpy."""
