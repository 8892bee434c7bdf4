"""Sensors: the differentiable double-sphere camera."""
from quadtorch.sensors.camera import DoubleSphereCamera

__all__ = ["DoubleSphereCamera"]
