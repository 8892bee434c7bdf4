"""Fly a trained policy on the evaluation set: ``python -m quadtorch.evaluate checkpoint=PATH``.

Loads ``checkpoint.pt`` of a run (it stores the run's full config), rebuilds the policy, flies
the 3 s and the 10 s evaluation and prints their metrics as JSON; plots (3D and top-down
trajectories, position error over time) go to ``out`` (default: ``<run dir>/evaluation/``).
Further ``key=value`` arguments override the stored config, e.g. ``eval.num_envs=1024``,
``eval.init=throw`` (the recovery stress test: 10 s from throws, success, crashes and the time
until the vehicle is stable), ``task.randomize=false`` or ``device=cuda``.

``sweep=true`` instead flies the robustness sweep (:mod:`quadtorch.evaluation.robustness`: each
perturbation of ``eval.sweep.levels`` alone, level by level) and writes ``robustness.json``,
``robustness.md`` and ``robustness.png`` to ``out``.

``python -m quadtorch.evaluate policy=PATH/policy.pt [key=value ...]`` flies an exported controller
from its input contract alone (:mod:`quadtorch.evaluation.contract`), on initial states drawn
with ``eval.seed`` (default: a seed the evaluation set does not use) from ``eval.init``, with the
configuration of ``conf/`` plus the overrides (the observation type follows the file's input size).
"""
from __future__ import annotations

if __name__ == "__main__":     # first: glibc reads the setting only at process start (quadtorch.launch)
    from quadtorch.launch import relaunch_with_tuned_malloc
    relaunch_with_tuned_malloc()

import json
import math
import sys
from functools import partial
from pathlib import Path

import torch
from omegaconf import OmegaConf

from quadtorch.config import make_task
from quadtorch.errors import ConfigError
from quadtorch.evaluation import Evaluator
from quadtorch.evaluation.video import trajectory_video
from quadtorch.evaluation.plots import save_figure, trajectory_figure
from quadtorch.evaluation.robustness import upgrade_config
from quadtorch.utils.checkpoint import load_checkpoint


def load_policy(checkpoint: str | Path, overrides: list[str] | None = None):
    """``(cfg, task, act)`` for a run checkpoint: ``act(obs)`` gives deterministic actions."""
    from quadtorch.training import build_algorithm, build_policy

    ckpt = load_checkpoint(checkpoint, "checkpoint")
    cfg = OmegaConf.create(ckpt["config"])
    cfg = upgrade_config(cfg)             # runs stored before the noise models: no noise, as they flew
    if overrides:
        OmegaConf.set_struct(cfg, True)
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(overrides))
        except Exception as e:  # omegaconf raises several types for unknown keys
            raise ConfigError("override", str(e).splitlines()[0]) from None
    torch.manual_seed(int(cfg.seed))
    task = make_task(cfg, grad=cfg.algo.grad)
    policy = build_policy(cfg, task)
    algo = build_algorithm(cfg, task, policy)
    state = ckpt["algorithm"]
    state = {k: v for k, v in state.items() if k != "task_rng"} if "task_rng" in state else state
    algo.load_state_dict({**algo.state_dict(), **state})
    return cfg, task, algo.act


def evaluate_exported(path: str | Path, overrides: list[str]) -> dict:
    """Metrics of an exported ``policy.pt`` flown from its contract (see the module docstring)."""
    from quadtorch.config import load_config
    from quadtorch.evaluation.contract import fly_exported, policy_input_size

    from quadtorch.policies.deploy import load_exported

    path = Path(path)
    policy = load_exported(path)
    n_in = policy_input_size(policy)
    kind = {27: "state", 82: "features"}.get(n_in)
    if kind is None:
        raise ConfigError("policy", f"{str(path)!r} takes {n_in} values; the contracts have 27 (state) or 82 (features)")
    cfg = load_config([f"obs={kind}", "compile=false", "eval.seed=777", *overrides])
    task = make_task(cfg, num_envs=int(cfg.eval.num_envs), grad="none")
    report = {"policy": str(path), "observation": kind, "init": str(cfg.eval.init), "seed": int(cfg.eval.seed)}
    tol = cfg.eval.success
    for seconds in (float(cfg.eval.seconds), float(cfg.eval.long_seconds)):
        g = torch.Generator(device=task.device).manual_seed(int(cfg.eval.seed))
        initial = task.reset(g, init=str(cfg.eval.init))
        res = fly_exported(policy, task, kind, initial, int(round(seconds / task.dt)), g)
        ok = ~res["crashed"] & (res["position_error"] < float(tol.position_tol)) & \
            (res["speed"] < float(tol.velocity_tol)) & (res["cos_tilt"] > math.cos(math.radians(float(tol.tilt_tol_deg))))
        report[f"{seconds:g}s"] = {"eval_return": round(float(res["return"].mean()), 5),
                                   "success_rate": round(float(ok.float().mean()), 5),
                                   "crash_rate": round(float(res["crashed"].float().mean()), 5)}
    return report


_OWN_ARGS = ("checkpoint", "out", "policy", "sweep")


def _sweep(cfg, act, out: Path, overrides: list[str]) -> dict:
    from quadtorch.config import load_config
    from quadtorch.evaluation.robustness import robustness_sweep, sweep_figure, sweep_table

    # the levels are today's conf/eval/default.yaml (with the command line's eval.sweep.*), not the run's
    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    cfg.eval.sweep = load_config([o for o in overrides if o.startswith("eval.sweep.")]).eval.sweep
    try:
        rows = robustness_sweep(cfg, act, progress=print)
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    seconds = float(cfg.eval.sweep.seconds)
    table = sweep_table(rows, seconds)
    (out / "robustness.json").write_text(json.dumps(rows, indent=2))
    (out / "robustness.md").write_text(table + "\n")
    save_figure(sweep_figure(rows, f"{cfg.algo.name}, {cfg.obs.type}: one perturbation at a time", seconds),
                str(out / "robustness.png"))
    print(table)
    print(f"sweep: {out}")
    return {"sweep": rows}


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = dict(a.split("=", 1) for a in argv if a.split("=", 1)[0] in _OWN_ARGS)
    overrides = [a for a in argv if a.split("=", 1)[0] not in _OWN_ARGS]
    for a in overrides:
        if "=" not in a:
            raise SystemExit(f"error: arguments are key=value, got {a!r}")
    if "policy" in args:
        try:
            report = evaluate_exported(args["policy"], overrides)
        except ConfigError as e:
            raise SystemExit(f"error: {e}") from None
        print(json.dumps(report, indent=2))
        return report
    if "checkpoint" not in args:
        raise SystemExit("usage: python -m quadtorch.evaluate checkpoint=PATH [out=DIR] [key=value ...]\n"
                         "       python -m quadtorch.evaluate policy=PATH/policy.pt [key=value ...]")
    try:
        cfg, task, act = load_policy(args["checkpoint"], overrides)
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    out = Path(args.get("out", Path(args["checkpoint"]).parent / "evaluation"))
    out.mkdir(parents=True, exist_ok=True)
    sweep = args.get("sweep", "false").lower()
    if sweep not in ("true", "false"):
        raise SystemExit(f"error: sweep: must be true or false, got {args['sweep']!r}")
    if sweep == "true":
        return _sweep(cfg, act, out, overrides)
    evaluator = Evaluator(cfg.eval, partial(make_task, cfg), compile=bool(cfg.compile))
    report = {}
    for seconds in (float(cfg.eval.seconds), float(cfg.eval.long_seconds)):
        res = evaluator.run(act, seconds=seconds)
        tag = f"{seconds:g}s"
        report[tag] = {k: round(v, 5) for k, v in res.metrics().items()}
        save_figure(trajectory_figure(res, task.goal.tolist(), task.dt,
                                      f"{tag} evaluation ({cfg.algo.name}, {cfg.obs.type}): return "
                                      f"{res.mean_return:.2f}, success {100 * res.success_rate:.0f}%"),
                    str(out / f"trajectories_{tag}.png"))
    if cfg.eval.get("video", True):                # the last (long) evaluation, as a video (older runs' configs
        report["video"] = str(trajectory_video(     # have no video keys: the defaults)
            res, out / f"trajectories_{tag}.mp4", task.dt, task.goal.tolist(), fps=int(cfg.eval.get("video_fps", 25)),
            envs=int(cfg.eval.get("video_envs", 4)), camera=task.camera, points=task.feature_points))
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    print(f"plots: {out}")
    return report


if __name__ == "__main__":
    main()
