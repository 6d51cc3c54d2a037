"""The ROS 2 layer: thin rclpy adapters over the routing core (nodes, launcher, recorder).

Importing this package does not import rclpy; each node module does.
"""
