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

from quadtorch.bench.common import as_list, curve_xy, run_training, scale_overrides, write_json


def run(cfg: DictConfig) -> dict:
    import matplotlib.pyplot as plt
    from quadtorch.evaluation.plots import save_figure

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    base = ["obs=features", "algo=bptt", f"device={cfg.device}", "progress=false"] + \
        scale_overrides(cfg, "common") + as_list(cfg.extra)
    runs: dict[str, list[dict]] = {"pretrained": [], "scratch": []}
    for seed in cfg.seeds:
        for name, flag in (("pretrained", "true"), ("scratch", "false")):
            runs[name].append(run_training(base + [f"pretrain.enabled={flag}", f"seed={seed}"], out / f"{name}_seed{seed}"))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for name, color in (("pretrained", "tab:green"), ("scratch", "tab:gray")):
        for i, r in enumerate(runs[name]):
            for ax, x in ((axes[0], "env_steps"), (axes[1], "wall_time_s")):
                xs, ys = curve_xy(r["curve"], x)
                ax.plot(xs, ys, color=color, alpha=0.85, label=f"{name}" if i == 0 else None)
    for ax, label in ((axes[0], "env samples"), (axes[1], "training wall time [s] (pretraining excluded)")):
        for t in (-15, -11, -7, -5.3):
            ax.axhline(t, color="gray", lw=0.6, ls=":")
        ax.set_xlabel(label); ax.set_ylabel("evaluation return"); ax.grid(alpha=0.3); ax.legend()
        ax.set_ylim(bottom=max(ax.get_ylim()[0], -25))
    fig.suptitle("feature-based BPTT with and without state-representation pretraining")
    fig.tight_layout()
    save_figure(fig, str(out / "ablation_pretraining.png"))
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
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


@hydra.main(config_path="../../conf", config_name="experiment/ablation_pretraining", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
