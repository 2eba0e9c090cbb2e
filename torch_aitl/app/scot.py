"""``aitl-scot`` (``python -m torch_aitl.app.scot``): SCOT on a world of the ``env`` group, from the command line.

``aitl-scot [env=car env.layout_seed=1] [starts=all] [random_sets=10] ...`` (presets:
``experiment=scot_paper``, the paper's table) runs
:func:`torch_aitl.scot.run_config` (keys: :class:`~torch_aitl.config.ScotConfig`; ``-m`` sweeps,
e.g. ``-m env.layout_seed=0,1,2``) and writes ``summary.json`` and ``table.md``.
"""

from __future__ import annotations

import torch

from ..scot import run_config
from .cli import hydra_command, register_help
from .config import register
from .rundir import hold_output_dir, register_resolvers

__all__ = ["main"]


def main() -> None:
    """``aitl-scot [env=car env.layout_seed=1] [starts=all] [random_sets=10] ...``
    (keys: :class:`~torch_aitl.config.ScotConfig`; ``-m`` sweeps, e.g. ``-m env.layout_seed=0,1,2``)."""
    import sys

    import hydra
    from hydra.core.hydra_config import HydraConfig

    from ..config import ConfigError, load_scot_config

    register()
    register_resolvers()
    register_help()

    @hydra.main(version_base="1.3", config_path="pkg://torch_aitl.conf", config_name="scot")
    def app(cfg) -> dict:
        try:
            c = load_scot_config(cfg)
            torch.set_num_threads(c.threads)
            hc = HydraConfig.get()
            out_dir = hc.runtime.output_dir
            lock = hold_output_dir(out_dir, cfg, hc, overwrite=c.overwrite, what="SCOT's outputs")
            summary = run_config(c, out_dir)
            lock.release()
        except (ConfigError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        print(summary["table"], end="")
        print(f"written: {out_dir}/summary.json, table.md")
        return summary

    hydra_command(app)


if __name__ == "__main__":
    main()
