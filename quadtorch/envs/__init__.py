"""torchrl adapter of the hover task."""
from quadtorch.envs.torchrl_env import QuadrotorHoverEnv

__all__ = ["QuadrotorHoverEnv"]
