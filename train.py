"""Entry point: ``python train.py +experiment=patrol_cbf`` (Hydra; see conf/).

Until the MADDPG pipeline lands this runs the experiment's environment, shield included, under
a random policy for ``rollout.episodes`` episodes and reports collision statistics; the results
go to ``summary.json`` in the Hydra run folder.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from safe_marl.config import Config, register_configs
from safe_marl.rollout import random_rollout, summary

register_configs()
log = logging.getLogger(__name__)


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(dict_cfg: DictConfig) -> dict[str, float]:
    cfg: Config = OmegaConf.to_object(dict_cfg)  # runs every dataclass's validation
    result = summary(random_rollout(cfg))
    out = Path(HydraConfig.get().runtime.output_dir)
    (out / "summary.json").write_text(json.dumps(result, indent=1))
    log.info("shield=%s %s", cfg.shield.enabled, json.dumps(result))
    return result


if __name__ == "__main__":
    main()
