"""Quadrotor dynamics: full model (forward), simple model (backward), the surrogate step."""
from quadtorch.dynamics.delay import DelaySchedule, delay_schedule
from quadtorch.dynamics.full import QuadState, full_interval, full_substep, rate_controller
from quadtorch.dynamics.model import GRAD_MODES, QuadrotorDynamics
from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.dynamics.simple import SimpleStep, simple_step, simple_step_vjp
from quadtorch.dynamics.surrogate import SurrogateStep, surrogate_step

__all__ = [
    "DelaySchedule", "delay_schedule", "QuadState", "full_interval", "full_substep", "rate_controller",
    "GRAD_MODES", "QuadrotorDynamics", "QuadrotorParams", "SimpleStep", "simple_step", "simple_step_vjp",
    "SurrogateStep", "surrogate_step",
]
