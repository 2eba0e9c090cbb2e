"""The world interface: what the teaching experiment needs from an environment.

A world is an MDP (:class:`~torch_aitl.mdp.TabularMDP`, whose features are the learner's
``phi``), a set of *tasks* (groups of start states, the teacher's curriculum units) and the
expert's true reward. :class:`World` is the protocol; :class:`WorldBase` gives every member that
can have a sensible default one, so a new world implements ``mdp``, ``feature_names``,
``num_tasks``, ``task_starts``, ``true_weights`` and ``true_reward`` and is ready to teach in.
"""

from __future__ import annotations

import math
from typing import Mapping, Protocol, Sequence, runtime_checkable

import torch

from ..mdp import TabularMDP, Tensor

__all__ = ["World", "WorldBase"]


@runtime_checkable
class World(Protocol):
    """What the experiment reads from a world.

    Attributes:
        mdp: the MDP, ``S`` states, ``A`` actions, ``d`` features.
        feature_names: ``d`` names, one per feature column (metrics name feature gaps by them).
        num_tasks: number of tasks, indexed ``0..num_tasks - 1``.
        true_weights: ``(d,)`` when the expert's reward is linear in the features
            (``true_reward() == true_weights @ phi``), else ``None`` (a linear learner is then
            taught the best linear fit to the expert).
        horizon: length of every demonstration the teachers sample.
    """

    mdp: TabularMDP
    feature_names: tuple[str, ...]
    num_tasks: int
    true_weights: Tensor | None
    horizon: int

    def task_starts(self, tasks: Sequence[int]) -> Tensor:
        """Long tensor of every start state of ``tasks``; ``.reshape(-1)`` lists them task by task."""

    def true_reward(self) -> Tensor:
        """``(S,)`` the environment's true reward, or ``(S, A)`` for one paid on state-action pairs:
        what the expert is (soft-)optimal for and what values and ``value_gap`` are measured in
        (0 at terminal states)."""

    def task_of(self, states: Tensor) -> Tensor:
        """``(...,)`` the task of each start state in ``states (...,)`` (``-1`` for any other state)."""

    def default_probes(self) -> tuple[tuple[int, ...], Mapping[str, int]]:
        """``(mu_tasks, feature_gaps)`` the metrics follow when the config leaves them null."""

    def render(self, policy: Tensor | None = None) -> str:
        """Text picture of the world (with ``policy (S, A)``: what it does)."""


class WorldBase:
    """Defaults for the members of :class:`World` that do not depend on the world's structure.

    ``finite_horizon``: ``H`` for a world whose own model is finite-horizon (fits and learners
    then default to the ``H``-step model), ``None`` (the default) for an infinite-horizon one.
    """

    finite_horizon: int | None = None

    @property
    def horizon(self) -> int:
        """Length of sampled demonstrations: the steps after which ``gamma^t < 1e-6``, so the
        truncated tail changes a discounted feature count by less than 1e-6 of its scale. Worlds
        whose episodes have a fixed length (the car world: ``rows``) override it."""
        g = float(self.mdp.gamma)
        return max(1, int(math.ceil(math.log(1e-6) / math.log(g)))) if 0 < g < 1 else 1

    def task_of(self, states: Tensor) -> Tensor:
        starts = [self.task_starts([k]).reshape(-1) for k in range(self.num_tasks)]
        table = torch.full((self.mdp.num_states,), -1, dtype=torch.long, device=self.mdp.device)
        for k, s in enumerate(starts):
            table[s] = k
        return table[states]

    def default_probes(self) -> tuple[tuple[int, ...], Mapping[str, int]]:
        return tuple(range(min(self.num_tasks, 8))), {}

    def render(self, policy: Tensor | None = None) -> str:
        mdp = self.mdp
        text = f"{type(self).__name__}: {mdp.num_states} states, {mdp.num_actions} actions, features {list(self.feature_names)}"
        if policy is not None:
            text += "\ngreedy actions: " + " ".join(str(int(a)) for a in policy.argmax(-1).tolist())
        return text
