"""The learner's default step size, scaled to the MDP (``learner.eta=auto``).

Sequential MCE-IRL steps ``lambda <- lambda - eta (mu^{pi_t, s} - mu^xi)`` and the assistive
teacher minimises objective (6), ``eta^2 ||mu^{pi_t, s} - mu^xi||^2 - 2 eta <lambda_t - lambda*,
mu^{pi_t, s} - mu^xi>``. Both scale with the feature expectations' size: the first term is
quadratic in ``||mu||``, the second linear, so a step that suits one MDP overshoots on another
whose ``||mu||`` is larger (every candidate of the teacher then makes (6) positive). The paper's
theory bounds ``||mu^{pi, s}||`` by ``max_s ||phi(s)|| / (1 - gamma)``; the bound used here is the
tighter one the MDP itself gives, ``B = max_s max_pi E[sum_t gamma^t ||phi(s_t)||]`` (terminal
states contribute nothing, so an MDP whose episodes end soon has a small ``B``), and

    eta = ETA_REF * (B_REF / B)^2, rounded to two significant figures,

with ``ETA_REF = 0.5`` and ``B_REF`` the bound of the paper's car world, so the car world keeps
the paper's 0.5 exactly. ``B <= max ||phi|| / (1 - gamma)``, so ``eta`` is at least
``0.5 B_REF^2 (1 - gamma)^2 / max ||phi||^2``: the scaling the theory gives.
"""

from __future__ import annotations

import math

import torch

from .mdp import TabularMDP

__all__ = ["ETA_REF", "B_REF", "feature_bound", "default_eta"]

#: The paper's step size on its car world.
ETA_REF = 0.5
#: :func:`feature_bound` of the paper's car world (``env=car`` at its defaults: 10 rows, gamma 0.99,
#: max ||phi|| = sqrt(3)); tests/test_step_size.py computes it from the built world.
B_REF = 16.5615104
#: Value-iteration sweeps at most (the bound converges as ``gamma^k``; 1e-6 needs about 1400 at 0.99).
MAX_SWEEPS = 20000


def feature_bound(mdp: TabularMDP, horizon: int | None = None, tol: float = 1e-6) -> float:
    """``max_s max_pi E[sum_t gamma^t ||phi(s_t)||_2]`` from ``s_0 = s`` (over ``horizon`` steps when
    given, the finite-horizon model's; else discounted until terminal states), a bound on
    ``||mu^{pi, s}||_2`` for every policy: value iteration with the reward ``||phi(s)||`` (float64)."""
    mdp64 = mdp.to(dtype=torch.float64)
    r = mdp64.features_masked.norm(dim=-1)  # (S,)
    v = torch.zeros_like(r)
    gamma = float(mdp64.gamma)
    sweeps = horizon if horizon is not None else MAX_SWEEPS
    for _ in range(sweeps):
        new = r + gamma * mdp64.nonterminal * mdp64.expect_next(v).amax(-1)  # (S,)
        done = horizon is None and float((new - v).abs().max()) <= tol * max(float(new.abs().max()), 1e-300)
        v = new
        if done:
            break
    return float(v.max())


def default_eta(mdp: TabularMDP, horizon: int | None = None) -> float:
    """``ETA_REF * (B_REF / B)^2`` (two significant figures) for ``B = feature_bound(mdp, horizon)``;
    ``ETA_REF`` when ``B`` is 0 (no features: any step is as good)."""
    b = feature_bound(mdp, horizon)
    if not b > 0 or not math.isfinite(b):
        return ETA_REF
    eta = ETA_REF * (B_REF / b) ** 2
    return float(f"{eta:.2g}")
