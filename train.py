#!/usr/bin/env python
"""Train a quadrotor controller: ``python train.py [algo=bptt|ppo] [obs=state|features] [key=value ...]``.

Every setting lives in ``conf/`` (see ``conf/config.yaml``); outputs go to the Hydra run
directory (``outputs/<algo>_<obs>/<date>/``): TensorBoard events, ``curve.csv``,
``summary.json``, trajectory plots, ``checkpoint.pt`` and the exported ``policy.pt``.
"""
from __future__ import annotations

if __name__ == "__main__":     # first: glibc reads the setting only at process start (quadtorch.launch)
    from quadtorch.launch import relaunch_with_tuned_malloc
    relaunch_with_tuned_malloc()

import json
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from quadtorch.errors import ConfigError
from quadtorch.training import Interrupted, Run, register_resolvers

register_resolvers()          # before Hydra composes: the run folder's name uses ${run_id:}


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    out_dir = HydraConfig.get().runtime.output_dir
    try:
        summary = Run(cfg, out_dir).train()
    except ConfigError as e:
        print(f"error: invalid configuration: {e}", file=sys.stderr)
        sys.exit(2)
    except Interrupted as e:
        print(f"interrupted: {e}", file=sys.stderr)
        sys.exit(130 if e.signame == "SIGINT" else 143)
    print(json.dumps({k: summary[k] for k in ("algo", "obs", "final_eval_return", "success_rate",
                                               "success_rate_10s", "env_steps", "wall_time_s")}, indent=2))
    print(f"outputs: {out_dir}")
    return float(summary["final_eval_return"])


if __name__ == "__main__":
    main()
