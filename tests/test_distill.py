"""DAgger distillation of a state-based teacher into a feature-based student."""
from __future__ import annotations

import pytest
import torch

from conftest import make_task
from quadtorch.algorithms.distill import collect_labelled, dagger
from quadtorch.errors import ConfigError
from quadtorch.policies import MLPPolicy


def _teacher(task):
    """A fixed, non-trivial state feedback: thrust from height error, rates from tilt (raw state obs)."""
    def fn(raw):
        p, R, v = raw[:, :3], raw[:, 3:12].reshape(-1, 3, 3), raw[:, 12:15]
        c = 9.81 - 2.0 * (p[:, 2] - 1.0) - 1.0 * v[:, 2]
        w = torch.stack((2.0 * R[:, 2, 1], -2.0 * R[:, 2, 0], torch.zeros_like(c)), dim=-1)
        return torch.cat((c.unsqueeze(-1), w), dim=-1)
    return fn


def test_collect_labelled_shapes_and_teacher_labels():
    task = make_task(3, obs="features", grad="none", task_overrides={"episode_steps": 4}).task
    teacher = _teacher(task)
    X, Y = collect_labelled(task, lambda o: task.u_hover.expand(o.shape[0], 4), teacher, actor_is_teacher=True,
                            episodes=torch.Generator().manual_seed(7))
    assert X.shape == (12, 82) and Y.shape == (12, 4)
    first = task.reset(torch.Generator().manual_seed(7))
    assert torch.allclose(Y[:3], teacher(task.raw_state_observation(first)))   # same seed: same first states


def test_dagger_fits_the_teacher():
    torch.manual_seed(0)
    task = make_task(16, obs="features", grad="none", task_overrides={"episode_steps": 10}).task
    student = MLPPolicy(task.obs_dim, [64, 64], task.u_hover)
    teacher = _teacher(task)
    X, Y = collect_labelled(task, student, teacher, actor_is_teacher=True, episodes=torch.Generator().manual_seed(0))
    with torch.no_grad():
        before = float(((task.scale_actions(student(X)) - task.scale_actions(Y)) ** 2).mean())
    hist = dagger(task, student, teacher, rounds=3, epochs=30, batch_size=64, lr=3e-3)
    assert [h.dataset_size for h in hist] == [160, 320, 480]
    assert hist[-1].fit_loss < 0.5 * before
    with pytest.raises(ConfigError):
        dagger(task, student, teacher, rounds=0, epochs=1, batch_size=8, lr=1e-3)
