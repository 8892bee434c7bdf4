"""Tasks: the hover / recovery task (reset, observation, reward, termination)."""
from quadtorch.tasks.hover import HoverTask, StepOutput, TaskState, merge_states
from quadtorch.tasks.reward import HoverReward, huber_norm

__all__ = ["HoverTask", "StepOutput", "TaskState", "merge_states", "HoverReward", "huber_norm"]
