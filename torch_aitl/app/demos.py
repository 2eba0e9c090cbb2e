"""``aitl-demos`` (``python -m torch_aitl.app.demos``): write demonstrations of a world's expert to an ``.npz``.

``aitl-demos env=npz env.path=M.npz n=200 out=D.npz`` samples ``n`` trajectories of the world's
expert (``expert.kind``: the soft-optimal policy of ``expert.scale * true reward``, or the
hard-optimal one; ``policy=uniform``: uniformly random actions instead), each from a start state
drawn from the world's start distribution, of at most ``horizon`` steps (default: the world's),
seeded by ``seed``. The file is what ``aitl-fit demos=D.npz`` reads
(:func:`torch_aitl.demonstrations.save_demonstrations`). An existing ``out`` is refused unless
``overwrite=true``. Exit status 2 with one line on bad input.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from ..checks import ConfigError, boolean, fail, integer, mapping_of, one_of, opt, optional, string
from ..config import DTYPES, ExpertConfig, build_section, load_group
from ..demonstrations import sample_trajectories, save_demonstrations
from ..envs.tabular_config import MAX_HORIZON
from ..targets import expert_policy_for
from .cli import hydra_command, register_help
from .config import register

__all__ = ["DemosConfig", "load_demos_config", "write_demonstrations", "main"]

POLICIES = ("expert", "uniform")


@dataclass
class DemosConfig:
    """``aitl-demos``: the world (group ``env``), who demonstrates, how many and how long, the file."""

    env: Any = None  # an EnvConfig, chosen by name (torch_aitl.config.ENVS)
    out: str = opt("???", string, "the .npz to write (mandatory)")
    n: int = opt(100, integer(1, what="demonstrations"), "how many trajectories")
    horizon: int | None = opt(None, optional(integer(1, MAX_HORIZON, "steps per demonstration")),
                              "steps per trajectory at most (they stop at terminal states); null: the world's")
    policy: str = opt("expert", one_of(POLICIES), "expert: the world's expert (expert.kind); uniform: random actions")
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    seed: int = opt(0, integer(0), "seeds the start states and the actions")
    dtype: str = opt("float64", one_of(DTYPES), "float64 | float32")
    overwrite: bool = opt(False, boolean, "replace an existing `out`")


def load_demos_config(cfg: Any) -> DemosConfig:
    """The typed, checked :class:`DemosConfig` of ``cfg`` (Hydra's config or a mapping)."""
    raw = mapping_of(cfg)
    implied: dict = {}
    env = load_group("env", raw.pop("env", None), "car", implied)
    for over in implied.values():  # what env=npz / env=gym set for aitl-train means nothing here
        for k, v in over.items():
            if raw.get(k) == v:
                raw.pop(k)
    c = build_section(DemosConfig, raw, "")
    c.env = env
    if c.out in ("", "???"):
        fail("out", c.out, "the path of the .npz to write (out=D.npz)")
    env.check()
    return c


def write_demonstrations(c: DemosConfig) -> dict[str, Any]:
    """Sample and write ``c``'s demonstrations; returns what was written (path, counts, mean length)."""
    if os.path.exists(c.out) and not c.overwrite:
        raise ValueError(f"out={c.out} exists; choose another file, or overwrite=true to replace it")
    world = c.env.build(dtype=DTYPES[c.dtype], device="cpu")
    mdp = world.mdp
    gen = torch.Generator().manual_seed(c.seed)
    starts = torch.multinomial(mdp.initial.to(torch.float64), c.n, replacement=True, generator=gen)
    if c.policy == "expert":
        policy = expert_policy_for(mdp, world.true_reward(), kind=c.expert.kind, scale=c.expert.scale)
    else:
        policy = torch.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions, dtype=mdp.dtype)
    horizon = int(world.horizon if c.horizon is None else c.horizon)
    demos = sample_trajectories(mdp, policy, starts, horizon=horizon, generator=gen)
    directory = os.path.dirname(os.path.abspath(c.out))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(c.out)}.{os.getpid()}.tmp.npz")
    try:
        save_demonstrations(tmp, demos)
        os.replace(tmp, c.out)  # whole or not at all
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return {"out": c.out, "n": c.n, "horizon": horizon, "mean_length": float(demos.lengths.double().mean())}


def _register_demos() -> None:
    from hydra.core.config_store import ConfigStore

    node = asdict(DemosConfig())
    node.pop("env")
    ConfigStore.instance().store(name="demos_config", node={
        "defaults": [{"env": "car"}, "_self_"], **node,
        "hydra": {"run": {"dir": "."}, "output_subdir": None, "job": {"chdir": False},
                  "job_logging": {"handlers": {"file": {"delay": True}}},
                  "help": {"app_name": "aitl-demos", "template": "${aitl_help:demos}",
                           "header": "aitl-demos: sample demonstrations of a world's expert (or uniform policy) "
                                     "into an .npz file that aitl-fit and env=npz read.\n"
                                     "Usage: aitl-demos env=... n=100 horizon=20 out=D.npz [key=value ...]",
                           "footer": "Exit status: 0 written; 2 a bad option (one line). The file is written "
                                     "whole or not at all.\n--cfg job prints the composed config; "
                                     "--hydra-help Hydra's flags."}}})


def main() -> None:
    """``aitl-demos env=... n=... horizon=... out=D.npz`` (keys: :class:`DemosConfig`)."""
    import hydra

    register()
    _register_demos()
    register_help()

    @hydra.main(version_base="1.3", config_path=None, config_name="demos_config")
    def app(cfg) -> None:
        try:
            c = load_demos_config(cfg)
            written = write_demonstrations(c)
        except (ConfigError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        print(f"wrote {written['n']} demonstrations ({c.policy}, at most {written['horizon']} steps, "
              f"{written['mean_length']:.1f} on average) to {written['out']}")

    hydra_command(app)


if __name__ == "__main__":
    main()
