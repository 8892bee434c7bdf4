"""Tasks by name: ``task.name`` in the composed config picks the class that builds the task.

A new task registers itself with :func:`register_task` and is imported in
``quadtorch/tasks/__init__.py`` (the one line an added task changes outside its own files).
"""
from __future__ import annotations

from typing import Callable, TypeVar

from quadtorch.errors import ConfigError

_TASKS: dict[str, type] = {}
T = TypeVar("T", bound=type)


def register_task(name: str) -> Callable[[T], T]:
    """Class decorator: make the task class buildable as ``task.name: <name>``."""
    def add(cls: T) -> T:
        if name in _TASKS and _TASKS[name] is not cls:
            raise ValueError(f"task {name!r} is registered twice ({_TASKS[name].__name__}, {cls.__name__})")
        _TASKS[name] = cls
        cls.name = name
        return cls
    return add


def task_class(name: str) -> type:
    """The class registered as ``name``; an unknown name is refused naming ``task.name``."""
    if name not in _TASKS:
        raise ConfigError("task.name", f"no task {name!r}; registered: {sorted(_TASKS)}")
    return _TASKS[name]


def task_names() -> list[str]:
    return sorted(_TASKS)
