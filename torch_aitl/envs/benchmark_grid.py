"""What the field's IRL benchmark grids share: the slippery 5-action dynamics and the world around a layout.

ObjectWorld (:mod:`~torch_aitl.envs.objectworld`) and BinaryWorld
(:mod:`~torch_aitl.envs.binaryworld`) are ``n x n`` grids whose cells are the states (state
``r * n + c`` is cell ``(r, c)``), with :data:`ACTIONS` = ``stay, up, down, left, right``. An
action is carried out with probability ``1 - slip`` and replaced by a uniformly random one of the
five otherwise (so the intended move happens with probability ``1 - slip + slip / 5``); a move
off the grid keeps the agent in place. Nothing is terminal and every cell is a start state
(``P0`` uniform), so every cell is its own teaching task.

What differs between the two is the *layout* (objects, or cell colours), drawn from
``layout_seed``, and the features and true reward it implies; :meth:`LayoutGrid.redraw` draws a
fresh layout with the same settings (a *transfer* world).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from ..mdp import TabularMDP, Tensor
from .base import WorldBase

__all__ = ["ACTIONS", "LayoutGrid", "slip_successors", "check_grid_options"]

ACTIONS = ("stay", "up", "down", "left", "right")
_MOVES = np.array([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)])
_ARROWS = ".^v<>"


def check_grid_options(size: int, slip: float, gamma: float) -> None:
    """Raise ``ValueError`` naming the option for a bad grid size, slip or discount."""
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"size: expected a positive side length, got {size!r}")
    if not 0.0 <= float(slip) <= 1.0:
        raise ValueError(f"slip: expected a probability in [0, 1], got {slip}")
    if not 0.0 <= float(gamma) < 1.0:
        raise ValueError(f"gamma: expected a discount in [0, 1), got {gamma}")


def slip_successors(size: int, slip: float) -> tuple[np.ndarray, np.ndarray]:
    """``next_states (S, A, A)`` and ``next_probs (S, A, A)`` of the slippery grid (``S = size^2``).

    Successor ``k`` of ``(s, a)`` is where action ``k`` leads from ``s``; it is taken with
    probability ``(1 - slip) [k == a] + slip / A``.
    """
    rows, cols = np.divmod(np.arange(size * size), size)
    tgt = np.stack([rows, cols], -1)[:, None, :] + _MOVES[None]  # (S, A, 2)
    tgt = np.clip(tgt, 0, size - 1)  # off the grid: stay (clipping a single-axis move keeps the cell)
    moved = tgt[..., 0] * size + tgt[..., 1]  # (S, A)
    A = len(ACTIONS)
    next_states = np.broadcast_to(moved[:, None, :], (size * size, A, A)).copy()
    probs = np.full((A, A), slip / A) + (1.0 - slip) * np.eye(A)
    return next_states, np.broadcast_to(probs, next_states.shape).copy()


@dataclass
class LayoutGrid(WorldBase):
    """A benchmark grid world: an MDP built from a seeded layout, with a known true reward.

    Attributes:
        mdp: the :class:`~torch_aitl.mdp.TabularMDP` (sparse form, ``S = size^2``, ``A = 5``).
        feature_names: ``d`` names.
        reward: ``(S,)`` the true reward (not linear in the features: ``true_weights`` is ``None``).
        grid_shape: ``(size, size)``; state ``r * size + c`` is cell ``(r, c)``.
        layout_seed: the seed the layout was drawn from.
        options: the builder's keyword arguments (what :meth:`redraw` rebuilds with).
        layout: the drawn layout's arrays (ObjectWorld: ``cells (M, 2)``, ``inner (M,)``,
            ``outer (M,)``; BinaryWorld: ``blue (n, n)``).
        action_names: :data:`ACTIONS`.
    """

    mdp: TabularMDP
    feature_names: tuple[str, ...]
    reward: Tensor
    grid_shape: tuple[int, int]
    layout_seed: int
    options: dict[str, Any] = field(default_factory=dict)
    layout: dict[str, np.ndarray] = field(default_factory=dict)
    action_names: tuple[str, ...] = ACTIONS
    true_weights: Tensor | None = None
    _builder: Callable[..., "LayoutGrid"] | None = field(default=None, repr=False)

    @property
    def num_tasks(self) -> int:
        return self.mdp.num_states

    def task_starts(self, tasks) -> Tensor:
        """Task ``k`` is the cell ``k``: ``(K, 1)`` long."""
        idx = torch.as_tensor(list(tasks), dtype=torch.long, device=self.mdp.device).reshape(-1, 1)
        bad = (idx < 0) | (idx >= self.num_tasks)
        if bool(bad.any()):
            raise ValueError(f"unknown task {int(idx[bad][0])}; expected 0..{self.num_tasks - 1}")
        return idx

    def task_of(self, states: Tensor) -> Tensor:
        return states

    def default_probes(self):
        return (), {}

    def true_reward(self) -> Tensor:
        """``(S,)`` the benchmark's reward."""
        return self.reward

    def redraw(self, layout_seed: int) -> "LayoutGrid":
        """The same world with a fresh layout (a transfer world): the builder called with ``layout_seed``."""
        return self._builder(layout_seed=layout_seed, dtype=self.mdp.dtype, device=self.mdp.device, **self.options)

    def render(self, policy: Tensor | None = None) -> str:
        """The true reward as ``+ - .`` per cell, or with ``policy (S, A)`` its greedy actions."""
        n = self.grid_shape[1]
        if policy is None:
            r = self.reward.cpu().numpy()
            cells = np.where(r > 0, "+", np.where(r < 0, "-", "."))
        else:
            cells = np.array(list(_ARROWS))[policy.argmax(-1).cpu().numpy()]
        return "\n".join("".join(row) for row in cells.reshape(-1, n))


def grid_mdp(size: int, slip: float, gamma: float, phi: np.ndarray, *, dtype, device) -> TabularMDP:
    """The slippery grid's MDP with features ``phi (S, d)``, uniform start, nothing terminal."""
    next_states, next_probs = slip_successors(size, slip)
    dtype = torch.float64 if dtype is None else dtype
    S = size * size
    return TabularMDP(
        None, torch.as_tensor(phi, dtype=dtype, device=device), gamma,
        torch.full((S,), 1.0 / S, dtype=dtype, device=device),
        next_states=torch.as_tensor(next_states, device=device),
        next_probs=torch.as_tensor(next_probs, dtype=dtype, device=device),
    )
