"""Robustness sweep: the perturbations map to the right settings, the sweep runs end to end."""
from __future__ import annotations

import json

import pytest
import torch
from omegaconf import OmegaConf

from quadtorch.config import load_config, make_task
from quadtorch.errors import ConfigError
from quadtorch.evaluation.robustness import (perturbation_overrides, robustness_sweep, sweep_kinds,
                                             upgrade_config)
from quadtorch.training import Run

TINY = ["compile=false", "progress=false", "eval.video=false", "eval.num_envs=8", "task.sim_dt=0.005",
        "eval.seconds=0.4", "eval.sweep.seconds=0.6"]


def test_perturbations_map_to_their_settings():
    cfg = load_config(["obs=features"])
    assert perturbation_overrides(cfg, "pixel", 2.0) == {"task.noise.pixel": 2.0}
    assert perturbation_overrides(cfg, "delay", 0.01) == {"task.delay": pytest.approx(0.06)}
    assert perturbation_overrides(cfg, "thrust", 0.2)["task.randomization.thrust_scale"] == [0.8, 1.2]
    assert perturbation_overrides(cfg, "mass", 0.2)["task.randomization.mass_scale"] == [0.8, 1.2]
    assert perturbation_overrides(cfg, "wind", 0.1) == {"task.wind.force_std": 0.1}
    with pytest.raises(ConfigError, match="eval.sweep.levels"):
        perturbation_overrides(cfg, "gravity", 1.0)


def test_each_policy_is_swept_over_its_own_observation():
    common = ["delay", "thrust", "mass", "wind", "gusts"]
    assert sweep_kinds(load_config([])) == ["position", "attitude", "velocity", *common]
    assert sweep_kinds(load_config(["obs=features"])) == ["pixel", "dropout", "outlier", *common]
    assert sweep_kinds(load_config(["eval.sweep.only=[delay]"])) == ["delay"]
    with pytest.raises(ConfigError, match="eval.sweep.only"):
        sweep_kinds(load_config(["eval.sweep.only=[hail]"]))
    with pytest.raises(ConfigError, match="eval.sweep.levels.pixel"):
        sweep_kinds(load_config(["eval.sweep.levels.pixel=[-1.0]"]))


def test_configs_of_earlier_versions_get_the_noise_free_defaults():
    cfg = OmegaConf.to_container(load_config([]), resolve=True)
    del cfg["task"]["noise"], cfg["task"]["wind"], cfg["eval"]["sweep"]
    old = upgrade_config(OmegaConf.create(cfg))
    assert all(v == 0.0 for v in old.task.noise.values()) and "levels" in old.eval.sweep
    assert old.task.wind.force_std == 0.0


def test_feature_configs_of_earlier_versions_keep_the_linear_pose_and_the_difference():
    cfg = OmegaConf.to_container(load_config(["algo=bptt", "obs=features"]), resolve=True)
    del cfg["policy"]["geometry"]["refine"], cfg["policy"]["geometry"]["velocity"]
    old = upgrade_config(OmegaConf.create(cfg))
    assert old.policy.geometry.refine == 0 and old.policy.geometry.velocity == "difference"
    from quadtorch.training import resume_changes     # and a resumed run counts them as unchanged
    assert resume_changes(cfg, load_config(["algo=bptt", "obs=features"])) == []
    assert resume_changes(cfg, load_config(["algo=bptt", "obs=features", "policy.geometry.refine=2"]))


def test_sweep_levels_change_the_flight():
    cfg = load_config(TINY + ["eval.sweep.only=[velocity,thrust]", "eval.sweep.levels.velocity=[0.0,1.0]",
                              "eval.sweep.levels.thrust=[0.05,0.3]"])
    task = make_task(cfg, num_envs=8)
    gain = torch.zeros(task.obs_dim, 4)
    gain[12:15, 1:] = 0.5 * torch.eye(3)       # rates from the observed velocity: noise must show
    rows = robustness_sweep(cfg, lambda obs: task.u_hover + obs @ gain)
    assert [(r["perturbation"], r["level"]) for r in rows] == [("velocity", 0.0), ("velocity", 1.0),
                                                                 ("thrust", 0.05), ("thrust", 0.3)]
    assert rows[0]["return"] != rows[1]["return"] and rows[2]["return"] != rows[3]["return"]
    again = robustness_sweep(cfg, lambda obs: task.u_hover + obs @ gain)
    assert again == rows                        # the noise of the evaluation is seeded


def test_evaluate_cli_writes_the_sweep(tmp_path):
    from quadtorch import evaluate

    Run(load_config(TINY + ["num_envs=8", "iterations=1", "eval.every=1", "policy.hidden=[16]", "export=false",
                            "threads=2"]), tmp_path).train()
    report = evaluate.main([f"checkpoint={tmp_path / 'checkpoint.pt'}", "sweep=true", f"out={tmp_path / 'sw'}",
                            "eval.sweep.only=[position,delay]", "eval.sweep.levels.position=[0.0,0.05]",
                            "eval.sweep.levels.delay=[0.0,0.02]"])
    rows = json.loads((tmp_path / "sw" / "robustness.json").read_text())
    assert rows == report["sweep"] and len(rows) == 4
    assert (tmp_path / "sw" / "robustness.png").stat().st_size > 0
    assert "| delay (s added) | 0.02 |" in (tmp_path / "sw" / "robustness.md").read_text()
    with pytest.raises(SystemExit):
        evaluate.main([f"checkpoint={tmp_path / 'checkpoint.pt'}", "sweep=maybe"])


def test_the_sweep_starts_from_the_papers_task_for_a_robust_policy():
    from quadtorch.evaluation.robustness import nominal

    robust = load_config(["realism=robust", "task.wind.force_std=0.1"])
    assert robust.task.noise.position > 0 and robust.task.randomization.thrust_scale[0] < 0.95
    base = nominal(robust)
    plain = load_config([])
    assert base.task.noise == plain.task.noise and base.task.randomization == plain.task.randomization


def test_the_sweep_levels_are_todays_not_the_runs(tmp_path):
    from quadtorch import evaluate
    from quadtorch.utils.checkpoint import load_checkpoint, save_checkpoint

    Run(load_config(TINY + ["num_envs=8", "iterations=1", "eval.every=1", "policy.hidden=[16]", "export=false",
                            "threads=2"]), tmp_path).train()
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt", "checkpoint")
    ckpt["config"]["eval"]["sweep"]["levels"] = {"position": [0.0, 9.0]}     # a run stored with other levels
    save_checkpoint(tmp_path / "checkpoint.pt", ckpt)
    report = evaluate.main([f"checkpoint={tmp_path / 'checkpoint.pt'}", "sweep=true", f"out={tmp_path / 'sw'}",
                            "eval.sweep.only=[position]"])
    assert [r["level"] for r in report["sweep"]] == list(load_config([]).eval.sweep.levels.position)


def test_compare_figure_draws_every_policy():
    from quadtorch.evaluation.robustness import compare_figure

    rows = [{"perturbation": "wind", "level": x, "success_rate": 1 - x, "return": -5.0} for x in (0.0, 0.2)]
    fig = compare_figure({"a": rows, "b": rows[:1]})
    assert len(fig.axes[0].lines) == 2


def test_the_feature_robust_recipe_is_robust_with_its_student_settings():
    """realism=robust_features: realism=robust's vehicle, wind and gate, the refined layer, and in
    DAgger dropouts only; a state run is refused by the layer's key."""
    from quadtorch.training import validate_config

    robust = load_config(["obs=features", "realism=robust"])
    cfg = load_config(["obs=features", "realism=robust_features"])
    validate_config(cfg)
    assert (cfg.task.noise.pixel, cfg.task.noise.dropout, cfg.task.noise.outlier) == (0.0, 0.02, 0.0)
    assert (cfg.policy.geometry.frames, cfg.policy.geometry.refine, cfg.policy.geometry.velocity) == (5, 3, "fit")
    for key in ("randomization", "wind", "feature_gate"):
        assert cfg.task[key] == robust.task[key]
    with pytest.raises(ConfigError, match="policy.geometry.enabled"):
        validate_config(load_config(["realism=robust_features"]))


def test_a_feature_runs_teacher_trains_on_the_true_state():
    """The teacher labels the student's states from the truth: the run's observation noise is not
    its own (unless teacher.config sets it), the vehicle's perturbations are."""
    from quadtorch.training import teacher_config

    t = teacher_config(load_config(["algo=bptt", "obs=features", "realism=robust"]))
    assert (t.task.noise.position, t.task.noise.attitude, t.task.noise.velocity) == (0.0, 0.0, 0.0)
    assert t.task.wind.force_std == 0.1 and list(t.task.randomization.mass_scale) == [0.8, 1.2]
    own = teacher_config(load_config(["algo=bptt", "obs=features", "realism=robust",
                                      "+teacher.config.task.noise.velocity=0.05"]))
    assert own.task.noise.velocity == 0.05 and own.task.noise.position == 0.0
