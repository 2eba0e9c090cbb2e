"""``env=random_grid``: the random gridworlds of SCOT's paper table (Brown and Niekum, AAAI 2019).

An ``n x n`` deterministic grid (:func:`~torch_aitl.envs.gridworld.make_gridworld` with
``slip=0``: five actions, ``stay`` among them), no terminal state, every cell a start state, each
cell one of ``d`` types (one-hot features), and true weights drawn from a Laplace distribution and
divided by their L1 norm (``||w||_1 = 1``), all seeded by ``seed``. A :class:`TabularWorld`, so
every command line takes it; ``aitl-scot experiment=scot_paper`` runs SCOT on 20 of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..checks import integer, number, opt, string
from ..config import EnvConfig, register_env

__all__ = ["RandomGridEnvConfig", "make_random_grid"]


def make_random_grid(n: int = 9, num_features: int = 8, *, gamma: float = 0.95, seed: int = 0,
                     dtype: torch.dtype = torch.float64, device=None):
    """The :class:`~torch_aitl.envs.tabular.TabularWorld` of the module docstring."""
    from .gridworld import ACTIONS, make_gridworld
    from .tabular import TabularWorld

    g = make_gridworld(n, slip=0.0, features="onehot", num_features=num_features, gamma=gamma, seed=seed,
                       dtype=dtype, device=device)
    w = np.random.default_rng([seed, 1]).laplace(size=num_features)  # a stream apart from the features'
    return TabularWorld.from_mdp(g.mdp, true_weights=torch.as_tensor(w / np.abs(w).sum(), dtype=dtype),
                                 feature_names=g.feature_names, grid_shape=g.shape, action_names=ACTIONS,
                                 name=f"random_grid {n}x{n} seed {seed}")


@dataclass
class RandomGridEnvConfig(EnvConfig):
    """A random gridworld of SCOT's paper table (:func:`make_random_grid`)."""

    name: str = opt("random_grid", string, "a random one-hot gridworld with Laplace weights")
    size: int = opt(9, integer(1), "n: the grid is n x n")
    features: int = opt(8, integer(1), "d cell types (one-hot)")
    gamma: float = opt(0.95, number(0, 1, hi_open=True, what="a discount in [0, 1)"), "discount")
    seed: int = opt(0, integer(0), "seeds the cell types and the weights")

    def build(self, *, dtype, device):
        return make_random_grid(self.size, self.features, gamma=self.gamma, seed=self.seed, dtype=dtype, device=device)

    def num_tasks(self) -> int:
        return self.size * self.size

    def feature_names(self) -> tuple[str, ...]:
        return tuple(f"f{k}" for k in range(self.features))

    def discount(self) -> float:
        return self.gamma

    def max_feature_norm(self) -> float:
        return 1.0

    def max_reward(self, scale: float) -> float:
        return scale  # |<w, e_k>| <= ||w||_1 = 1


register_env(RandomGridEnvConfig)
