"""Learning: the models, NumPy inference, the replay, checkpoints, the policy registry, one
DQN learner and one evaluation log, and the trainers (DQN, evolution). No rclpy."""
