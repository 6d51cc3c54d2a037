"""dgn_routing: decentralized packet routing with graph-convolutional multi-agent RL.

The core (topology, sim, observation, policies, metrics, rollout) imports no ROS module.
"""

__version__ = "0.1.0"
