"""BPTT against PPO: samples and wall time to the paper's reward targets.

    python -m quadtorch.bench.sample_efficiency obs=state            # CPU scale
    python -m quadtorch.bench.sample_efficiency obs=features scale=paper device=cuda

Both algorithms run with the same seeds, environment count and shared evaluation (the fixed
evaluation set of ``conf/eval``); for each target (-15, -11, -7, -5.3) the first evaluation that
reaches it gives the env samples and the training wall time ("never" when none does). Writes
``table.md``, ``results.json``, ``curves_samples.png``, ``curves_time.png`` and TensorBoard
events into ``out``. Scales and their settings: ``conf/experiment/sample_efficiency.yaml``.
"""
from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from quadtorch.bench.common import (as_list, curve_xy, publish_figures, run_training, scale_overrides, write_json,
                                    write_table)
from quadtorch.bench.targets import crossings, paper_table
from quadtorch.errors import ConfigError


def ratio_lines(results: dict, targets: list[float]) -> str:
    """BPTT's share of PPO's samples and time for every target both reached (all seeds)."""
    lines = []
    for t in targets:
        b, p = results["bptt"][t], results["ppo"][t]
        if b["env_steps"] is None:
            lines.append(f"- {t:g}: BPTT did not reach it with every seed")
        elif p["env_steps"] is None:
            lines.append(f"- {t:g}: PPO did not reach it with every seed; BPTT did "
                         f"({b['env_steps'] / 1e6:.2f} M samples, {b['wall_time_s']:.1f} s)")
        elif p["env_steps"] == 0:
            lines.append(f"- {t:g}: PPO's untrained policy already reaches it (BPTT: {b['env_steps'] / 1e6:.2f} M samples)")
        else:
            lines.append(f"- {t:g}: BPTT used {100 * b['env_steps'] / p['env_steps']:.1f}% of PPO's samples "
                         f"and {100 * b['wall_time_s'] / max(p['wall_time_s'], 1e-9):.1f}% of its time")
    return "\n".join(lines)


def run(cfg: DictConfig) -> dict:
    from matplotlib.ticker import NullFormatter

    from quadtorch.evaluation.plots import learning_curve_figure

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    targets = [float(t) for t in cfg.targets]
    obs = cfg.obs.type
    algos = as_list(cfg.algos) if cfg.get("algos") is not None else as_list(cfg.methods_by_obs[obs])
    for a in algos:
        if a not in cfg.methods:
            raise ConfigError("algos", f"{a!r} is not one of the methods {list(cfg.methods)}")
    common = [f"obs={obs}", f"device={cfg.device}"] + scale_overrides(cfg, obs, "common")
    runs: dict[str, list[dict]] = {a: [] for a in algos}
    for seed in cfg.seeds:
        for algo in algos:
            overrides = common + as_list(cfg.methods[algo]) + [f"seed={seed}", "progress=false"] + \
                scale_overrides(cfg, obs, algo) + as_list(cfg.extra)
            runs[algo].append(run_training(overrides, out / f"{algo}_seed{seed}"))
    results = {a: crossings([r["curve"] for r in runs[a]], targets) for a in algos}
    table = paper_table(results, targets, algos)
    summaries = {a: [r["summary"] for r in runs[a]] for a in algos}
    header = (f"Sample efficiency, {obs} observations, scale {cfg.scale}: "
              f"{summaries[algos[0]][0]['num_envs']} environments, seeds {list(cfg.seeds)}; "
              "samples in millions and training wall time (evaluation excluded) to the first evaluation "
              "whose return reaches the target; means over seeds.")
    def pct(summ: list[dict], key: str) -> str:
        return ", ".join("-" if s.get(key) is None else f"{100 * s[key]:.0f}%" for s in summ)

    final = "\n".join(f"- {a.upper()}: final evaluation return "
                      + ", ".join(f"{s['final_eval_return']:.2f}" for s in summaries[a])
                      + f"; 10 s success {pct(summaries[a], 'success_rate_10s')}, crashes {pct(summaries[a], 'crash_rate_10s')}"
                      + f"; from throws success {pct(summaries[a], 'success_rate_throw')}, crashes "
                      + f"{pct(summaries[a], 'crash_rate_throw')}"
                      + f"; samples {summaries[a][0]['env_steps'] / 1e6:.2f} M; training time "
                      + ", ".join(f"{s['wall_time_s']:.0f} s" for s in summaries[a])
                      + "; whole run " + ", ".join(f"{s.get('total_time_s', float('nan')):.0f} s" for s in summaries[a])
                      for a in algos)
    if {"ppo", "bptt"} <= set(algos):
        final += "\n" + ratio_lines(results, targets)
    write_json(out / "results.json", {"obs": obs, "scale": cfg.scale, "seeds": list(cfg.seeds),
                                      "targets": {a: {str(t): v for t, v in results[a].items()} for a in algos},
                                      "summaries": summaries})
    figures = {}
    for x, label, name in (("env_steps", "env samples", "curves_samples.png"),
                           ("wall_time_s", "training wall time [s]", "curves_time.png")):
        fig = learning_curve_figure({a.upper(): [curve_xy(r["curve"], x) for r in runs[a]] for a in algos}, label,
                                    targets, title=f"{obs}: evaluation return")
        if x == "env_steps":
            fig.axes[0].set_xscale("log")
            fig.axes[0].xaxis.set_minor_formatter(NullFormatter())   # no crowded labels within a decade
        figures[f"sample_efficiency/{name[:-4]}"] = (name, fig)
    publish_figures(out, figures, {"sample_efficiency/table": table})
    write_table(out, f"{header}\n\n{table}\n\n{final}")
    return results


@hydra.main(config_path="../../conf", config_name="experiment/sample_efficiency", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
