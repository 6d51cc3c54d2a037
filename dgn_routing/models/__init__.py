"""Learned routing models (PyTorch)."""

from .dgn import MASKED_Q, MODEL_KINDS, ModelConfig, RoutingQNet

__all__ = ["MASKED_Q", "MODEL_KINDS", "ModelConfig", "RoutingQNet"]
