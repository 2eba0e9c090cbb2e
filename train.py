"""Entry point: `python train.py teacher=assistive` (see conf/config.yaml and the README)."""

import sys

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torch_aitl.config import ConfigError, validate
from torch_aitl.runner import run


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> dict:
    try:
        validate(cfg)
        torch.set_num_threads(int(cfg.threads))
        summary = run(cfg, HydraConfig.get().runtime.output_dir)
    except (ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    return summary


if __name__ == "__main__":
    main()
