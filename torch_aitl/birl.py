"""Bayesian IRL (Ramachandran and Amir, IJCAI 2007): the MAP linear reward of ``(s, a)`` pairs, batched over runs.

The demonstrator is Boltzmann-rational in the action values ``Q(s, a; w)`` of the linear reward
``R(s) = <w, phi(s)>``, with rationality ``alpha``::

    P(a | s, w) = exp(alpha Q(s, a; w)) / sum_b exp(alpha Q(s, b; w))

and the demonstrations are weighed as the ``(s, a)`` pairs they contain, whatever their length
(a one-step demonstration is one pair; no feature-matching target that assumes trajectories run
to their end). ``Q`` is the optimal ``Q*`` of value iteration (``q="hard"``, the paper's) or soft
value iteration's ``Q`` (``q="soft"``). The prior is uniform on the ball ``||w||_2 <= radius``
(a uniform prior on a bounded box of rewards, the paper's, made rotation-free), so the MAP is the
likelihood's maximum on the ball: found by gradient ascent from several starts
(:func:`fit_birl`; the paper samples the posterior by MCMC instead).

The gradient (:func:`log_likelihood_and_gradient`): ``dQ(s, a) / dw = mu_{s,a}``, the Q-feature
expectations ``phi(s) + gamma E_{s'} mu^pi(s')`` of the policy ``pi`` whose values ``Q`` are
(:func:`q_feature_expectations`; ``Q = mu_{s,a} . w`` exactly, for the hard-optimal policy and,
by the soft Bellman equation's implicit gradient, for the soft one), so::

    d log P(a | s, w) / dw = alpha (mu_{s,a} - sum_b P(b | s, w) mu_{s,b})

Exact for ``q="soft"``; for ``q="hard"`` ``Q*`` is piecewise linear and convex in ``w`` and this is
its gradient wherever the optimal actions are unique (at ties, with ``pi`` uniform over them, an
element of the subdifferential).

Demonstrations enter as a count table ``C (..., S, A)`` (:func:`pair_counts`), so runs with
different teaching sets are one batch: ``lam (R, d)`` against ``C (R, S, A)``.
"""

from __future__ import annotations

import torch

from .demonstrations import Demonstrations
from .evaluation import feature_expectations
from .learners import project_ball
from .mdp import TabularMDP, Tensor
from .planning import soft_value_iteration, value_iteration

__all__ = ["Q_KINDS", "ALPHA", "RADIUS", "ITERS", "INNER", "RESTARTS", "CANDIDATES", "STEP", "pair_counts", "q_feature_expectations",
           "hard_policy_iteration", "q_values",
           "log_likelihood_and_gradient", "fit_birl", "fit_birl_reward"]

#: ``q=`` options: the optimal action values (the paper's) or the soft ones.
Q_KINDS = ("hard", "soft")
#: Defaults, in one place: Brown and Niekum's evaluation of SCOT uses alpha = 100 and rewards in [-1, 1].
ALPHA = 100.0
RADIUS = 1.0
SWEEPS = 100  # value-iteration sweeps before policy iteration, from the last step's values
TIE_TOL = 1e-9  # relative tolerance of optimal-action ties, value_iteration's
ITERS = 20  # outer steps of fit_birl (an MDP solve each)
INNER = 100  # its steps on the fixed-policy surrogate per outer step
RESTARTS = 8  # its starting points
CANDIDATES = 512  # the random directions they are the most likely of (128 missed the MAP on 1 of the 20 SCOT paper grids)
STEP = 0.3  # the first surrogate step, relative to the radius (the last is 1/30 of it)


def pair_counts(mdp: TabularMDP, demos: Demonstrations, *, unique: bool = False) -> Tensor:
    """``(S, A)``: how often each ``(s, a)`` occurs in ``demos`` (every step of every trajectory).

    ``unique``: count each pair once (Brown and Niekum's evaluation removes duplicates).
    Pairs at terminal states carry no information (every action has value 0) and are not counted.
    """
    demos.check(mdp)
    S, A = mdp.num_states, mdp.num_actions
    m = demos.mask
    idx = demos.states[:, :-1][m] * A + demos.actions[m]
    C = torch.zeros(S * A, dtype=mdp.dtype, device=mdp.device).index_add_(
        0, idx, torch.ones(idx.shape, dtype=mdp.dtype, device=mdp.device)).reshape(S, A)
    if unique:
        C = (C > 0).to(mdp.dtype)
    return C * mdp.nonterminal[:, None]


def q_feature_expectations(mdp: TabularMDP, policy: Tensor) -> Tensor:
    """``mu_{s,a} = phi(s) + gamma sum_s' T(s'|s,a) mu^pi(s')``: feature expectations of ``a`` then ``pi``.

    Terminal states contribute nothing (masked features, value 0), so their rows are 0.

    Args:
        policy: ``(..., S, A)``.

    Returns:
        ``(..., S, A, d)``.
    """
    mu = feature_expectations(mdp, policy)  # (..., S, d)
    nxt = mdp.expect_next(mu.transpose(-1, -2)).movedim(-3, -1)  # (..., d, S, A) -> (..., S, A, d)
    return (mdp.features_masked[:, None, :] + mdp.gamma * nxt) * mdp.nonterminal[:, None, None]


def _check(mdp: TabularMDP, lam: Tensor, q: str, alpha: float) -> None:
    if not isinstance(lam, Tensor) or lam.dim() < 1 or lam.shape[-1] != mdp.num_features:
        shape = tuple(lam.shape) if isinstance(lam, Tensor) else type(lam).__name__
        raise ValueError(f"lam: expected a (..., d) tensor with d = {mdp.num_features}, got {shape}")
    if q not in Q_KINDS:
        raise ValueError(f"q: expected one of {Q_KINDS}, got {q!r}")
    if not (isinstance(alpha, (int, float)) and 0 < alpha < float("inf")):
        raise ValueError(f"alpha: expected a positive finite rationality, got {alpha!r}")


def _optimal_set_policy(Q: Tensor) -> Tensor:
    """``(..., S, A)``: uniform over the actions within ``TIE_TOL`` (relative) of the best (value_iteration's ties)."""
    scale = Q.abs().amax(-1, keepdim=True).clamp_min(1.0)
    best = Q >= Q.amax(-1, keepdim=True) - TIE_TOL * scale
    return best.to(Q.dtype) / best.sum(-1, keepdim=True)


def hard_policy_iteration(mdp: TabularMDP, lam: Tensor, V: Tensor | None = None, *, sweeps: int = SWEEPS,
                          max_iter: int = 100) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The optimal ``Q*`` of ``lam (..., d)``: value-iteration sweeps from ``V (..., S)`` (e.g. the last
    call's; default: value iteration to convergence), then policy iteration from their greedy
    policy, each evaluation exact (a linear solve), each improvement to the uniform policy over the
    greedy ties, until the policy is unchanged. A policy uniform over the argmax of its own ``Q``
    satisfies the Bellman optimality equation, so the fixed point is optimal; the sweeps (cheap)
    leave one or two evaluations (a solve each) for a ``lam`` near the last one.

    Returns:
        ``policy (..., S, A)``, ``Q (..., S, A)``, ``mu_sa (..., S, A, d)`` and ``V (..., S)``.
    """
    reward = lam @ mdp.features_masked.T  # (..., S)
    if V is None or V.shape != reward.shape:
        policy = value_iteration(mdp, reward).policy
    else:
        r_sa = (reward * mdp.nonterminal).unsqueeze(-1)
        for _ in range(int(sweeps)):
            V = (r_sa + mdp.gamma * mdp.expect_next(V)).amax(-1) * mdp.nonterminal
        policy = _optimal_set_policy(r_sa + mdp.gamma * mdp.expect_next(V))
    for _ in range(int(max_iter)):
        mu_sa = q_feature_expectations(mdp, policy)
        Q = torch.einsum("...sad,...d->...sa", mu_sa, lam)
        new = _optimal_set_policy(Q)
        if torch.equal(new, policy):
            break
        policy = new
    else:  # ties the tolerance flips back and forth: value iteration's answer
        policy = value_iteration(mdp, reward).policy
        mu_sa = q_feature_expectations(mdp, policy)
        Q = torch.einsum("...sad,...d->...sa", mu_sa, lam)
    return policy, Q, mu_sa, (policy * Q).sum(-1)


def q_values(mdp: TabularMDP, lam: Tensor, *, q: str = "hard", warm: Tensor | None = None
             ) -> tuple[Tensor, Tensor, Tensor]:
    """The action values of the linear rewards ``lam (..., d)`` and their gradients.

    ``warm``: values ``(..., S)`` to start from (the last call's third output, for a nearby ``lam``).

    Returns:
        ``Q (..., S, A)`` (0 at terminal states), ``mu_sa (..., S, A, d)`` with ``Q = mu_sa . lam``
        (``dQ / dlam``; see the module docstring) and the values ``V (..., S)`` (the optimal ones,
        or the soft ones), the next call's ``warm``. Constants (no autograd graph).
    """
    _check(mdp, lam, q, 1.0)
    lam = lam.detach().to(mdp.dtype)
    with torch.no_grad():
        if q == "hard":
            _, Q, mu_sa, V = hard_policy_iteration(mdp, lam, warm)
        else:
            reward = lam @ mdp.features_masked.T
            init = warm if warm is not None and warm.shape == reward.shape and mdp.depth is None else None
            sv = soft_value_iteration(mdp, reward, init=init)
            Q, mu_sa, V = sv.Q * mdp.nonterminal[:, None], q_feature_expectations(mdp, sv.policy), sv.V
    return Q, mu_sa, V


def log_likelihood_and_gradient(mdp: TabularMDP, lam: Tensor, counts: Tensor, *, alpha: float = ALPHA,
                                q: str = "hard", warm: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """``sum_{s,a} C(s, a) log P(a | s, lam)`` and its gradient in ``lam``.

    Args:
        lam: ``(..., d)``; counts: ``(S, A)`` or ``(..., S, A)`` (:func:`pair_counts`).
        warm: :func:`q_values`' warm start.

    Returns:
        ``(...)`` log-likelihoods, ``(..., d)`` gradients and the values ``V (..., S)`` of :func:`q_values`.
    """
    _check(mdp, lam, q, alpha)
    S, A = mdp.num_states, mdp.num_actions
    if counts.shape[-2:] != (S, A):
        raise ValueError(f"counts: expected (..., S, A) = (..., {S}, {A}), got {tuple(counts.shape)}")
    Q, mu_sa, V = q_values(mdp, lam, q=q, warm=warm)
    logp = torch.log_softmax(alpha * Q, dim=-1)  # (..., S, A)
    C = counts.to(Q.dtype)
    ll = (C * logp).sum((-2, -1))
    # sum_{s,a} C (mu_sa - E_P mu_s) = sum_{s,a} (C - n_s P) mu_sa with n_s = sum_a C(s, a).
    coef = C - C.sum(-1, keepdim=True) * logp.exp()  # (..., S, A)
    grad = alpha * torch.einsum("...sa,...sad->...d", coef, mu_sa)
    return ll, grad, V


def fit_birl(mdp: TabularMDP, counts: Tensor, *, alpha: float = ALPHA, q: str = "hard", radius: float = RADIUS,
             iters: int = ITERS, inner: int = INNER, restarts: int = RESTARTS, candidates: int = CANDIDATES,
             step: float = STEP, seed: int = 0) -> Tensor:
    """The MAP reward of Bayesian IRL on the ball ``||w|| <= radius``, from several starts, the best kept.

    The log-likelihood of hard ``Q`` is concave wherever the optimal policy is fixed (``Q`` is then
    linear in ``w``, ``Q = mu^pi_{s,a} . w``) but not across the regions where it changes. So each
    of ``iters`` outer steps solves the MDP once at the current ``w`` (:func:`q_values`: ``Q`` and
    ``mu_sa``), then takes ``inner`` projected, normalised gradient steps on that concave surrogate
    (``mu_sa`` held fixed: no MDP solve; step ``step_k`` times ``radius``, decaying geometrically
    from ``step`` to ``step / 30``): like policy iteration, it can cross into the region of another
    policy in one outer step. ``restarts`` such ascents run as one batch, from the most likely of
    ``candidates`` directions drawn uniformly on the sphere (seeded by ``seed``, the same for every
    run, so that a run's fit does not depend on its batch; one batched solve), and the iterate with the highest true likelihood is returned (the
    paper's MCMC keeps its best sample the same way). With ``q="soft"`` the surrogate is the
    first-order model of soft ``Q`` at the outer step's ``w``.

    Args:
        counts: ``(S, A)`` or ``(R, S, A)`` pair counts (:func:`pair_counts`), one table per run.

    Returns:
        ``(d,)`` or ``(R, d)``.
    """
    for name, v, lo in (("iters", iters, 1), ("inner", inner, 0), ("restarts", restarts, 1),
                        ("candidates", candidates, 0)):
        if isinstance(v, bool) or int(v) != v or v < lo:
            raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
    for name, v in (("radius", radius), ("step", step)):
        if not (isinstance(v, (int, float)) and 0 < v < float("inf")):
            raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
    S, A, d = mdp.num_states, mdp.num_actions, mdp.num_features
    if not isinstance(counts, Tensor) or counts.dim() not in (2, 3) or counts.shape[-2:] != (S, A) or (counts < 0).any():
        shape = tuple(counts.shape) if isinstance(counts, Tensor) else type(counts).__name__
        raise ValueError(f"counts: expected non-negative (S, A) or (R, S, A) pair counts with (S, A) = ({S}, {A}), "
                         f"got {shape}")
    C = (counts.to(mdp.dtype) * mdp.nonterminal[:, None]).unsqueeze(-3)  # (..., 1, S, A): restarts broadcast
    if (C.sum((-2, -1)) <= 0).any():
        raise ValueError("counts: a run has no (s, a) pair at a non-terminal state; expected at least one")
    batch, K, r = counts.shape[:-2], int(restarts), float(radius)
    M = max(int(candidates), K)
    gen = torch.Generator(device=mdp.device).manual_seed(int(seed))
    z = torch.randn(M, d, generator=gen, dtype=mdp.dtype, device=mdp.device).expand(*batch, M, d)
    lam = r * z / z.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    if M > K:  # start from the K most likely candidates (one batched solve)
        Q = q_values(mdp, lam, q=q)[0]
        top = (C * torch.log_softmax(alpha * Q, dim=-1)).sum((-2, -1)).topk(K, dim=-1).indices  # (..., K)
        lam = lam.gather(-2, top.unsqueeze(-1).expand(*batch, K, d))
    best, best_ll = lam, torch.full((*batch, K), -float("inf"), dtype=mdp.dtype, device=mdp.device)
    V = None
    for _ in range(int(iters)):
        Q, mu_sa, V = q_values(mdp, lam, q=q, warm=V)
        ll = (C * torch.log_softmax(alpha * Q, dim=-1)).sum((-2, -1))
        better = ll > best_ll
        best, best_ll = torch.where(better.unsqueeze(-1), lam, best), torch.where(better, ll, best_ll)
        base = Q - torch.einsum("...sad,...d->...sa", mu_sa, lam)  # 0 for hard Q; soft Q's offset
        for j in range(int(inner)):
            P = torch.softmax(alpha * (base + torch.einsum("...sad,...d->...sa", mu_sa, lam)), dim=-1)
            g = torch.einsum("...sa,...sad->...d", C - C.sum(-1, keepdim=True) * P, mu_sa)
            eta = r * step * (1 / 30) ** (j / max(int(inner), 1))
            lam = project_ball(lam + eta * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-300), r)
    Q = q_values(mdp, lam, q=q, warm=V)[0]
    ll = (C * torch.log_softmax(alpha * Q, dim=-1)).sum((-2, -1))
    better = ll > best_ll
    best, best_ll = torch.where(better.unsqueeze(-1), lam, best), torch.where(better, ll, best_ll)
    pick = best_ll.argmax(-1, keepdim=True)  # (..., 1)
    return best.gather(-2, pick.unsqueeze(-1).expand(*batch, 1, d)).squeeze(-2)


def fit_birl_reward(mdp: TabularMDP, demos: Demonstrations, *, alpha: float = ALPHA, q: str = "hard",
                    radius: float = RADIUS, unique: bool = False, seed: int = 0):
    """:func:`fit_birl` on the ``(s, a)`` pairs of ``demos``, as a :class:`~torch_aitl.fit.FitResult` (the
    fit command's ``irl=birl``): ``weights (d,)``, the reward ``(S,)``, its optimal policy (uniform
    over ties), and one history row whose ``log_likelihood`` is the BIRL log-likelihood per pair
    (``objective`` the same; ``mu_gap`` the gap of the fitted policy's feature expectations from
    the demonstrations' starts to their counts, for comparison with MCE-IRL; ``grad_norm`` the
    norm of the per-pair gradient at the MAP)."""
    import time

    from .demonstrations import discounted_feature_counts
    from .fit import FitResult

    t0 = time.perf_counter()
    C = pair_counts(mdp, demos, unique=unique)
    lam = fit_birl(mdp, C, alpha=alpha, q=q, radius=radius, seed=seed)
    ll, g, _ = log_likelihood_and_gradient(mdp, lam, C, alpha=alpha, q=q)
    n = float(C.sum())
    policy = value_iteration(mdp, lam @ mdp.features_masked.T).policy
    mu_demo = discounted_feature_counts(mdp, demos).mean(0)
    mu_fit = feature_expectations(mdp, policy)[demos.start_states].mean(0)
    row = {"iteration": 0, "objective": float(ll) / n, "log_likelihood": float(ll) / n,
           "mu_gap": float((mu_demo - mu_fit).norm()), "grad_norm": float(g.norm()) / n}
    return FitResult(params=lam, weights=lam, reward=lam @ mdp.features_masked.T, policy=policy, state_action=False,
                     mu_demo=mu_demo, mu_fit=mu_fit, history=[row], converged=True, iterations=ITERS,
                     options={"irl": "birl", "alpha": float(alpha), "q": q, "radius": float(radius), "seed": int(seed)},
                     seconds=time.perf_counter() - t0)
