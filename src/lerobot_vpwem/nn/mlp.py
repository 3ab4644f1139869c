"""The two-layer Mish MLP that the observation encoder uses for every non-image input (LeRobot DP's shape)."""

from torch import nn


def mish_mlp(in_dim: int, dim: int) -> nn.Sequential:
    """(…, in_dim) -> (…, dim): Linear, Mish, Linear."""
    return nn.Sequential(nn.Linear(in_dim, dim), nn.Mish(), nn.Linear(dim, dim))
