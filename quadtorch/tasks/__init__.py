"""Tasks: the hover / recovery task and the trajectory-tracking task, registered by ``task.name``."""
from quadtorch.tasks.registry import register_task, task_class, task_names
from quadtorch.tasks.hover import HoverTask, StepOutput, TaskState, copy_state, detach_state, map_state, merge_states
from quadtorch.tasks.reward import HoverReward, huber_norm
from quadtorch.tasks.track import TrackTask  # noqa: F401  (registers task.name: track)

__all__ = ["HoverTask", "TrackTask", "StepOutput", "TaskState", "copy_state", "detach_state", "map_state", "merge_states",
           "HoverReward", "huber_norm", "register_task", "task_class", "task_names"]
