"""Training: DQN for the shared-weight models (dqn.py)."""
