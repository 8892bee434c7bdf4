"""Pretraining ablation: feature-based BPTT with and without state-representation pretraining.

    python -m quadtorch.bench.ablation_pretraining                 # CPU scale
    python -m quadtorch.bench.ablation_pretraining scale=paper device=cuda

Same seeds, same initial policy trunk before pretraining, same evaluation. Writes the learning
curves (against samples and wall time), the final metrics (``table.md``, ``results.json``) and
the pretraining loss. Settings: ``conf/experiment/ablation_pretraining.yaml``.
"""
from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from quadtorch.bench.common import (as_list, paired_curves_figure, run_training, scale_overrides, write_json,
                                    write_table)


def run(cfg: DictConfig) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    base = ["obs=features", "algo=bptt", f"device={cfg.device}", "progress=false"] + \
        scale_overrides(cfg, "common") + as_list(cfg.extra)
    runs: dict[str, list[dict]] = {"pretrained": [], "scratch": []}
    for seed in cfg.seeds:
        for name, flag in (("pretrained", "true"), ("scratch", "false")):
            runs[name].append(run_training(base + [f"pretrain.enabled={flag}", f"seed={seed}"], out / f"{name}_seed{seed}"))
    paired_curves_figure(runs, {"pretrained": "tab:green", "scratch": "tab:gray"},
                         (("env_steps", "env samples"), ("wall_time_s", "training wall time [s] (pretraining excluded)")),
                         "feature-based BPTT with and without state-representation pretraining",
                         out / "ablation_pretraining.png")
    summ = {k: [r["summary"] for r in v] for k, v in runs.items()}
    keys = ("final_eval_return", "best_eval_return", "success_rate", "success_rate_10s", "crash_rate")
    result = {k: {m: [s[m] for s in summ[k]] for m in keys} for k in summ}
    result["pretraining"] = [{m: s.get(m) for m in ("pretrain_initial_loss", "pretrain_final_loss",
                                                     "pretrain_dataset", "pretrain_time_s")} for s in summ["pretrained"]]
    write_json(out / "results.json", result)
    lines = [f"Pretraining ablation ({cfg.scale} scale, seeds {list(cfg.seeds)})", "",
             "| metric | pretrained | scratch |", "|---|---|---|"]
    for m in keys:
        lines.append(f"| {m} | " + " | ".join(", ".join(f"{v:.3f}" for v in result[k][m]) for k in ("pretrained", "scratch")) + " |")
    p = result["pretraining"][0]
    lines += ["", f"Pretraining (seed {cfg.seeds[0]}): {p['pretrain_dataset']} pairs, MSE "
                  f"{p['pretrain_initial_loss']:.4f} -> {p['pretrain_final_loss']:.4f} in {p['pretrain_time_s']:.0f} s."]
    write_table(out, "\n".join(lines))
    return result


@hydra.main(config_path="../../conf", config_name="experiment/ablation_pretraining", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
