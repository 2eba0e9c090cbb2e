"""Demonstrations: batched trajectory sampling, padded storage, discounted feature counts ``mu^xi``.

A batch of ``N`` trajectories is stored padded to a horizon ``H``:

* ``states (N, H + 1)``: ``s_0 .. s_L`` then ``-1`` padding (``s_L`` is where it stopped: a
  terminal state or the horizon);
* ``actions (N, H)``: ``a_0 .. a_{L-1}`` then ``-1``;
* ``lengths (N,)``: ``L``, the number of (state, action) pairs.

Sampling is by inverse CDF from uniforms drawn from a seeded ``torch.Generator``, or from
uniforms the caller passes in: the experiment gives each run its own stream, so a run's
demonstrations are the same whether it runs alone or batched with others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .mdp import TabularMDP, Tensor

__all__ = ["Demonstrations", "inverse_cdf", "sample_trajectories", "sample_feature_counts", "discounted_feature_counts",
           "save_demonstrations", "load_demonstrations"]


@dataclass
class Demonstrations:
    """A padded batch of trajectories; see the module docstring for the layout."""

    states: Tensor
    actions: Tensor
    lengths: Tensor

    def __post_init__(self) -> None:
        if self.states.dim() != 2 or self.actions.dim() != 2 or self.lengths.dim() != 1:
            raise ValueError(
                f"Demonstrations: expected states (N, H+1), actions (N, H), lengths (N,), got "
                f"{tuple(self.states.shape)}, {tuple(self.actions.shape)}, {tuple(self.lengths.shape)}"
            )
        N, H = self.actions.shape
        if self.states.shape != (N, H + 1) or self.lengths.shape != (N,):
            raise ValueError(
                f"Demonstrations: states must be (N, H+1) = ({N}, {H + 1}) and lengths ({N},), got "
                f"{tuple(self.states.shape)} and {tuple(self.lengths.shape)}"
            )
        if N and (self.lengths.min() < 0 or self.lengths.max() > H):
            raise ValueError(f"Demonstrations: lengths must lie in [0, {H}]")

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])

    @property
    def mask(self) -> Tensor:
        """``(N, H)`` bool: which (state, action) slots are real."""
        steps = torch.arange(self.horizon, device=self.lengths.device)
        return steps < self.lengths[:, None]

    @property
    def start_states(self) -> Tensor:
        return self.states[:, 0]

    def __getitem__(self, index) -> "Demonstrations":
        if isinstance(index, int):
            index = slice(index, index + 1)
        return Demonstrations(self.states[index], self.actions[index], self.lengths[index])

    def to(self, device) -> "Demonstrations":
        return Demonstrations(self.states.to(device), self.actions.to(device), self.lengths.to(device))

    def check(self, mdp: TabularMDP) -> None:
        """Raise ``ValueError`` if indices do not fit ``mdp``."""
        m = self.mask
        s, a = self.states[:, :-1][m], self.actions[m]
        if s.numel() and (s.min() < 0 or s.max() >= mdp.num_states):
            raise ValueError(f"demonstrations: state index out of range [0, {mdp.num_states})")
        if a.numel() and (a.min() < 0 or a.max() >= mdp.num_actions):
            raise ValueError(f"demonstrations: action index out of range [0, {mdp.num_actions})")


def inverse_cdf(probs: Tensor, u: Tensor) -> Tensor:
    """Sample indices from the rows of ``probs (N, K)`` given uniforms ``u (N,)`` in ``[0, 1)``."""
    cdf = probs.cumsum(-1)
    return _pick(cdf, _cap(cdf[:, -1:]), u)


def _cap(total: Tensor) -> Tensor:
    # u can round up to 1 in float32: keep the target below the total, or a trailing zero-probability index wins.
    return torch.nextafter(total, torch.zeros_like(total))


def _pick(cdf: Tensor, cap: Tensor, u: Tensor) -> Tensor:
    """:func:`inverse_cdf` on rows ``cdf (N, K)`` already summed, ``cap (N, 1)`` the number just below
    each row's total: the number of ``cdf`` entries ``<= min(u * total, cap)`` (``searchsorted(...,
    right=True)`` on a nondecreasing row), at most ``K - 1``."""
    target = torch.minimum(u.to(cdf.dtype).unsqueeze(-1) * cdf[:, -1:], cap)
    return (cdf <= target).sum(-1).clamp_max_(cdf.shape[-1] - 1)


def _table(probs: Tensor) -> Tensor:
    """``(M, K + 1)``: the cumulative sums of the rows of ``probs (..., K)`` and, last, each row's :func:`_cap`."""
    cdf = probs.cumsum(-1).reshape(-1, probs.shape[-1])
    return torch.cat([cdf, _cap(cdf[:, -1:])], dim=-1)


def _draw(table: Tensor, rows: Tensor, u: Tensor) -> Tensor:
    """:func:`inverse_cdf` of rows ``rows (N,)`` of a :func:`_table` with uniforms ``u (N,)``: one gather."""
    g = table.index_select(0, rows)
    return _pick(g[:, :-1], g[:, -1:], u)


def _successors(mdp: TabularMDP) -> tuple[Tensor, Tensor]:
    """``(S A, K)`` successor states and their probabilities: the sparse form's lists, or a dense
    ``T``'s nonzero entries in ascending order (``K`` the most of any row; padded with probability 0
    at the end), found once per MDP. Drawing from them is drawing from the dense rows: a zero
    entry adds exactly nothing to a cumulative sum and is never the first entry above the target."""
    S, A = mdp.num_states, mdp.num_actions
    if mdp.is_sparse:
        return mdp.next_states.reshape(S * A, -1), mdp.next_probs.reshape(S * A, -1)
    cached = mdp.__dict__.get("_sampling_successors")
    if cached is None:
        T = mdp.transitions.reshape(S * A, S)
        K = max(1, int((T > 0).sum(-1).max()))
        order = torch.argsort((T <= 0).to(torch.int8), dim=-1, stable=True)[:, :K]  # nonzero columns first, in order
        cached = (order, T.gather(-1, order))
        mdp.__dict__["_sampling_successors"] = cached
    return cached


def _check_rollout(mdp: TabularMDP, policy: Tensor, starts: Tensor, horizon: int, generator, uniforms,
                   rows: int | None = None, time_indexed: bool = False) -> tuple[Tensor, Tensor]:
    """The validated ``starts (N,)`` and ``uniforms (N, horizon, 2)`` (drawn from ``generator`` if not given)."""
    starts = torch.as_tensor(starts, device=mdp.device).long().reshape(-1)
    N = starts.shape[0]
    if horizon < 1:
        raise ValueError(f"horizon: expected >= 1, got {horizon}")
    S, A = mdp.num_states, mdp.num_actions
    shape = tuple(policy.shape)
    if time_indexed:
        if policy.dim() not in (3, 4) or shape[-3:] != (horizon, S, A):
            raise ValueError(f"policy: with time_indexed=True expected (H, S, A) or (N, H, S, A) with (H, S, A) = "
                             f"({horizon}, {S}, {A}), got {shape}")
        if policy.dim() == 4 and shape[0] != (N if rows is None else rows):
            raise ValueError(f"policy: batched time-indexed policy must have one row per start ({N}), got {shape[0]}")
        policy = policy[0] if policy.dim() == 3 else policy[:, 0]  # the checks below are per time step
    elif policy.dim() == 4 and shape[-2:] == (S, A):
        raise ValueError(f"policy: expected a stationary (S, A) or (N, S, A) = (N, {S}, {A}) policy, got {shape}, "
                         "which looks time-indexed (N, H, S, A); pass time_indexed=True")
    if policy.shape[-2:] != (S, A) or policy.dim() not in (2, 3):
        raise ValueError(f"policy: expected (S, A) or (N, S, A) with S, A = {S}, {A}, got {shape}")
    if policy.dim() == 3 and policy.shape[0] != (N if rows is None else rows):
        raise ValueError(f"policy: batched policy must have one row per start ({N}), got {policy.shape[0]}")
    if N and (starts.min() < 0 or starts.max() >= mdp.num_states):
        raise ValueError(f"starts: state indices must lie in [0, {mdp.num_states})")
    if uniforms is None:
        uniforms = torch.rand(N, horizon, 2, generator=generator, dtype=torch.float64, device=mdp.device)
    elif uniforms.shape != (N, horizon, 2):
        raise ValueError(f"uniforms: expected shape ({N}, {horizon}, 2), got {tuple(uniforms.shape)}")
    return starts, uniforms


def _rollout(mdp: TabularMDP, policy: Tensor, starts: Tensor, uniforms: Tensor, *, keep: bool, counts: bool,
             which: Tensor | None = None, time_indexed: bool = False) -> tuple[Demonstrations | None, Tensor | None]:
    """The sampling loop (over time only): the trajectories (if ``keep``) and their discounted feature
    counts ``(N, d)`` accumulated step by step (if ``counts``).

    ``policy`` is ``(S, A)`` or ``(P, S, A)``; trajectory ``n`` follows row ``which[n]`` (default ``n``).
    The cumulative sums of the policy's and the transitions' rows are taken once, not per step;
    each step gathers rows of them (the same numbers :func:`inverse_cdf` would sum). Without terminal
    states no step needs a mask. Memory: the inputs, ``O(N (A + K + d))`` per step, and the
    trajectories ``(N, 2 H + 2)`` only if ``keep``.
    """
    N, H = uniforms.shape[:2]
    S, A = mdp.num_states, mdp.num_actions
    dev, dt = mdp.device, mdp.dtype
    ptab = _table(policy)  # (S, A + 1) or (P S, A + 1): row p * S + s; time-indexed (P H S, A + 1): (p H + t) S + s
    offset = None
    batched = policy.dim() == (4 if time_indexed else 3)
    if batched:
        offset = (torch.arange(N, device=dev) if which is None else which.to(dev).long()) * (S * (H if time_indexed else 1))
    elif time_indexed:
        offset = torch.zeros(N, dtype=torch.long, device=dev)
    succ, probs = _successors(mdp)  # (S A, K)
    K = succ.shape[-1]
    succ, ttab = succ.reshape(-1), _table(probs)  # (S A K,), (S A, K + 1)
    terminal = mdp.terminal
    ends = bool(terminal.any())  # else every trajectory runs the whole horizon
    s = starts.clone()
    alive = ~terminal[s] if ends else None
    lengths = torch.zeros(N, dtype=torch.long, device=dev) if ends else torch.full((N,), H, dtype=torch.long, device=dev)
    states = actions = None
    if keep:
        states = torch.full((N, H + 1), -1, dtype=torch.long, device=dev)
        actions = torch.full((N, H), -1, dtype=torch.long, device=dev)
        states[:, 0] = s
    mu = None
    if counts:
        phi = mdp.features_masked
        disc = mdp.gamma ** torch.arange(H, dtype=dt, device=dev)
        mu = torch.zeros(N, phi.shape[1], dtype=dt, device=dev)
    for t in range(H):
        if counts:  # the weight gamma^t (0 once stopped) times phi(s_t): discounted_feature_counts' products, in order
            f = phi.index_select(0, s)
            mu = mu.add_(f.mul_((disc[t] * alive.to(dt)).unsqueeze(-1) if ends else disc[t]))
        row = s if offset is None else (offset + s if not time_indexed else offset + (t * S) + s)
        a = _draw(ptab, row, uniforms[:, t, 0])
        sa = torch.add(a, s, alpha=A)
        j = _draw(ttab, sa, uniforms[:, t, 1])
        s_next = succ.index_select(0, torch.add(j, sa, alpha=K))
        if ends:
            if keep:
                actions[:, t] = torch.where(alive, a, -1)
                states[:, t + 1] = torch.where(alive, s_next, -1)
            lengths += alive
            s = torch.where(alive, s_next, s)
            alive = alive & ~terminal[s]
        else:
            if keep:
                actions[:, t] = a
                states[:, t + 1] = s_next
            s = s_next
    return (Demonstrations(states, actions, lengths) if keep else None), mu


def sample_trajectories(
    mdp: TabularMDP,
    policy: Tensor,
    starts: Tensor,
    *,
    horizon: int,
    generator: torch.Generator | None = None,
    uniforms: Tensor | None = None,
    time_indexed: bool = False,
) -> Demonstrations:
    """Sample one trajectory per start state, all at once (a loop over time only).

    Args:
        policy: ``(S, A)``, or ``(N, S, A)`` with one policy per trajectory; with
            ``time_indexed=True`` a non-stationary ``(H, S, A)`` or ``(N, H, S, A)`` policy,
            ``H = horizon`` (step ``t`` acts by ``policy[..., t, :, :]``; e.g.
            ``soft_value_iteration(mdp, r, horizon=H).policy``). A shape that does not match
            ``time_indexed`` is a ``ValueError`` naming both.
        starts: ``(N,)`` start state indices.
        horizon: maximum number of (state, action) pairs; trajectories stop earlier at terminals.
        generator: seeded generator for the uniforms (ignored when ``uniforms`` is given).
        uniforms: optional ``(N, horizon, 2)`` uniforms in ``[0, 1)`` (action, next state).

    Returns:
        :class:`Demonstrations` with ``N`` trajectories.
    """
    starts, uniforms = _check_rollout(mdp, policy, starts, horizon, generator, uniforms, time_indexed=time_indexed)
    demos, _ = _rollout(mdp, policy, starts, uniforms, keep=True, counts=False, time_indexed=time_indexed)
    return demos


def sample_feature_counts(
    mdp: TabularMDP,
    policy: Tensor,
    starts: Tensor,
    *,
    horizon: int,
    generator: torch.Generator | None = None,
    uniforms: Tensor | None = None,
    which: Tensor | None = None,
    keep: bool = False,
    time_indexed: bool = False,
) -> tuple[Tensor, Demonstrations | None]:
    """:func:`sample_trajectories` and :func:`discounted_feature_counts` in one pass, without storing
    the trajectories unless ``keep``: the same draws (trajectory for trajectory) and the same counts.

    The counts are summed while sampling, ``mu += gamma^t phi(s_t)`` step by step, so the memory is
    ``O(N (A + K + d))`` beyond the inputs whatever the horizon (storing them takes ``16 N (H + 1)``
    bytes and :func:`discounted_feature_counts` another ``8 N H d``).

    Args:
        policy: ``(S, A)``; or ``(P, S, A)`` with trajectory ``n`` following row ``which[n]``
            (``which (N,)``; default: ``P = N`` and row ``n``).
        starts, horizon, generator, uniforms: as for :func:`sample_trajectories`.
        keep: also return the trajectories (else ``None``).
        time_indexed: the policy is non-stationary, ``(H, S, A)`` or ``(P, H, S, A)`` (as for
            :func:`sample_trajectories`).

    Returns:
        ``mu (N, d)`` and the :class:`Demonstrations` (or ``None``).
    """
    if which is not None:
        which = torch.as_tensor(which, device=mdp.device).long().reshape(-1)
        if policy.dim() != (4 if time_indexed else 3) or which.shape[0] != torch.as_tensor(starts, device=mdp.device).reshape(-1).shape[0]:
            raise ValueError(f"which: expected one policy row (N,) per start with a policy (P, S, A), "
                             f"got which {tuple(which.shape)} and policy {tuple(policy.shape)}")
        if which.numel() and (which.min() < 0 or which.max() >= policy.shape[0]):
            raise ValueError(f"which: policy rows must lie in [0, {policy.shape[0]})")
    starts, uniforms = _check_rollout(mdp, policy, starts, horizon, generator, uniforms,
                                      rows=None if which is None else policy.shape[0], time_indexed=time_indexed)
    demos, mu = _rollout(mdp, policy, starts, uniforms, keep=keep, counts=True, which=which, time_indexed=time_indexed)
    return mu, demos


def discounted_feature_counts(mdp: TabularMDP, demos: Demonstrations) -> Tensor:
    """``mu^xi = sum_{tau < L} gamma^tau phi(s_tau)`` for each trajectory (terminals count 0).

    Summed step by step (``O(N d)`` memory, not the ``(N, H, d)`` of all the steps' features at once).

    Returns:
        ``(N, d)``.
    """
    mask = demos.mask
    phi = mdp.features_masked
    disc = mdp.gamma ** torch.arange(demos.horizon, dtype=mdp.dtype, device=mdp.device)
    mu = torch.zeros(len(demos), phi.shape[1], dtype=mdp.dtype, device=mdp.device)
    for t in range(demos.horizon):
        w = disc[t] * mask[:, t].to(mdp.dtype)
        mu = mu + w.unsqueeze(-1) * phi.index_select(0, demos.states[:, t].clamp_min(0))
    return mu


def save_demonstrations(path, demos: Demonstrations) -> None:
    """Write ``states``, ``actions``, ``lengths`` to an ``.npz`` (loadable without pickle)."""
    np.savez(path, states=demos.states.cpu().numpy(), actions=demos.actions.cpu().numpy(), lengths=demos.lengths.cpu().numpy())


def load_demonstrations(path, mdp: TabularMDP | None = None) -> Demonstrations:
    """Read an ``.npz`` written by :func:`save_demonstrations` (``allow_pickle=False``)."""
    f = np.load(path, allow_pickle=False)
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: expected an .npz archive with states, actions, lengths, got a single array")
    with f:
        missing = {"states", "actions", "lengths"} - set(f.files)
        if missing:
            raise ValueError(f"{path}: missing arrays {sorted(missing)}; expected states, actions, lengths")
        arrays = {k: torch.as_tensor(f[k]) for k in ("states", "actions", "lengths")}
    for k, v in arrays.items():
        if v.is_floating_point() or v.dtype == torch.bool:
            raise ValueError(f"{path}: {k} must be integer, got {v.dtype}")
    demos = Demonstrations(arrays["states"].long(), arrays["actions"].long(), arrays["lengths"].long())
    if mdp is not None:
        demos = demos.to(mdp.device)
        demos.check(mdp)
    return demos


# Appended by the upper-layer redesign (issue 12): the state occupancies of demonstrations, which
# a learner whose reward is not linear in the features needs instead of the feature counts.
def demo_occupancies(mdp: TabularMDP, demos: Demonstrations) -> Tensor:
    """``rho^xi(s) = sum_{tau < L} gamma^tau 1[s_tau = s]`` for each trajectory (terminals count 0).

    ``rho^xi @ phi`` is :func:`discounted_feature_counts`' ``mu^xi``.

    Returns:
        ``(N, S)``.
    """
    N, H = demos.actions.shape
    disc = mdp.gamma ** torch.arange(H, dtype=mdp.dtype, device=mdp.device)
    s = demos.states[:, :-1].clamp_min(0)
    w = disc * demos.mask.to(mdp.dtype)  # (N, H)
    rho = torch.zeros(N, mdp.num_states, dtype=mdp.dtype, device=mdp.device).scatter_add_(1, s, w)
    return rho * mdp.nonterminal
