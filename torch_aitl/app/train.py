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

import os
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, open_dict

from . import STARTED
from .cli import hydra_command, register_help
from .config import register
from .launcher import JobSpec, resume_sweep_argv, resume_target, run_jobs
from .rundir import register_resolvers

__all__ = ["main"]

register()  # every schema's defaults in Hydra's ConfigStore: conf/config.yaml only selects options
register_resolvers()  # conf/config.yaml's hydra.run.dir uses them
register_help()  # and its hydra.help.template this one


@hydra.main(version_base="1.3", config_path="pkg://torch_aitl.conf", config_name="config")
def _app(cfg: DictConfig) -> dict:
    hc = HydraConfig.get()
    out_dir = hc.runtime.output_dir
    if hc.mode == RunMode.MULTIRUN and cfg.get("resume"):  # a resumed sweep's job (Hydra's basic launcher)
        resume, run_dir = resume_target(cfg.resume, hc.sweep.dir, out_dir)
        if os.path.realpath(run_dir) != os.path.realpath(out_dir) and os.path.isdir(out_dir) and not os.listdir(out_dir):
            os.rmdir(out_dir)  # the job directory Hydra made: the run writes into its own
        with open_dict(cfg):
            cfg.resume = resume
        out_dir = run_dir
    spec = JobSpec(cfg, out_dir, hc, list(hc.overrides.task))
    return run_jobs([spec], started=STARTED)[0]


def main() -> None:
    """The command line (Hydra's errors about it in one line, exit status 2: :mod:`torch_aitl.app.cli`;
    ``-m resume=<sweep dir>`` continues that sweep: :func:`~torch_aitl.app.launcher.resume_sweep_argv`)."""
    sys.argv[1:] = resume_sweep_argv(sys.argv[1:])
    hydra_command(_app)


if __name__ == "__main__":
    main()
