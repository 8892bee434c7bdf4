"""Gradient ablation: BPTT with surrogate-model against full-model gradients.

    python -m quadtorch.bench.ablation_gradient                 # CPU scale
    python -m quadtorch.bench.ablation_gradient scale=paper device=cuda
    python -m quadtorch.bench.ablation_gradient "modes=[simple,full]"   # the paper's pair only

``modes`` lists the gradient modes to compare: ``simple`` (the paper's surrogate model),
``lagged`` (the simple model with the rate loop and rotor lag, :mod:`quadtorch.dynamics.lagged`)
and ``full`` (autodiff through the full model, the reference). All runs of a seed start from the
same policy parameters and see the same initial states (the forward pass is the full model in
each). Reports return against iterations and against wall time (one figure), the speed and peak
memory of each mode (``quadtorch.bench.sim_speed`` at the same environment count), the seconds
per training iteration of every mode, the modes taking turns (``quadtorch.bench.iteration_cost``), and the
cosine similarity between each surrogate gradient and the full-model gradient of the mean
return with respect to the policy parameters over one training window, at initialisation and
at the policy each mode trained. Settings: ``conf/experiment/ablation_gradient.yaml``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import hydra
import torch
from omegaconf import DictConfig

from quadtorch.bench.common import (as_list, make_bptt, paired_curves_figure, run_training, scale_overrides,
                                    write_json, write_table)
from quadtorch.dynamics.model import DIFFERENTIABLE_MODES
from quadtorch.errors import ConfigError
from quadtorch.utils.checkpoint import load_checkpoint


def gradient_cosine(overrides: list[str], policy_state: dict | None, seed: int, modes: Sequence[str]
                    ) -> dict[str, dict[str, float]]:
    """Cosine similarity between each surrogate gradient and the full-model gradient of one window's
    mean return, for one policy (``policy_state``, or the seed's initial parameters) and the same
    initial states in every mode."""
    grads, returns = {}, {}
    for mode in tuple(m for m in modes if m != "full") + ("full",):
        algo = make_bptt([*overrides, "compile=false"], mode, seed)
        policy = algo.policy
        if policy_state is not None:
            policy.load_state_dict(policy_state)
        ret = algo.rollout()
        policy.zero_grad(set_to_none=True)
        (-ret.mean()).backward()
        grads[mode] = torch.cat([p.grad.flatten() for p in policy.parameters()])
        returns[mode] = float(ret.detach().mean())
    gf = grads["full"]
    return {m: {"cosine": float(torch.nn.functional.cosine_similarity(grads[m], gf, dim=0)),
                "norm": float(grads[m].norm()), "norm_full": float(gf.norm()), "return": returns[m]}
            for m in grads if m != "full"}


def _cells(values: list[float]) -> str:
    return ", ".join(f"{v:.2f}" for v in values)


def run(cfg: DictConfig) -> dict:
    from quadtorch.bench.iteration_cost import measure as measure_iterations
    from quadtorch.bench.sim_speed import run_cell
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    modes = [str(m) for m in cfg.modes]
    bad = [m for m in modes if m not in DIFFERENTIABLE_MODES]
    if bad or "full" not in modes or len(modes) < 2:
        raise ConfigError("modes", f"must list 'full' and at least one surrogate mode of {DIFFERENTIABLE_MODES}, got {modes}")
    base = [f"device={cfg.device}", "progress=false"] + scale_overrides(cfg, "common") + as_list(cfg.extra)
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    for seed in cfg.seeds:
        for mode in modes:
            runs[mode].append(run_training(base + [f"algo.grad={mode}", f"seed={seed}"], out / f"{mode}_seed{seed}"))
    # speed and memory of every mode at the experiment's environment count
    from quadtorch.config import load_config
    run_cfg = load_config(base)
    n_envs = int(run_cfg.num_envs)
    dev = torch.device(cfg.device)
    speed = {m: run_cell(n_envs, m, dev, torch.float32, int(run_cfg.task.episode_steps), 3, bool(run_cfg.compile),
                         [int(h) for h in run_cfg.policy.hidden]) for m in modes}
    # seconds per training iteration, the modes taking turns in blocks (drift reaches every mode alike)
    interleaved = measure_iterations(base, modes, [int(h) for h in run_cfg.policy.hidden],
                                     int(cfg.interleaved_iterations)) if int(cfg.interleaved_iterations) > 0 else None
    # gradient agreement at initialisation and at the policy each mode trained (first seed)
    seed0 = int(cfg.seeds[0])
    cos = {"init": gradient_cosine(base, None, seed0, modes)}
    for mode in modes:
        ckpt = load_checkpoint(Path(runs[mode][0]["out"]) / "checkpoint.pt")
        cos[f"trained_{mode}"] = gradient_cosine(base, ckpt["algorithm"]["policy"], seed0, modes)

    colors = dict(zip(DIFFERENTIABLE_MODES, ("tab:blue", "tab:green", "tab:orange")))
    paired_curves_figure({f"{m} gradients": runs[m] for m in modes}, {f"{m} gradients": colors[m] for m in modes},
                         (("iteration", "iteration"), ("wall_time_s", "training wall time [s]")),
                         "BPTT: surrogate-model vs full-model gradients", out / "ablation_gradient.png", floor=-20)

    summ = {m: [r["summary"] for r in runs[m]] for m in runs}
    per_iter = {m: sum(s["wall_time_s"] / s["iterations"] for s in summ[m]) / len(summ[m]) for m in summ}
    result = {"modes": modes,
              "final_eval_return": {m: [s["final_eval_return"] for s in summ[m]] for m in summ},
              "best_eval_return": {m: [s["best_eval_return"] for s in summ[m]] for m in summ},
              "seconds_per_iteration": per_iter,
              "speedup_per_iteration": {m: per_iter["full"] / per_iter[m] for m in modes if m != "full"},
              "benchmark": {m: {"steps_per_s": speed[m]["steps_per_s"], "peak_mem_mb": speed[m]["peak_mem_mb"]}
                            for m in speed},
              "interleaved_seconds_per_iteration": interleaved,
              "gradient_cosine": cos, "envs": n_envs, "seeds": list(cfg.seeds)}
    write_json(out / "results.json", result)
    lines = [f"Gradient ablation ({cfg.scale} scale, {n_envs} envs, seeds {list(cfg.seeds)})", "",
             "| | " + " | ".join(modes) + " |", "|---|" + "---|" * len(modes)]
    lines.append("| final eval return | " + " | ".join(_cells(result["final_eval_return"][m]) for m in modes) + " |")
    lines.append("| best eval return | " + " | ".join(_cells(result["best_eval_return"][m]) for m in modes) + " |")
    lines.append("| training s / iteration | " + " | ".join(f"{per_iter[m]:.3f}" for m in modes) + " |")
    lines.append("| full s / iteration over this | " + " | ".join(
        f"{result['speedup_per_iteration'][m]:.2f}x" if m != "full" else "1x" for m in modes) + " |")
    if interleaved is not None:
        lines.append("| interleaved s / iteration | " + " | ".join(f"{interleaved[m]['median_s']:.3f}" for m in modes) + " |")
        lines.append("| full over this, interleaved | " + " | ".join(
            f"{interleaved[m]['full_over_this']:.2f}x" if m != "full" else "1x" for m in modes) + " |")
    lines.append("| benchmark steps/s | " + " | ".join(f"{speed[m]['steps_per_s']:,.0f}" for m in modes) + " |")
    lines.append("| benchmark peak MB | " + " | ".join(f"{speed[m]['peak_mem_mb']:,.1f}" for m in modes) + " |")
    surrogates = [m for m in modes if m != "full"]
    lines += ["", "cosine(surrogate gradient, full-model gradient), one window, seed " + str(seed0), "",
              "| policy | " + " | ".join(surrogates) + " |", "|---|" + "---|" * len(surrogates)]
    for k, v in cos.items():
        lines.append(f"| {k} | " + " | ".join(f"{v[m]['cosine']:.3f}" for m in surrogates) + " |")
    write_table(out, "\n".join(lines))
    return result


@hydra.main(config_path="../../conf", config_name="experiment/ablation_gradient", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
