"""The simulation core: topologies, the batched simulator and its compiled kernels, the
observation, the reference loop, metrics, rollouts and the rule-based policies (Q-routing
included). Imports neither torch nor rclpy."""
