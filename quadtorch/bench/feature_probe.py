"""Feature-observation probe: DAgger a feature-based student from a state-based teacher.

    python train.py                                                   # a state-based teacher
    python -m quadtorch.bench.feature_probe teacher=outputs/bptt_state/<date>/policy.pt

If the student, which sees only the 5-frame feature history and the last actions, gets close to
the teacher on the shared evaluation, the feature observation carries what the controller needs
(and a gap of feature-based BPTT is one of optimisation). Writes ``table.md``, ``results.json``,
``feature_probe.png`` and TensorBoard events into ``out``. Settings:
``conf/experiment/feature_probe.yaml``; the algorithm: :mod:`quadtorch.algorithms.distill`.
"""
from __future__ import annotations

from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from quadtorch.bench.common import as_list, publish_figures, write_json, write_table


def run(cfg: DictConfig) -> dict:
    from torch.utils.tensorboard import SummaryWriter

    from quadtorch.algorithms.distill import dagger, load_teacher
    from quadtorch.config import load_config, make_task
    from quadtorch.evaluation import Evaluator
    from quadtorch.tasks.runner import episode_generator
    from quadtorch.training import build_policy

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    base = [f"device={cfg.device}", f"seed={cfg.seed}", f"num_envs={cfg.num_envs}"] + as_list(cfg.extra)
    fcfg = load_config(["obs=features"] + base)
    scfg = load_config(["obs=state"] + base)
    path = Path(str(cfg.teacher))
    task = make_task(fcfg, grad="none")
    teacher_fn = load_teacher(path, task, key="teacher")

    # the teacher on the shared evaluation (it flies on the state; the evaluator hands it the scaled one)
    s_eval = Evaluator(scfg.eval, partial(make_task, scfg), compile=bool(scfg.compile))
    s_task = s_eval.task(float(scfg.eval.seconds))
    teacher_metrics = s_eval.run(lambda obs: teacher_fn(s_task.encoder.to_raw(obs))).metrics()

    f_eval = Evaluator(fcfg.eval, partial(make_task, fcfg), compile=bool(fcfg.compile))
    student = build_policy(fcfg, task)
    writer = SummaryWriter(str(out / "tb"))
    g = torch.Generator(device=task.device).manual_seed(int(cfg.seed) + 3)
    history = dagger(task, student, teacher_fn, int(cfg.rounds), int(cfg.epochs), int(cfg.batch_size), float(cfg.lr),
                     generator=g, episodes=episode_generator(task, int(fcfg.seed)), compile=bool(fcfg.compile),
                     evaluate=lambda pol: f_eval.run(pol).metrics(),
                     log=lambda k, v, i: writer.add_scalar(k, v, i))
    rows = [{"round": h.round, "dataset": h.dataset_size, "fit_loss": h.fit_loss, "seconds": h.seconds, **h.metrics}
            for h in history]
    result = {"teacher": str(path), "teacher_metrics": teacher_metrics, "rounds": rows}
    write_json(out / "results.json", result)

    lines = [f"Feature probe: DAgger from the state-based teacher `{path}` ({cfg.num_envs} envs per round, "
             f"student {list(fcfg.policy.hidden)})", "",
             "| round | pairs | fit loss | eval return | success | crash |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['round']} | {r['dataset']} | {r['fit_loss']:.5f} | {r['eval_return']:.2f} | "
              f"{100 * r['success_rate']:.0f}% | {100 * r['crash_rate']:.0f}% |" for r in rows]
    lines += ["", f"Teacher (state observation): eval return {teacher_metrics['eval_return']:.2f}, "
                  f"success {100 * teacher_metrics['success_rate']:.0f}%, crash {100 * teacher_metrics['crash_rate']:.0f}%."]
    table = "\n".join(lines)

    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot([r["round"] for r in rows], [r["eval_return"] for r in rows], "o-", label="feature-based student")
    ax.axhline(teacher_metrics["eval_return"], color="k", ls="--", label="state-based teacher")
    ax.set_xlabel("DAgger round")
    ax.set_ylabel("evaluation return")
    ax.set_title("feature observation probe (DAgger)")
    ax.grid(alpha=0.3)
    ax.legend()
    publish_figures(out, {"distill/eval_return": ("feature_probe.png", fig)}, {"distill/table": table}, writer=writer)
    write_table(out, table)
    return result


@hydra.main(config_path="../../conf", config_name="experiment/feature_probe", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
