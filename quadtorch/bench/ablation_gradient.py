"""Gradient ablation: BPTT with simple-model (surrogate) against full-model gradients.

    python -m quadtorch.bench.ablation_gradient                 # CPU scale
    python -m quadtorch.bench.ablation_gradient scale=paper device=cuda

Both runs of a seed start from the same policy parameters and see the same initial states
(the forward pass is the full model in both). Reports return against iterations and against
wall time (one figure), the speed and peak memory of each mode (``quadtorch.bench.sim_speed``
at the same environment count), and the cosine similarity between the simple and the full
gradient of the mean return with respect to the policy parameters over one training window,
at initialisation and after training. Settings: ``conf/experiment/ablation_gradient.yaml``.
"""
from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from quadtorch.bench.common import (as_list, paired_curves_figure, run_training, scale_overrides, write_json,
                                    write_table)


def gradient_cosine(overrides: list[str], policy_state: dict | None, seed: int) -> dict[str, float]:
    """Cosine similarity of the simple and full gradients of one window's mean return."""
    from quadtorch.algorithms.bptt import BPTT
    from quadtorch.config import load_config, make_task
    from quadtorch.training import build_policy

    cfg = load_config(list(overrides) + ["compile=false", f"seed={seed}"])
    torch.manual_seed(seed)
    grads = {}
    for mode in ("simple", "full"):
        task = make_task(cfg, grad=mode)
        policy = build_policy(cfg, task)
        if policy_state is not None:
            policy.load_state_dict(policy_state)
        algo = BPTT(cfg, task, policy)
        task.grad = mode
        task.seed(seed)
        ret = algo.rollout()
        policy.zero_grad(set_to_none=True)
        (-ret.mean()).backward()
        grads[mode] = torch.cat([p.grad.flatten() for p in policy.parameters()])
        grads[mode + "_return"] = float(ret.detach().mean())
    gs, gf = grads["simple"], grads["full"]
    return {"cosine": float(torch.nn.functional.cosine_similarity(gs, gf, dim=0)),
            "norm_simple": float(gs.norm()), "norm_full": float(gf.norm()),
            "return_simple": grads["simple_return"], "return_full": grads["full_return"]}


def run(cfg: DictConfig) -> dict:
    from quadtorch.bench.sim_speed import run_cell
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    base = [f"device={cfg.device}", "progress=false"] + scale_overrides(cfg, "common") + as_list(cfg.extra)
    runs: dict[str, list[dict]] = {"simple": [], "full": []}
    for seed in cfg.seeds:
        for mode in ("simple", "full"):
            runs[mode].append(run_training(base + [f"algo.grad={mode}", f"seed={seed}"], out / f"{mode}_seed{seed}"))
    # speed and memory of both modes at the experiment's environment count
    from quadtorch.config import load_config
    run_cfg = load_config(base)
    n_envs = int(run_cfg.num_envs)
    dev = torch.device(cfg.device)
    speed = {m: run_cell(n_envs, m, dev, torch.float32, int(run_cfg.task.episode_steps), 3, bool(run_cfg.compile),
                         [int(h) for h in run_cfg.policy.hidden]) for m in ("simple", "full")}
    # gradient agreement at initialisation and after training (the simple run's and the full run's policies)
    cos = {}
    seed0 = int(cfg.seeds[0])
    cos["init"] = gradient_cosine(base, None, seed0)
    for mode in ("simple", "full"):
        ckpt = torch.load(Path(runs[mode][0]["out"]) / "checkpoint.pt", map_location="cpu", weights_only=False)
        cos[f"trained_{mode}"] = gradient_cosine(base, ckpt["algorithm"]["policy"], seed0)

    paired_curves_figure({f"{m} gradients": runs[m] for m in ("simple", "full")},
                         {"simple gradients": "tab:blue", "full gradients": "tab:orange"},
                         (("iteration", "iteration"), ("wall_time_s", "training wall time [s]")),
                         "BPTT: simple-model (surrogate) vs full-model gradients", out / "ablation_gradient.png", floor=-20)

    summ = {m: [r["summary"] for r in runs[m]] for m in runs}
    per_iter = {m: sum(s["wall_time_s"] / s["iterations"] for s in summ[m]) / len(summ[m]) for m in summ}
    result = {"final_eval_return": {m: [s["final_eval_return"] for s in summ[m]] for m in summ},
              "best_eval_return": {m: [s["best_eval_return"] for s in summ[m]] for m in summ},
              "seconds_per_iteration": per_iter, "speedup_per_iteration": per_iter["full"] / per_iter["simple"],
              "benchmark": {m: {"steps_per_s": speed[m]["steps_per_s"], "peak_mem_mb": speed[m]["peak_mem_mb"]}
                            for m in speed},
              "gradient_cosine": cos, "envs": n_envs, "seeds": list(cfg.seeds)}
    write_json(out / "results.json", result)
    lines = [f"Gradient ablation ({cfg.scale} scale, {n_envs} envs, seeds {list(cfg.seeds)})", "",
             "| | simple | full |", "|---|---|---|"]
    lines.append("| final eval return | " + " | ".join(", ".join(f"{v:.2f}" for v in result["final_eval_return"][m])
                                                 for m in ("simple", "full")) + " |")
    lines.append("| best eval return | " + " | ".join(", ".join(f"{v:.2f}" for v in result["best_eval_return"][m])
                                                for m in ("simple", "full")) + " |")
    lines.append(f"| training s / iteration | {per_iter['simple']:.3f} | {per_iter['full']:.3f} |")
    lines.append(f"| benchmark steps/s | {speed['simple']['steps_per_s']:,.0f} | {speed['full']['steps_per_s']:,.0f} |")
    lines.append(f"| benchmark peak MB | {speed['simple']['peak_mem_mb']:,.1f} | {speed['full']['peak_mem_mb']:,.1f} |")
    lines += ["", "| policy | cosine(simple grad, full grad) | |simple| | |full| |", "|---|---|---|---|"]
    for k, v in cos.items():
        lines.append(f"| {k} | {v['cosine']:.3f} | {v['norm_simple']:.3g} | {v['norm_full']:.3g} |")
    write_table(out, "\n".join(lines))
    return result


@hydra.main(config_path="../../conf", config_name="experiment/ablation_gradient", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
