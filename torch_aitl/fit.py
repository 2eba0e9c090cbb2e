"""Fit a reward to demonstrations: batch maximum-causal-entropy IRL (the paper's eq. 1), and its outputs.

:func:`fit_reward` maximises, over the parameters ``theta`` of a reward ``r_theta``, the MCE-IRL
objective of ``N`` demonstrations ``xi_i`` starting in ``s_0^i``::

    J(theta) = <r_theta, rho^D> - sum_s p0^D(s) V_soft^{r_theta}(s) - (l2 / 2) ||theta||^2

with ``rho^D`` the demonstrations' mean discounted occupancy (of states ``(S,)`` for a state
reward, of state-action pairs ``(S, A)`` for a state-action reward) and ``p0^D`` their empirical
start distribution. Without the regulariser this is the mean causal log-likelihood
``(1/N) sum_i sum_tau gamma^tau log pi(a_tau | s_tau)`` exactly when transitions are
deterministic and trajectories end in terminal states (the sum telescopes), and in expectation
otherwise; it is concave in ``r``, and its gradient is the occupancy gap
``d J / d r = rho^D - rho^{pi_theta, p0^D}``. For a linear reward ``r = Phi w`` that is the
feature-expectation gap ``mu^D - mu^{pi_w} - l2 w``, so at the optimum (``l2 = 0``) the fitted
policy's feature expectations from the demonstrations' start states equal the demonstrations'
empirical feature counts: the MCE optimality condition (with ``l2 > 0``: ``mu^D - mu^pi = l2 w``).
The gradient is autograd through :func:`~torch_aitl.planning.soft_value_iteration`'s implicit
backward (one adjoint solve per evaluation); the optimiser is batch MCE-IRL's own loop,
:func:`torch_aitl.learners.maximise`.

Rewards (``reward=``):

* ``"linear"`` (default): ``r(s) = <w, phi(s)>`` on the MDP's state features; with
  ``state_action=True``, ``r(s, a) = <w, psi(s, a)>`` on given ``features (S, A, d)``, or on
  one-hot ``(s, a)`` indicators (``d = S A``: a free table) when none are given.
* ``"mlp"``, a mapping with ``_target_`` or an ``nn.Module``: a reward network on the state
  features (:mod:`torch_aitl.rewards`), state rewards only.

Demonstrations should be long enough that what a truncated trajectory leaves out,
``gamma^H / (1 - gamma)`` per unit of feature, is below the accuracy wanted: the model's
feature expectations are infinite-horizon.

:class:`FitOptions` holds :func:`fit_reward`'s defaults (it is also the ``fit`` section of the
command line, ``aitl-fit``: :mod:`torch_aitl.app.fit`, which writes a fit's outputs;
docs/own-mdp-cli.md has every key).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from .checks import boolean, integer, number, one_of, opt, optional, string
from .config import FIT_OPTIMIZERS, NeuralRewardConfig
from .demonstrations import Demonstrations
from .evaluation import finite_horizon_occupancy, occupancy_from
from .learners import DIVERGED_NORM, STOPS, maximise
from .likelihood import causal_log_likelihood
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration

__all__ = ["STOPS", "ADVICE", "DIVERGED", "HISTORY_COLUMNS", "FitOptions", "FitResult", "check_demonstrations", "demo_occupancy", "fit_reward"]

#: What to try when a fit stops unconverged (the warning, ``summary.json``).
ADVICE = "try l2 > 0 (fit.l2), more iterations (fit.max_iter) or a looser tol (fit.tol)"


def _horizon_option(key, v):
    """``fit.horizon``: ``None``, a positive number of steps, ``"finite"`` or ``"infinite"``."""
    if v is None or v in ("finite", "infinite"):
        return v
    return integer(1, what="a positive number of steps, finite, infinite or null")(key, v)


@dataclass
class FitOptions:
    """The ``fit`` section: how :func:`fit_reward` fits (its keyword defaults are these fields' defaults)."""

    state_action: bool = opt(False, boolean, "fit r(s, a) (linear rewards only)")
    features: str | None = opt(None, optional(string), "an (S, A, d) .npy of state-action features for "
                               "state_action=true; null: one-hot (s, a), a free table")
    optimizer: str = opt("lbfgs", one_of(FIT_OPTIMIZERS),
                         "lbfgs (strong-Wolfe line search, to convergence) | adam | sgd (steps of size lr)")
    l2: float = opt(0.0, number(0, what="a finite number >= 0"), "weight of (l2 / 2) ||theta||^2")
    tol: float = opt(1e-7, number(0, lo_open=True, what="a positive finite tolerance"),
                     "stop when ||dJ/dtheta||_2 <= tol (= ||mu^D - mu^pi|| for a linear reward, l2 = 0)")
    max_iter: int = opt(500, integer(1), "optimiser iterations at most")
    lr: float = opt(0.05, number(0, lo_open=True, what="a positive finite step size"), "the step size of adam and sgd")
    horizon: int | str | None = opt(None, _horizon_option,
                                    "null: the world's own finite horizon if it has one (seals), else infinite; "
                                    "H: the H-step model; finite: the world's horizon (env.horizon); infinite")
    strict: bool = opt(False, boolean, "the command line exits 1 when the fit stops unconverged")


_MLP = {"_target_": "torch_aitl.rewards.MLPReward"}
#: Parameter norm at which a fit is taken to diverge (the optimum lies at infinity) and stops.
DIVERGED = DIVERGED_NORM
#: The columns of :attr:`FitResult.history`, in order.
HISTORY_COLUMNS = ("iteration", "objective", "log_likelihood", "mu_gap", "grad_norm")


@dataclass
class FitResult:
    """What :func:`fit_reward` returns.

    Attributes:
        params: ``(P,)`` the fitted parameters (``P = d`` for a linear reward).
        weights: ``(d,)`` the linear reward's weights, ``None`` for a network.
        reward: ``(S,)``, or ``(S, A)`` when ``state_action``: the fitted reward (0 at terminal states).
        policy: ``(S, A)`` its soft-optimal policy (``(H, S, A)``, time-indexed, with ``horizon=H``).
        state_action: whether ``reward`` is a state-action reward.
        mu_demo: ``(d,)`` the demonstrations' mean discounted feature counts (in the reward's
            features: ``psi`` for a state-action linear reward, ``phi`` otherwise).
        mu_fit: ``(d,)`` the fitted policy's feature expectations from the demonstrations' start
            distribution, in the same features.
        history: one row per iteration (``iteration`` 0 is the initial point): ``objective``
            ``J``, ``log_likelihood`` (the demonstrations' mean causal log-likelihood under the
            current policy), ``mu_gap`` ``||mu^D - mu^pi||`` and ``grad_norm`` ``||dJ/dtheta||``.
        converged: whether ``grad_norm <= tol`` was reached (False always comes with a
            ``RuntimeWarning``: the parameters' norm passed :data:`DIVERGED`, the unregularised
            optimum being at infinity, or the budget ran out, or the line search stalled).
        iterations: optimiser iterations run.
        stopped: why the fit stopped, one of :data:`STOPS`.
        options: the settings of the fit (reward, optimizer, l2, tol, max_iter, lr, seed).
        seconds: wall-clock time of the fit.
    """

    params: Tensor
    weights: Tensor | None
    reward: Tensor
    policy: Tensor
    state_action: bool
    mu_demo: Tensor
    mu_fit: Tensor
    history: list[dict[str, float]]
    converged: bool
    iterations: int
    options: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    stopped: str = "converged"

    @property
    def final(self) -> dict[str, float]:
        """The last row of :attr:`history`."""
        return self.history[-1]


# --------------------------------------------------------------------------- demonstrations


def check_demonstrations(mdp: TabularMDP, demos: Demonstrations) -> None:
    """Raise ``ValueError`` unless every step of ``demos`` is possible in ``mdp``.

    Checks the indices, that no action is taken in a terminal state, and that every observed
    transition ``(s_t, a_t, s_{t+1})`` has positive probability: demonstrations recorded in
    another MDP fail here with the first offending trajectory and step named.
    """
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos: expected torch_aitl.demonstrations.Demonstrations, got {type(demos).__name__}")
    if len(demos) == 0:
        raise ValueError("demos: no trajectories")
    demos.check(mdp)
    mask = demos.mask  # (N, H)
    if not bool(mask.any()):
        raise ValueError("demos: every trajectory has length 0 (no state-action pair to fit)")
    s, a = demos.states[:, :-1].clamp_min(0), demos.actions.clamp_min(0)
    nxt = demos.states[:, 1:]
    if bool(((nxt < 0) | (nxt >= mdp.num_states))[mask].any()):
        raise ValueError(f"demos: a next state lies outside [0, {mdp.num_states}) (demonstrations for another MDP?)")
    nxt = nxt.clamp(0, mdp.num_states - 1)

    def first(bad: Tensor) -> tuple[int, int]:
        i, t = torch.nonzero(bad)[0].tolist()
        return i, t

    acting_in_terminal = mdp.terminal[s] & mask
    if bool(acting_in_terminal.any()):
        i, t = first(acting_in_terminal)
        raise ValueError(
            f"demos: trajectory {i} acts at step {t} in state {int(s[i, t])}, which is terminal in this MDP "
            "(demonstrations for another MDP?)"
        )
    if mdp.is_sparse:
        prob = ((mdp.next_states[s, a] == nxt.unsqueeze(-1)) * mdp.next_probs[s, a]).sum(-1)
    else:
        prob = mdp.transitions[s, a, nxt]
    impossible = (prob <= 0) & mask
    if bool(impossible.any()):
        i, t = first(impossible)
        raise ValueError(
            f"demos: trajectory {i} step {t} goes from state {int(s[i, t])} with action {int(a[i, t])} to state "
            f"{int(nxt[i, t])}, which has probability 0 in this MDP (demonstrations for another MDP?)"
        )


def demo_occupancy(mdp: TabularMDP, demos: Demonstrations, *, state_action: bool = False) -> Tensor:
    """The demonstrations' mean discounted occupancy, terminal states counting 0.

    ``rho^D(s) = (1/N) sum_i sum_{tau < L_i} gamma^tau 1[s_tau = s]`` ``(S,)``; with
    ``state_action=True`` ``rho^D(s, a)`` ``(S, A)`` counts the pairs ``(s_tau, a_tau)``.
    """
    S, A = mdp.num_states, mdp.num_actions
    N, H = demos.actions.shape
    disc = mdp.gamma ** torch.arange(H, dtype=mdp.dtype, device=mdp.device)
    w = (disc * demos.mask.to(mdp.dtype)).reshape(-1) / N  # (N H,)
    s = demos.states[:, :-1].clamp_min(0).reshape(-1)
    if state_action:
        idx = s * A + demos.actions.clamp_min(0).reshape(-1)
        rho = torch.zeros(S * A, dtype=mdp.dtype, device=mdp.device).index_add_(0, idx, w).reshape(S, A)
        return rho * mdp.nonterminal[:, None]
    return torch.zeros(S, dtype=mdp.dtype, device=mdp.device).index_add_(0, s, w) * mdp.nonterminal


def _start_distribution(mdp: TabularMDP, demos: Demonstrations) -> Tensor:
    """``(S,)`` the empirical distribution of the demonstrations' start states."""
    s0 = demos.start_states
    return torch.bincount(s0, minlength=mdp.num_states).to(mdp.dtype) / s0.shape[0]


# --------------------------------------------------------------------------------- rewards


class _Parametrisation:
    """``theta (P,) -> r (S,)`` or ``(S, A)``, and the features ``(S, [A,] d)`` its gap is measured in."""

    def __init__(self, mdp: TabularMDP, reward: Any, state_action: bool, features: Any, seed: int) -> None:
        S, A = mdp.num_states, mdp.num_actions
        self.state_action, self.linear, self.onehot = state_action, False, False
        self.module_fn = None
        if isinstance(reward, str) and reward == "linear":
            self.linear = True
            if not state_action:
                if features is not None:
                    raise ValueError("features: only for state_action=True (a state reward uses the MDP's own features)")
                self.features = mdp.features_masked  # (S, d)
            elif features is None:
                self.onehot = True  # psi(s, a) = e_{(s, a)}: r is the table w.reshape(S, A), never built as (S, A, SA)
                self.features = None
            else:
                psi = features if isinstance(features, Tensor) else torch.as_tensor(features, device=mdp.device)
                if psi.dim() != 3 or psi.shape[:2] != (S, A):
                    raise ValueError(f"features: expected (S, A, d) = ({S}, {A}, d) state-action features, got {tuple(psi.shape)}")
                psi = psi.to(dtype=mdp.dtype, device=mdp.device)
                if not torch.isfinite(psi).all():
                    raise ValueError("features: contains NaN or inf")
                self.features = psi * mdp.nonterminal[:, None, None]
            d = S * A if self.onehot else self.features.shape[-1]
            self.theta0 = torch.zeros(d, dtype=mdp.dtype, device=mdp.device)
            return
        if state_action:
            raise ValueError("reward: a reward network gives state rewards; use reward='linear' with state_action=True")
        if features is not None:
            raise ValueError("features: only for a linear state-action reward")
        spec = _MLP if isinstance(reward, str) and reward == "mlp" else reward
        if isinstance(spec, str):
            raise ValueError(f"reward: unknown {spec!r}; expected 'linear', 'mlp', a mapping with _target_ or an nn.Module")
        if not isinstance(spec, (nn.Module, Mapping)) and not hasattr(spec, "items"):
            raise TypeError(f"reward: expected 'linear', 'mlp', a mapping with _target_ or an nn.Module, got {type(spec).__name__}")
        from .rewards import FunctionalReward, make_reward_model

        module = make_reward_model(spec, mdp.num_features, seed=seed, dtype=mdp.dtype, device=mdp.device)
        self.module_fn = FunctionalReward(module, mdp)
        self.features = mdp.features_masked
        self.theta0 = self.module_fn.theta0.clone()

    def __call__(self, theta: Tensor, mdp: TabularMDP) -> Tensor:
        if self.module_fn is not None:
            return self.module_fn(theta)
        if self.onehot:
            return theta.reshape(mdp.num_states, mdp.num_actions) * mdp.nonterminal[:, None]
        return self.features @ theta

    def contract(self, occupancy: Tensor) -> Tensor:
        """``(d,)``: an occupancy ``(S,)`` or ``(S, A)`` seen through the features (``rho @ phi``)."""
        if self.onehot:
            return occupancy.reshape(-1)
        if self.state_action:
            return torch.einsum("sa,sad->d", occupancy, self.features)
        return occupancy @ self.features


# ------------------------------------------------------------------------------------ fit


def fit_reward(
    mdp: TabularMDP,
    demos: Demonstrations,
    *,
    reward: Any = "linear",
    state_action: bool = FitOptions.state_action,
    features: Any = None,
    optimizer: str = FitOptions.optimizer,
    l2: float = FitOptions.l2,
    tol: float = FitOptions.tol,
    max_iter: int = FitOptions.max_iter,
    lr: float = FitOptions.lr,
    seed: int = NeuralRewardConfig.init_seed,
    callback: Callable[[dict[str, float]], Any] | None = None,
    horizon: int | None = None,
) -> FitResult:
    """Batch MCE-IRL: the reward that maximises the demonstrations' objective ``J`` (module docstring).

    Args:
        mdp: the MDP the demonstrations were recorded in.
        demos: ``N`` trajectories (:class:`~torch_aitl.demonstrations.Demonstrations`).
        reward: ``"linear"``, ``"mlp"``, a mapping with ``_target_`` (a module class, built with
            ``num_features=d``), or an ``nn.Module`` mapping ``(S, d)`` features to ``(S,)``.
        state_action: fit a state-action reward ``r(s, a)`` (linear only).
        features: ``(S, A, d)`` state-action features for ``state_action=True`` (default: one-hot
            ``(s, a)``, ``d = S A``).
        optimizer: one of :data:`~torch_aitl.config.FIT_OPTIMIZERS`: ``"lbfgs"`` (strong-Wolfe line
            search, to convergence), ``"adam"`` or ``"sgd"`` (steps of size ``lr``).
        l2: weight of the regulariser ``(l2 / 2) ||theta||^2`` (>= 0).
        tol: stop when ``||dJ/dtheta||_2 <= tol``. For a linear reward with ``l2 = 0`` this
            gradient is ``mu^D - mu^pi``: at convergence the fitted policy's feature expectations
            match the demonstrations' feature counts to ``tol`` in the 2-norm. Far below ``1e-8``
            the objective's changes are round-off and the line search stalls (``converged`` is
            then False).
        max_iter: optimiser iterations at most.
        lr: the step size of Adam and SGD (L-BFGS takes unit steps scaled by its line search).
        seed: initialisation of a reward network (a linear reward starts at 0).
        callback: called with each :attr:`FitResult.history` row; returning ``True`` stops the fit.
        horizon: ``None`` (default) for the infinite-horizon model, or ``H`` for the finite-horizon
            one: time-indexed soft VI over ``H`` steps, ``V_0`` in ``J`` and the ``H``-step
            occupancies (demonstrations of at most ``H`` steps; any ``gamma`` in ``[0, 1]``, so
            imitation's undiscounted set-up is ``mdp.gamma = 1``). The policy is then ``(H, S, A)``.

    Warns:
        RuntimeWarning: whenever the fit stops unconverged (``converged`` False): the parameters
            diverge, the budget ``max_iter`` ran out, the line search stalled or the callback
            stopped it; the message names the last gradient norm and what to try.

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError / TypeError: naming the argument, for demonstrations that do not fit the MDP
            (:func:`check_demonstrations`), wrong feature shapes, unknown rewards or optimisers,
            a negative ``l2``, a non-positive ``tol`` or ``max_iter``.
    """
    if not isinstance(mdp, TabularMDP):
        raise TypeError(f"mdp: expected a TabularMDP, got {type(mdp).__name__}")
    if optimizer not in FIT_OPTIMIZERS:
        raise ValueError(f"optimizer: unknown {optimizer!r}; expected one of {FIT_OPTIMIZERS}")
    if not (isinstance(l2, (int, float)) and math.isfinite(l2) and l2 >= 0):
        raise ValueError(f"l2: expected a finite number >= 0, got {l2!r}")
    if not tol > 0:
        raise ValueError(f"tol: expected > 0, got {tol!r}")
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter: expected a positive integer, got {max_iter!r}")
    if optimizer != "lbfgs" and not lr > 0:
        raise ValueError(f"lr: expected a positive step size, got {lr!r}")
    check_demonstrations(mdp, demos)
    if horizon is not None:
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: expected a positive number of steps (or None for infinite), got {horizon!r}")
        horizon = int(horizon)
        if int(demos.lengths.max()) > horizon:
            raise ValueError(f"demos: a trajectory has {int(demos.lengths.max())} steps, more than horizon={horizon}; "
                             "expected demonstrations of at most the horizon")
        demos = demos if demos.horizon <= horizon else Demonstrations(
            demos.states[:, :horizon + 1], demos.actions[:, :horizon], demos.lengths)
    elif mdp.gamma == 1.0:
        mdp.check_proper("fit_reward at gamma = 1 without a horizon")
    start = time.perf_counter()
    param = _Parametrisation(mdp, reward, bool(state_action), features, int(seed))
    rho_demo = demo_occupancy(mdp, demos, state_action=param.state_action)
    p0 = _start_distribution(mdp, demos)
    mu_demo = param.contract(rho_demo)

    def evaluate(theta: Tensor) -> tuple[Tensor, Tensor, dict[str, float]]:
        """Minus ``J`` at ``theta``, its gradient, and the history row's numbers."""
        theta = theta.requires_grad_()
        r = param(theta, mdp)
        r.retain_grad()
        sol = soft_value_iteration(mdp, r, state_action=param.state_action, horizon=horizon)
        V0 = sol.V if horizon is None else sol.V[0]
        objective = (r * rho_demo).sum() - V0 @ p0 - 0.5 * l2 * (theta * theta).sum()
        (-objective).backward()
        # d(-J)/dr = rho^pi - rho^D: the occupancy gap, seen through the features, is -(mu^D - mu^pi).
        gap = param.contract(r.grad)
        with torch.no_grad():
            ll = causal_log_likelihood(sol.log_policy, demos, mdp.gamma, horizon=horizon).mean()
        row = {"objective": float(objective.detach()), "log_likelihood": float(ll), "mu_gap": float(gap.norm()),
               "grad_norm": float(theta.grad.norm())}
        return -objective.detach(), theta.grad, row

    fit = maximise(evaluate, param.theta0, optimizer=optimizer, lr=1.0 if optimizer == "lbfgs" else lr, tol=tol,
                   max_iter=int(max_iter), callback=callback)
    history, converged, iterations = fit.history, fit.converged, fit.iterations
    if fit.stopped == "diverged":
        warnings.warn(
            f"fit_reward: the parameters grow without bound (norm {float(fit.params.norm()):.3g} after {iterations} "
            "iterations): no reward of this form matches the demonstrations' counts exactly (sampled occupancies "
            "rarely are any policy's, e.g. with one-hot features on a stochastic MDP); pass l2 > 0", RuntimeWarning,
            stacklevel=2)
    elif not converged:
        warnings.warn(
            f"fit_reward: did not converge: {fit.why} with the gradient norm at {history[-1]['grad_norm']:.3g} > "
            f"tol={tol:g} after {iterations} iterations; {ADVICE}", RuntimeWarning, stacklevel=2)
    theta = fit.params
    with torch.no_grad():
        theta_hat = theta.detach()
        r_hat = param(theta_hat, mdp).detach()
        sol = soft_value_iteration(mdp, r_hat, state_action=param.state_action, horizon=horizon)
        policy = sol.policy
        if horizon is None:
            rho_s = occupancy_from(mdp, policy, p0)
            rho_fit = rho_s.unsqueeze(-1) * policy if param.state_action else rho_s
        else:  # sum_t gamma^t D_t(s) [pi_t(a|s)]
            D = finite_horizon_occupancy(mdp, policy, p0)[:-1] * mdp.nonterminal  # (H, S)
            D = D * (mdp.gamma ** torch.arange(horizon, dtype=D.dtype, device=D.device)).unsqueeze(-1)
            rho_fit = (D.unsqueeze(-1) * policy).sum(0) if param.state_action else D.sum(0)
        mu_fit = param.contract(rho_fit)
    options = {"reward": reward if isinstance(reward, str) else type(reward).__name__ if isinstance(reward, nn.Module)
               else dict(reward.items()), "state_action": param.state_action, "optimizer": optimizer, "l2": float(l2),
               "tol": float(tol), "max_iter": int(max_iter), "lr": float(lr), "seed": int(seed), "horizon": horizon}
    return FitResult(
        params=theta_hat, weights=theta_hat if param.linear else None, reward=r_hat, policy=policy,
        state_action=param.state_action, mu_demo=mu_demo, mu_fit=mu_fit, history=history, converged=converged,
        iterations=iterations, options=options, seconds=time.perf_counter() - start, stopped=fit.stopped,
    )
