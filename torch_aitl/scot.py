"""SCOT, Set Cover Optimal Teaching (Brown and Niekum, AAAI 2019), as batched functions on a TabularMDP.

A hard-optimal expert for the linear reward ``R(s) = <w, phi(s)>`` is consistent with every ``w'``
of its *behavioural equivalence class*, the polyhedral cone ::

    BEC(pi*) = { w' : w' . (mu_{s,a} - mu_{s,b}) >= 0  for every non-terminal s,
                                                         optimal a, non-optimal b }

with the Q-feature expectations ``mu_{s,a} = phi(s) + gamma E_{s'~T(.|s,a)} mu^{pi*}(s')``. A
demonstration ``xi`` implies the half-spaces of the ``(s, a)`` pairs it contains. SCOT:

1. builds the half-spaces (:func:`halfspaces`), normalises them to unit length, merges
   duplicates (:func:`deduplicate`) and drops the redundant ones by linear programming
   (:func:`remove_redundant`): what is left is the class's irredundant description;
2. rolls out the expert ``per_start`` times from every start state (:func:`candidate_demonstrations`);
3. picks candidates by greedy set cover (:func:`greedy_set_cover`) until every irredundant
   half-space that some candidate implies is implied by a pick.

:func:`scot` runs the three steps; :func:`scot_experiment` also fits an IRL learner (batch MCE-IRL,
or Bayesian IRL of the sets' ``(s, a)`` pairs: :mod:`torch_aitl.birl`) on the SCOT set and on random
sets of the same size and measures both. ``aitl-scot`` (:mod:`torch_aitl.app.scot`) runs :func:`scot_experiment` on any world of the
``env`` config group and writes ``summary.json`` and ``table.md`` into its output directory.

Choices the paper leaves open
are listed in ``docs/teachers.md`` (section SCOT) and tested in ``tests/test_scot.py``:

* ties: ``a`` is optimal when ``Q*(s, a) >= max_b Q*(s, b) - tie_tol * max(1, |Q*(s)|_inf)``;
  tied actions give no half-space between them (only optimal-vs-non-optimal pairs do), and the
  expert ``pi*`` whose ``mu^{pi*}`` is used (and which is rolled out) is uniform over the ties;
* a half-space shorter than ``zero_tol`` times the longest (two actions whose futures the
  features cannot tell apart, up to rounding) is dropped: it constrains nothing;
* redundancy: half-space ``i`` is redundant when ``min a_i . w`` subject to the other remaining
  half-spaces and ``a_i . w >= -1`` is ``>= -lp_tol``; they are tested one at a time in order and
  a redundant one is removed before the next test (so of two equivalent ones the first, tested while the
  later is still there, goes, and the later stays);
* set cover ties go to the lowest candidate index; candidates that cover nothing new end it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linprog

from .birl import ALPHA as BIRL_ALPHA
from .birl import RADIUS as BIRL_RADIUS
from .birl import fit_birl, pair_counts, q_feature_expectations
from .config import ScotConfig
from .demonstrations import Demonstrations, discounted_feature_counts, sample_trajectories
from .envs.tabular import effective_horizon
from .evaluation import policy_value
from .learners import batch_mce_irl
from .mdp import DTYPES, TabularMDP, Tensor
from .planning import soft_value_iteration, value_iteration

__all__ = [
    "Expert",
    "hard_expert",
    "q_feature_expectations",
    "Halfspaces",
    "halfspaces",
    "deduplicate",
    "remove_redundant",
    "BEC",
    "behavioural_equivalence_class",
    "candidate_demonstrations",
    "implied_halfspaces",
    "coverage",
    "greedy_set_cover",
    "SCOTResult",
    "scot",
    "fit_learner",
    "greedy_disagreement",
    "value_gap",
    "scot_experiment",
    "TABLE_HEADER",
    "table_row",
    "MEAN_HEADER",
    "mean_row",
    "run_config",
]

#: Defaults, in one place.
TIE_TOL = 1e-9  # relative tolerance of Q* ties
ZERO_TOL = 1e-10  # a half-space shorter than this (relative to the largest) constrains nothing
DEDUP_TOL = 1e-8  # unit half-spaces closer than this (Euclidean) are one
LP_TOL = 1e-9  # an LP minimum >= -LP_TOL means "implied by the others"
DEFAULT_RADIUS_PER_SQRT_D = 10.0  # Omega's radius r = 10 sqrt(d), as the sequential learner's default
LEARNER_LR = ScotConfig.learner_lr  # the learner's defaults live with the command line's config
LEARNER_ITERS = ScotConfig.learner_iters


def _check_weights(mdp: TabularMDP, weights: Tensor) -> Tensor:
    if not isinstance(weights, Tensor):
        raise TypeError(f"weights: expected a ({mdp.num_features},) tensor, got {type(weights).__name__}")
    if weights.shape != (mdp.num_features,):
        raise ValueError(f"weights: expected shape ({mdp.num_features},) (one weight per feature), got {tuple(weights.shape)}")
    if not torch.isfinite(weights).all():
        raise ValueError("weights: expected finite numbers, got NaN or inf")
    return weights.to(dtype=mdp.dtype, device=mdp.device)


@dataclass
class Expert:
    """The hard-optimal expert of a linear reward.

    Attributes:
        policy: ``(S, A)`` uniform over the optimal actions of each state.
        optimal: ``(S, A)`` bool, the optimal action sets (every action at terminal states).
        Q: ``(S, A)`` optimal action values; V: ``(S,)`` optimal values.
    """

    policy: Tensor
    optimal: Tensor
    Q: Tensor
    V: Tensor


def hard_expert(mdp: TabularMDP, weights: Tensor, *, tie_tol: float = TIE_TOL) -> Expert:
    """Value iteration on ``R(s) = <w, phi(s)>`` and its optimal action sets, ties within ``tie_tol``.

    Args:
        weights: ``(d,)`` the true reward weights ``w``.
    """
    w = _check_weights(mdp, weights)
    res = value_iteration(mdp, w @ mdp.features_masked.T)
    Q = res.Q
    scale = Q.abs().amax(-1, keepdim=True).clamp_min(1.0)
    optimal = Q >= Q.amax(-1, keepdim=True) - tie_tol * scale
    policy = optimal.to(Q.dtype) / optimal.sum(-1, keepdim=True)
    return Expert(policy=policy, optimal=optimal, Q=Q, V=res.V)


@dataclass
class Halfspaces:
    """Raw half-spaces ``w . vectors[m] >= 0``, one per (state, optimal action, non-optimal action).

    Attributes:
        vectors: ``(M, d)`` ``mu_{s,a} - mu_{s,b}`` (not normalised).
        state, action, other: ``(M,)`` long, ``s``, ``a`` (optimal) and ``b`` (non-optimal).
    """

    vectors: Tensor
    state: Tensor
    action: Tensor
    other: Tensor


def halfspaces(mdp: TabularMDP, mu_sa: Tensor, optimal: Tensor, *, zero_tol: float = ZERO_TOL) -> Halfspaces:
    """The behavioural-equivalence half-spaces of every non-terminal state, zero-length ones dropped.

    Args:
        mu_sa: ``(S, A, d)`` from :func:`q_feature_expectations`.
        optimal: ``(S, A)`` bool optimal action sets.

    Returns:
        :class:`Halfspaces`, ordered by ``(s, a, b)``.
    """
    S, A = mdp.num_states, mdp.num_actions
    if mu_sa.shape != (S, A, mdp.num_features) or optimal.shape != (S, A):
        raise ValueError(f"mu_sa, optimal: expected ({S}, {A}, {mdp.num_features}) and ({S}, {A}), "
                         f"got {tuple(mu_sa.shape)} and {tuple(optimal.shape)}")
    pairs = optimal[:, :, None] & ~optimal[:, None, :] & ~mdp.terminal[:, None, None]  # (S, A, B)
    s, a, b = pairs.nonzero(as_tuple=True)
    vec = mu_sa[s, a] - mu_sa[s, b]  # (M, d)
    norm = vec.norm(dim=-1)
    # Relative to the largest: actions with identical successors differ by rounding only.
    keep = norm > zero_tol * norm.amax().clamp_min(1.0) if norm.numel() else norm > 0
    return Halfspaces(vec[keep], s[keep], a[keep], b[keep])


def deduplicate(vectors: Tensor, *, tol: float = DEDUP_TOL) -> tuple[Tensor, Tensor]:
    """Normalise rows to unit length and merge those within ``tol`` of each other.

    Each row joins the first row (in order) within ``tol`` of it; chains are followed to their
    first member. Rows in the same cell of a grid of side ``tol / sqrt(d)`` (so within ``tol``)
    are merged first by a sort, which leaves few rows for the ``O(U^2)`` distance matrix (the car
    world's 23,040 half-spaces at 16,001 states are 42 directions).

    Args:
        vectors: ``(M, d)`` non-zero rows.

    Returns:
        ``unique (U, d)`` unit rows (first of each group, in order) and ``group (M,)`` long, the
        unique row of each input row.
    """
    if vectors.dim() != 2:
        raise ValueError(f"vectors: expected (M, d), got {tuple(vectors.shape)}")
    M, d = vectors.shape
    if M == 0:
        return vectors, torch.zeros(0, dtype=torch.long, device=vectors.device)
    unit = vectors / vectors.norm(dim=-1, keepdim=True)
    cells = torch.round(unit * (d**0.5 / tol)).long()
    _, cell = torch.unique(cells, dim=0, return_inverse=True)  # (M,) cell id of each row
    order = torch.arange(M, device=vectors.device)
    first_in_cell = torch.full((int(cell.max()) + 1,), M, dtype=torch.long, device=vectors.device)
    first_in_cell = first_in_cell.scatter_reduce(0, cell, order, reduce="amin")
    reps = torch.unique(first_in_cell)  # the first row of each cell, in order
    # The matrix-product form of cdist loses ~1e-8 to cancellation: compute differences directly.
    close = torch.cdist(unit[reps], unit[reps], compute_mode="donot_use_mm_for_euclid_dist") <= tol  # (C, C)
    first = close.to(torch.uint8).argmax(-1)  # the first representative within tol
    while True:  # follow chains to a fixed point (i -> first[i] -> first[first[i]] ...)
        nxt = first[first]
        if torch.equal(nxt, first):
            break
        first = nxt
    kept, rep_group = torch.unique(first, sorted=True, return_inverse=True)
    rep_of_cell = torch.empty_like(first_in_cell)
    rep_of_cell[cell[reps]] = torch.arange(reps.numel(), device=vectors.device)
    return unit[reps[kept]], rep_group[rep_of_cell[cell]]


def remove_redundant(unit: Tensor, *, tol: float = LP_TOL) -> Tensor:
    """Which half-spaces ``unit[i] . w >= 0`` an irredundant description of their cone keeps.

    Half-space ``i`` is implied by the others (redundant) when the LP
    ``min_w unit[i] . w  s.t.  unit[j] . w >= 0 (j kept, j != i),  unit[i] . w >= -1``
    has minimum ``>= -tol`` (without the last row the LP is unbounded exactly when ``i`` is
    needed). Tested in order; a redundant one is removed before the next test, so of equivalent
    half-spaces the later stays (the first is tested while the later still implies it: on
    ``[e1, -e1, (1, 1)/sqrt2, (-1, 1)/sqrt2]`` the result is ``[T, T, F, T]``). Rows must be
    deduplicated first (:func:`deduplicate`).

    Args:
        unit: ``(U, d)``.

    Returns:
        ``(U,)`` bool, True for the half-spaces kept.
    """
    U, d = unit.shape
    A = unit.detach().cpu().numpy().astype(np.float64)
    keep = np.ones(U, dtype=bool)
    for i in range(U):  # sequential by construction: each test depends on the removals before it
        others = keep.copy()
        others[i] = False
        A_ub = np.concatenate([-A[others], -A[i : i + 1]], axis=0)
        b_ub = np.concatenate([np.zeros(int(others.sum())), np.ones(1)])
        res = linprog(A[i], A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * d, method="highs")
        if res.status != 0:
            raise RuntimeError(f"remove_redundant: the LP of half-space {i} failed ({res.message})")
        if res.fun >= -tol:
            keep[i] = False
    return torch.as_tensor(keep, device=unit.device)


@dataclass
class BEC:
    """The behavioural equivalence class of a hard-optimal expert, and what each ``(s, a)`` implies.

    Attributes:
        expert: the :class:`Expert`.
        mu_sa: ``(S, A, d)`` Q-feature expectations.
        raw: the :class:`Halfspaces` before normalisation.
        unique: ``(U, d)`` unit half-spaces after merging duplicates; ``group (M,)`` maps raw to unique.
        essential: ``(U,)`` bool, the irredundant ones.
        pair_implies: ``(S * A, U)`` bool, row ``s * A + a``: the unique half-spaces ``(s, a)`` implies.
    """

    expert: Expert
    mu_sa: Tensor
    raw: Halfspaces
    unique: Tensor
    group: Tensor
    essential: Tensor
    pair_implies: Tensor

    @property
    def constraints(self) -> Tensor:
        """``(C, d)`` the irredundant unit half-spaces ``w . c >= 0``."""
        return self.unique[self.essential]


def behavioural_equivalence_class(
    mdp: TabularMDP,
    weights: Tensor,
    *,
    tie_tol: float = TIE_TOL,
    zero_tol: float = ZERO_TOL,
    dedup_tol: float = DEDUP_TOL,
    lp_tol: float = LP_TOL,
) -> BEC:
    """Step 1 of SCOT: the expert, its half-spaces, normalised, deduplicated and irredundant.

    Args:
        weights: ``(d,)`` the true reward weights.
    """
    expert = hard_expert(mdp, weights, tie_tol=tie_tol)
    mu_sa = q_feature_expectations(mdp, expert.policy)
    raw = halfspaces(mdp, mu_sa, expert.optimal, zero_tol=zero_tol)
    unique, group = deduplicate(raw.vectors, tol=dedup_tol)
    essential = remove_redundant(unique, tol=lp_tol)
    A = mdp.num_actions
    pair_implies = torch.zeros(mdp.num_states * A, unique.shape[0], dtype=torch.bool, device=mdp.device)
    pair_implies[raw.state * A + raw.action, group] = True
    return BEC(expert, mu_sa, raw, unique, group, essential, pair_implies)


def candidate_demonstrations(
    mdp: TabularMDP,
    policy: Tensor,
    starts: Tensor,
    *,
    horizon: int,
    per_start: int = 1,
    generator: torch.Generator | None = None,
) -> Demonstrations:
    """``per_start`` rollouts of ``policy (S, A)`` of ``horizon`` steps from each of ``starts (n,)``.

    Returns:
        :class:`Demonstrations` of ``n * per_start`` trajectories, start-major (``per_start``
        consecutive rows per start).
    """
    if int(per_start) != per_start or per_start < 1:
        raise ValueError(f"per_start: expected an integer >= 1, got {per_start!r}")
    starts = torch.as_tensor(starts, device=mdp.device).long().reshape(-1)
    return sample_trajectories(mdp, policy, starts.repeat_interleave(int(per_start)), horizon=horizon,
                               generator=generator)


def implied_halfspaces(mdp: TabularMDP, bec: BEC, demos: Demonstrations) -> Tensor:
    """``(N, U)`` bool: which unique half-spaces (:attr:`BEC.unique`) each demonstration implies.

    A demonstration implies the half-spaces of every ``(s, a)`` pair it contains: a gather of
    :attr:`BEC.pair_implies` at its ``H`` slots, ``O(N H U)``, never an ``(N, S A)`` table.
    """
    idx = demos.states[:, :-1].clamp_min(0) * mdp.num_actions + demos.actions.clamp_min(0)  # (N, H)
    hit = bec.pair_implies[idx] & demos.mask[..., None]  # (N, H, U)
    return hit.any(1)


def coverage(mdp: TabularMDP, bec: BEC, demos: Demonstrations) -> Tensor:
    """``(N, C)`` bool: which irredundant half-spaces (:attr:`BEC.constraints`) each demonstration implies."""
    return implied_halfspaces(mdp, bec, demos)[:, bec.essential]


def greedy_set_cover(cover: Tensor) -> tuple[Tensor, Tensor]:
    """Greedy set cover: repeatedly pick the row covering most uncovered columns (lowest index on ties).

    Stops when every column some row covers is covered (columns no row covers stay uncovered).

    Args:
        cover: ``(N, C)`` bool, ``cover[n, c]``: candidate ``n`` covers element ``c``.

    Returns:
        ``picks (K,)`` long in pick order and ``covered (C,)`` bool.
    """
    if cover.dim() != 2 or cover.dtype != torch.bool:
        raise ValueError(f"cover: expected an (N, C) bool tensor, got {cover.dtype} {tuple(cover.shape)}")
    covered = torch.zeros(cover.shape[1], dtype=torch.bool, device=cover.device)
    picks = []
    while True:  # one iteration per pick; each pick is one vectorised count over all candidates
        gains = (cover & ~covered).sum(-1)
        if gains.numel() == 0:
            break
        best = int(gains.argmax())  # argmax returns the first maximum
        if int(gains[best]) == 0:
            break
        picks.append(best)
        covered |= cover[best]
    return torch.tensor(picks, dtype=torch.long, device=cover.device), covered


@dataclass
class SCOTResult:
    """Output of :func:`scot`.

    Attributes:
        bec: the :class:`BEC`.
        pool: the candidate :class:`Demonstrations` (``N``).
        picks: ``(K,)`` indices into ``pool``, in pick order; ``demos``: those ``K`` demonstrations.
        cover: ``(N, C)`` bool candidate coverage of the irredundant half-spaces.
        uncovered: irredundant half-spaces no candidate implies (e.g. at states no rollout visits).
    """

    bec: BEC
    pool: Demonstrations
    picks: Tensor
    demos: Demonstrations
    cover: Tensor
    uncovered: int


def _default_starts(mdp: TabularMDP, starts) -> Tensor:
    if starts is None:
        return (mdp.initial > 0).nonzero().reshape(-1)
    if isinstance(starts, str):
        if starts == "initial":
            return (mdp.initial > 0).nonzero().reshape(-1)
        if starts == "all":
            return (~mdp.terminal).nonzero().reshape(-1)
        raise ValueError(f"starts: expected 'initial', 'all' or a tensor of state indices, got {starts!r}")
    starts = torch.as_tensor(starts, device=mdp.device).long().reshape(-1)
    if starts.numel() == 0 or starts.min() < 0 or starts.max() >= mdp.num_states:
        raise ValueError(f"starts: expected a non-empty set of state indices in [0, {mdp.num_states})")
    return starts


def _default_horizon(mdp: TabularMDP, horizon: int | None) -> int:
    if horizon is None:
        if mdp.depth is not None:
            return max(int(mdp.depth), 1)
        if mdp.gamma >= 1.0:
            raise ValueError("horizon: required on an MDP of unbounded depth at gamma = 1 (no terminal state within "
                             "reach, no discount to truncate by)")
        return effective_horizon(mdp.gamma)
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
    return int(horizon)


def scot(
    mdp: TabularMDP,
    weights: Tensor,
    *,
    horizon: int | None = None,
    per_start: int = 1,
    starts=None,
    seed: int = 0,
    tie_tol: float = TIE_TOL,
    zero_tol: float = ZERO_TOL,
    dedup_tol: float = DEDUP_TOL,
    lp_tol: float = LP_TOL,
) -> SCOTResult:
    """SCOT: the BEC, ``per_start`` expert rollouts from each start, greedy set cover.

    Args:
        weights: ``(d,)`` true reward weights.
        horizon: rollout length (default: the MDP's depth, so that every rollout ends at a terminal state; on
            an MDP with cycles the ``H`` with ``gamma^H <= 1e-3``, :func:`~torch_aitl.envs.tabular.effective_horizon`).
        per_start: rollouts per start state (``m`` in the paper).
        starts: ``"initial"`` (default: the support of ``mdp.initial``), ``"all"`` (every
            non-terminal state), or a tensor of state indices.
        seed: seed of the rollouts (they differ only where the expert has ties or ``T`` is stochastic).
    """
    bec = behavioural_equivalence_class(mdp, weights, tie_tol=tie_tol, zero_tol=zero_tol, dedup_tol=dedup_tol,
                                        lp_tol=lp_tol)
    gen = torch.Generator(device=mdp.device).manual_seed(int(seed))
    pool = candidate_demonstrations(mdp, bec.expert.policy, _default_starts(mdp, starts),
                                    horizon=_default_horizon(mdp, horizon), per_start=per_start, generator=gen)
    cover = coverage(mdp, bec, pool)
    picks, covered = greedy_set_cover(cover)
    return SCOTResult(bec, pool, picks, pool[picks], cover, int((~covered).sum()))


def fit_learner(
    mdp: TabularMDP, demos: Demonstrations, *, radius: float | None = None, lr: float = LEARNER_LR,
    iters: int = LEARNER_ITERS,
) -> Tensor:
    """The batch MCE-IRL learner fitted on ``demos`` (uniform weights), in Omega: ``(d,)`` parameters.

    The one place SCOT calls the learner: projected gradient ascent on the causal log-likelihood
    (``torch_aitl.learners.batch_mce_irl``) from 0, in the ball Omega of ``radius`` (default
    ``10 sqrt(d)``, the learner's default). Why a ball: demonstrations of a hard-optimal expert
    are consistent with every ``w`` of the class, so the unconstrained likelihood grows without
    bound along ``c w`` as ``c -> inf`` (L-BFGS then overflows on stochastic worlds). The
    telescoped likelihood assumes each demonstration runs to a terminal state (or that
    ``gamma^horizon`` is negligible).
    """
    radius = DEFAULT_RADIUS_PER_SQRT_D * mdp.num_features**0.5 if radius is None else float(radius)
    # A batch of one run, (1, K, d) -> (1, d): the warm-started solves of batch_mce_irl carry a run axis.
    mu = discounted_feature_counts(mdp, demos).unsqueeze(0)
    return batch_mce_irl(mdp, mu, demos.start_states, lr=lr, iters=int(iters), radius=radius)[0]


def greedy_disagreement(mdp: TabularMDP, policy: Tensor, optimal: Tensor, *, tol: float = 1e-12) -> Tensor:
    """Fraction of non-terminal states where the learner's greedy action is not an expert-optimal one.

    Ties: the learner's greedy set is every action within ``tol`` (relative) of its most likely
    one, and the state counts as a disagreement if *any* of them is not optimal for the expert
    (a learner that cannot separate a good action from a bad one is wrong there); any of the
    expert's tied optimal actions counts as right.

    Args:
        policy: ``(..., S, A)`` learner policies; optimal: ``(S, A)`` bool.

    Returns:
        ``(...,)``.
    """
    best = policy >= policy.amax(-1, keepdim=True) * (1 - tol)
    wrong = (best & ~optimal).any(-1).to(policy.dtype)  # (..., S)
    return (wrong * mdp.nonterminal).sum(-1) / mdp.nonterminal.sum()


def value_gap(mdp: TabularMDP, lam: Tensor, weights: Tensor, expert_value: Tensor) -> tuple[Tensor, Tensor]:
    """``V*(P0) - V^{pi_lam}(P0)`` under the true reward, for the learners' soft policies.

    Args:
        lam: ``(..., d)`` learned parameters; weights ``(d,)``; expert_value ``(S,)``.

    Returns:
        ``(...,)`` value gaps and ``(..., S, A)`` the learners' policies.
    """
    policy = soft_value_iteration(mdp, lam @ mdp.features_masked.T).policy
    v = policy_value(mdp, policy, weights @ mdp.features_masked.T)  # (..., S)
    return (expert_value - v) @ mdp.initial, policy


def scot_experiment(
    mdp: TabularMDP,
    weights: Tensor,
    *,
    horizon: int | None = None,
    per_start: int = 1,
    starts=None,
    random_sets: int = 10,
    seed: int = 0,
    radius: float | None = None,
    learner_lr: float = LEARNER_LR,
    learner_iters: int = LEARNER_ITERS,
    learner: str = "mce_irl",
    alpha: float = BIRL_ALPHA,
    birl_q: str = "hard",
) -> dict:
    """SCOT against random teaching sets of the same size, for an IRL learner.

    Random sets are drawn uniformly without replacement from SCOT's candidate pool (one seeded
    stream, ``seed + 1``). ``learner="mce_irl"``: each set is fitted by :func:`fit_learner`
    (``radius``, ``learner_lr``, ``learner_iters``) and evaluated by its soft-optimal policy;
    ``learner="birl"``: the sets' distinct ``(s, a)`` pairs are fitted by Bayesian IRL
    (:func:`torch_aitl.birl.fit_birl`, rationality ``alpha``, ``birl_q`` Q, seeded by ``seed``; ``radius``
    its ball, default 1), all at once, and evaluated by the MAP reward's optimal policy (uniform
    over ties), as the paper's evaluation does.

    Returns:
        a dict: ``set_size``, ``set_pairs`` (distinct ``(s, a)`` pairs of the SCOT set),
        ``pool_size``, ``halfspaces`` (raw), ``unique``, ``irredundant``, ``uncovered``,
        ``scot_seconds`` (SCOT itself, without the learners); ``scot_disagreement``,
        ``scot_value_gap``; ``random_disagreement`` and ``random_value_gap`` (lists, one per random
        set) and their ``_mean`` / ``_std``; ``expert_value`` (``V*(P0)``); ``picks`` (the SCOT
        set's pool indices); ``learner``.
    """
    import time

    if learner not in ("mce_irl", "birl"):
        raise ValueError(f"learner: expected 'mce_irl' or 'birl', got {learner!r}")
    if int(random_sets) != random_sets or random_sets < 0:
        raise ValueError(f"random_sets: expected an integer >= 0, got {random_sets!r}")
    w = _check_weights(mdp, weights)
    t0 = time.perf_counter()
    res = scot(mdp, w, horizon=horizon, per_start=per_start, starts=starts, seed=seed)
    scot_seconds = time.perf_counter() - t0
    K, N = int(res.picks.numel()), len(res.pool)
    if K == 0:
        raise ValueError("scot_experiment: the expert's class has no half-space (every action is optimal in every "
                         "state the candidates visit): there is nothing to teach; expected a reward with a strict optimum")
    gen = torch.Generator(device=mdp.device).manual_seed(int(seed) + 1)
    sets = [res.picks] + [torch.randperm(N, generator=gen, device=mdp.device)[:K] for _ in range(int(random_sets))]
    pairs = [pair_counts(mdp, res.pool[idx], unique=True) for idx in sets]
    if learner == "birl":
        lam = fit_birl(mdp, torch.stack(pairs), alpha=alpha, q=birl_q, seed=seed,
                       radius=BIRL_RADIUS if radius is None else radius)  # (1 + n, d), one batch
        policy = value_iteration(mdp, lam @ mdp.features_masked.T).policy
        gaps = (res.bec.expert.V - policy_value(mdp, policy, w @ mdp.features_masked.T)) @ mdp.initial
    else:
        fit = dict(radius=radius, lr=learner_lr, iters=learner_iters)
        # One fit per set: batch_mce_irl batches runs only when they share their start states.
        lam = torch.stack([fit_learner(mdp, res.pool[idx], **fit) for idx in sets])  # (1 + n, d)
        gaps, policy = value_gap(mdp, lam, w, res.bec.expert.V)
    dis = greedy_disagreement(mdp, policy, res.bec.expert.optimal)
    rd, rg = dis[1:], gaps[1:]

    def _stats(x: Tensor) -> tuple[float, float]:  # mean and sample std; NaN without random sets
        if x.numel() == 0:
            return float("nan"), float("nan")
        return float(x.mean()), float(x.std()) if x.numel() > 1 else 0.0

    out = {
        "set_size": K,
        "set_pairs": int(pairs[0].sum()),
        "pool_size": N,
        "scot_seconds": scot_seconds,
        "learner": learner,
        "halfspaces": int(res.bec.raw.vectors.shape[0]),
        "unique": int(res.bec.unique.shape[0]),
        "irredundant": int(res.bec.essential.sum()),
        "uncovered": res.uncovered,
        "expert_value": float(res.bec.expert.V @ mdp.initial),
        "scot_disagreement": float(dis[0]),
        "scot_value_gap": float(gaps[0]),
        "random_disagreement": rd.tolist(),
        "random_value_gap": rg.tolist(),
        "picks": res.picks.tolist(),
    }
    out["random_disagreement_mean"], out["random_disagreement_std"] = _stats(rd)
    out["random_value_gap_mean"], out["random_value_gap_std"] = _stats(rg)
    return out


# ---------------------------------------------------------------------------------- command line

TABLE_HEADER = ("| world | pool | half-spaces raw/unique/irredundant | pool size | SCOT set | (s, a) pairs | learner "
                "| SCOT disagree | random disagree | SCOT value gap | random value gap | V*(P0) | SCOT s | s |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def table_row(label: str, starts, out: dict, seconds: float) -> str:
    """One Markdown row of :data:`TABLE_HEADER` for :func:`scot_experiment`'s ``out``."""
    pool = starts if isinstance(starts, str) else f"{len(starts)} states"
    return (f"| {label} | {pool} | {out['halfspaces']}/{out['unique']}/{out['irredundant']} | {out['pool_size']} "
            f"| {out['set_size']} | {out['set_pairs']} | {out['learner']} | {out['scot_disagreement']:.3f} "
            f"| {out['random_disagreement_mean']:.3f} +- {out['random_disagreement_std']:.3f} "
            f"| {out['scot_value_gap']:.2e} | {out['random_value_gap_mean']:.2e} +- {out['random_value_gap_std']:.1e} "
            f"| {out['expert_value']:.4f} | {out['scot_seconds']:.2f} | {seconds:.1f} |")


MEAN_HEADER = ("| worlds | (s, a) pairs | SCOT s | SCOT incorrect actions | random incorrect actions "
               "| SCOT value gap | random value gap |\n|---|---|---|---|---|---|---|")


def mean_row(outs: list[dict]) -> str:
    """One Markdown row of :data:`MEAN_HEADER`: means over worlds +- their standard errors (the random
    sets' numbers first averaged within each world)."""
    def ms(key: str, scale: float = 1.0, fmt: str = ".3f") -> str:
        x = np.array([o[key] for o in outs], dtype=np.float64) * scale
        se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
        return f"{x.mean():{fmt}} +- {se:{fmt}}"

    return (f"| {len(outs)} | {ms('set_pairs', fmt='.2f')} | {ms('scot_seconds', fmt='.2f')} "
            f"| {ms('scot_disagreement', 100, '.2f')} % | {ms('random_disagreement_mean', 100, '.2f')} % "
            f"| {ms('scot_value_gap', fmt='.3g')} | {ms('random_value_gap_mean', fmt='.3g')} |")


def run_config(cfg, out_dir: str | None = None) -> dict:
    """:func:`scot_experiment` on the world of ``cfg`` (a :class:`~torch_aitl.config.ScotConfig` or anything
    :func:`~torch_aitl.config.load_scot_config` reads), or on ``worlds`` worlds (``env.seed`` counted
    up); writes ``summary.json`` and ``table.md`` into ``out_dir`` when given. Returns the summary
    (the experiment's numbers, the world and the config; with ``worlds > 1`` the first world's
    numbers, every world's under ``per_world`` and the means under ``mean``), whose ``table`` is
    ``table.md``'s text."""
    import dataclasses
    import json
    import os
    import time

    from .config import load_scot_config
    from .envs import make_world

    c = load_scot_config(cfg)
    dtype = DTYPES[c.dtype]
    starts = c.starts if isinstance(c.starts, str) else torch.tensor(c.starts, dtype=torch.long, device=c.device)
    per_world, rows = [], []
    for k in range(c.worlds):
        env = c.env if k == 0 else dataclasses.replace(c.env, seed=c.env.seed + k)
        world = make_world(env, dtype=dtype, device=c.device)
        if world.true_weights is None:
            raise ValueError(f"env={c.env.name}: SCOT needs a true reward linear in the features (world.true_weights); "
                             "this world's is not (e.g. a reward paid on (s, a) or on transitions)")
        # The world's own demonstration length where the MDP has cycles (an .npz may name one).
        horizon = c.horizon if c.horizon is not None or world.mdp.depth is not None else int(world.horizon)
        t0 = time.perf_counter()
        out = scot_experiment(world.mdp, world.true_weights.to(dtype), horizon=horizon, per_start=c.per_start,
                              starts=starts, random_sets=c.random_sets, seed=c.seed, radius=c.radius,
                              learner_lr=c.learner_lr, learner_iters=c.learner_iters, learner=c.learner,
                              alpha=c.alpha, birl_q=c.birl_q)
        seconds = time.perf_counter() - t0
        label = f"{env.name}" + (f" layout {env.layout_seed}" if hasattr(env, "layout_seed") else "") + \
            (f" seed {env.seed}" if hasattr(env, "seed") else "")
        per_world.append({**out, "seconds": seconds, "world": label, "states": world.mdp.num_states})
        rows.append(table_row(label, c.starts, out, seconds))
    table = TABLE_HEADER + "\n" + "\n".join(rows) + "\n"
    if c.worlds > 1:
        table += "\n" + MEAN_HEADER + "\n" + mean_row(per_world) + "\n"
    summary = {**per_world[0], "config": {**dataclasses.asdict(c), "env": dataclasses.asdict(c.env)}, "table": table}
    if c.worlds > 1:
        summary.update(per_world=per_world, seconds=sum(w["seconds"] for w in per_world),
                       mean={k: float(np.mean([w[k] for w in per_world])) for k in
                             ("set_pairs", "scot_seconds", "scot_disagreement", "random_disagreement_mean",
                              "scot_value_gap", "random_value_gap_mean")})
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        with open(os.path.join(out_dir, "table.md"), "w") as f:
            f.write(table)
    return summary
