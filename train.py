"""Entry point: ``python train.py +experiment=patrol_cbf`` (Hydra; every setting in conf/).

``task=train`` (default) trains MADDPG / MADDPG-CBF and writes ``episodes.csv`` (one row per
training episode), TorchRL logger output, ``checkpoint.pt``, ``final_eval.pt`` and
``summary.json`` into the Hydra run folder; ``task=random_rollout`` reports the collision
statistics of uniformly random actions. ``resume=<run folder>`` continues a run in its folder.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from safe_marl.config import Config, register_configs, thread_share, to_config

register_configs()
log = logging.getLogger(__name__)


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(dict_cfg: DictConfig) -> dict[str, float]:
    cfg: Config = to_config(dict_cfg)  # unknown keys and every dataclass's validation
    jobs = OmegaConf.select(HydraConfig.get(), "launcher.n_jobs", default=1)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    torch.set_num_threads(thread_share(cfg.threads, jobs, cores or 1))
    log.info("torch threads: %d", torch.get_num_threads())
    run_dir = Path(cfg.resume or HydraConfig.get().runtime.output_dir)
    if cfg.task == "evaluate":
        from safe_marl.evaluation import evaluate_run

        result = evaluate_run(cfg, run_dir)
        log.info("evaluation of %s: %s", run_dir, json.dumps(result))
        return result
    if cfg.task == "train":
        from safe_marl.training import train

        result = train(cfg, run_dir)
    else:
        from safe_marl.rollout import random_rollout, summary

        result = summary(random_rollout(cfg))
    (run_dir / "summary.json").write_text(json.dumps(result, indent=1))
    log.info("shield=%s %s", cfg.shield.enabled, json.dumps(result))
    return result


if __name__ == "__main__":
    main()
