"""``aitl-train`` (``python train.py`` in a clone): the teaching experiment from the command line.

``aitl-train teacher=assistive`` composes the packaged ``conf/config.yaml`` (Hydra), runs the
experiment (:func:`torch_aitl.app.launcher.run_jobs`, which the ``batched`` sweep launcher
shares) and writes ``metrics.csv``, TensorBoard, figures and checkpoints (docs/runs.md).

Exit status: 0 finished; 2 a bad config, resume or memory estimate (one line naming the key);
3 the run directory is held by another process; 1 any other failure; 128 + N when signal N
(SIGINT, SIGTERM) interrupted the run after a checkpoint. In a ``-m`` sweep the first job that
does not finish ends the sweep with its status. The last line printed says where the outputs are.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from . import STARTED
from .config import register
from .launcher import JobSpec, run_jobs
from .rundir import register_resolvers

__all__ = ["main"]

register()  # every schema's defaults in Hydra's ConfigStore: conf/config.yaml only selects options
register_resolvers()  # conf/config.yaml's hydra.run.dir uses them


@hydra.main(version_base="1.3", config_path="pkg://torch_aitl.conf", config_name="config")
def main(cfg: DictConfig) -> dict:
    hc = HydraConfig.get()
    spec = JobSpec(cfg, hc.runtime.output_dir, hc, list(hc.overrides.task))
    return run_jobs([spec], started=STARTED)[0]


if __name__ == "__main__":
    main()
