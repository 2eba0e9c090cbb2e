"""The tabular MDP container: validated arrays, and the two transition primitives everything uses.

Conventions, said once here and kept everywhere:

* ``transitions[s, a, s']`` is ``T(s' | s, a)``: shape ``(S, A, S')``, rows over ``s'`` sum to 1.
* ``features[s]`` is ``phi(s)``: shape ``(S, d)``.
* ``terminal[s]`` marks absorbing states with value 0 and no feature or reward contribution.
  Their features are masked (``features_masked``), so a terminal state contributes nothing
  whatever numbers the caller put there.

Transitions come in one of two forms:

* dense: one ``(S, A, S)`` tensor;
* sparse successors: ``next_states (S, A, K)`` (long) and ``next_probs (S, A, K)``, for each
  ``(s, a)`` the K possible next states and their probabilities (pad with probability 0).
  The dense ``(S, A, S)`` tensor is never built from this form.

Planning and evaluation code only touches transitions through :meth:`TabularMDP.expect_next`
(``sum_s' T(s'|s,a) V(s')``) and :meth:`TabularMDP.push_forward` (``sum_{s,a} d(s,a) T(s'|s,a)``),
so both forms go through one code path.

Structure the solvers exploit, found once per MDP and cached: :attr:`TabularMDP.depth`, the most
steps any trajectory takes before a terminal state (``None`` if unbounded). With a bounded depth
``D`` every solve is exact after ``D`` sweeps, and on the sparse form :mod:`torch_aitl.layers`
(the states sorted by depth) lets a sweep update each state once.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

#: The dtypes a config may name (``dtype: float64``): the one table of names to torch dtypes.
DTYPES: dict[str, torch.dtype] = {"float64": torch.float64, "float32": torch.float32}


Tensor = torch.Tensor

__all__ = ["TabularMDP", "Tensor", "as_tensor", "broadcast_batch", "probability_atol"]


def probability_atol(dtype: torch.dtype) -> float:
    """How far from 1 a row of probabilities made in ``dtype`` may sum (its rounding, with room).

    A table is checked at the precision it was *made* in: rows of a float32 table (seals' random
    MDPs are off 1 by up to 3e-8) stay valid when the MDP is stored in float64.
    """
    return 1e-4 if dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-8


def as_tensor(x: Any, name: str, *, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """Convert ``x`` (tensor, numpy array or nested list) to a tensor, naming ``name`` on failure."""
    if isinstance(x, Tensor):
        t = x
    else:
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name}: expected a tensor or array, got {type(x).__name__} ({err})") from err
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device if device is not None else t.device)
    return t


def broadcast_batch(a: tuple, b: tuple) -> tuple:
    """``torch.broadcast_shapes(a, b)`` for two batch shapes, without its overhead (hot paths)."""
    if a == b or not b:
        return tuple(a)
    if not a:
        return tuple(b)
    n = max(len(a), len(b))
    a, b = (1,) * (n - len(a)) + tuple(a), (1,) * (n - len(b)) + tuple(b)
    out = []
    for x, y in zip(a, b):
        if x != y and 1 not in (x, y):
            raise RuntimeError(f"shapes {a} and {b} do not broadcast")
        out.append(y if x == 1 else x)
    return tuple(out)


def _made_in(table: Any, default: torch.dtype) -> torch.dtype:
    """The floating dtype ``table`` (a tensor or an array) was made in; ``default`` for anything else."""
    dt = getattr(table, "dtype", None)
    if isinstance(dt, torch.dtype):
        return dt if dt.is_floating_point else default
    if isinstance(dt, np.dtype) and dt.kind == "f":
        return {2: torch.float16, 4: torch.float32}.get(dt.itemsize, torch.float64)
    return default


def _check_probabilities(p: Tensor, name: str, *, atol: float) -> None:
    if not torch.isfinite(p).all():
        idx = tuple(torch.nonzero(~torch.isfinite(p))[0].tolist())
        raise ValueError(f"{name}{list(idx)} is {p[idx].item()}: probabilities must be finite")
    if (p < 0).any():
        idx = tuple(torch.nonzero(p < 0)[0].tolist())
        raise ValueError(f"{name}{list(idx)} is {p[idx].item():.6g}: probabilities must be >= 0")


class TabularMDP:
    """A finite MDP without its reward: ``(S, A, T, gamma, P0, phi)`` plus optional terminal states.

    Args:
        transitions: ``(S, A, S')`` with ``transitions[s, a, s'] = T(s' | s, a)``; or ``None``
            when the sparse form ``next_states`` / ``next_probs`` is given instead.
        features: ``(S, d)`` state features ``phi(s)``.
        gamma: discount in ``[0, 1]``. ``gamma = 1`` (undiscounted) has finite values on any
            finite horizon, and on the infinite horizon only when the MDP is proper
            (:meth:`check_proper`, which the infinite-horizon solvers call).
        initial: ``(S,)`` start distribution ``P0``.
        terminal: optional boolean ``(S,)`` mask of absorbing zero-value states.
        next_states: ``(S, A, K)`` integer successor indices (sparse form).
        next_probs: ``(S, A, K)`` successor probabilities (sparse form).
        dtype: float dtype to store everything in (default: that of ``features`` if floating,
            else ``torch.get_default_dtype()``).
        device: device to store everything on (default: that of ``features``).
        atol: how far from 1 a row of ``T`` (and ``initial``) may sum; default
            :func:`probability_atol` of the coarser of the dtype the table was given in and the
            one it is stored in.
        renormalize: divide every row of ``T`` and ``initial`` by its sum after the check (rows
            off 1 within ``atol``, e.g. a float32 table stored in float64, then sum to 1 in the
            stored dtype). Off by default: nothing is changed silently.

    Raises:
        ValueError: naming the field, for wrong shapes, invalid probabilities, rows of ``T``
            that do not sum to 1 (naming ``(s, a)`` and the sum), non-finite features, gamma
            outside ``[0, 1]``, or an initial distribution that is negative or does not sum to 1.
    """

    def __init__(
        self,
        transitions: Any = None,
        features: Any = None,
        gamma: float = 0.99,
        initial: Any = None,
        terminal: Any = None,
        *,
        next_states: Any = None,
        next_probs: Any = None,
        dtype: torch.dtype | None = None,
        device: Any = None,
        atol: float | None = None,
        renormalize: bool = False,
    ) -> None:
        if features is None:
            raise ValueError("features: required, an (S, d) array of state features")
        feats = as_tensor(features, "features", device=device)
        if dtype is None:
            dtype = feats.dtype if feats.is_floating_point() else torch.get_default_dtype()
        if not dtype.is_floating_point:
            raise TypeError(f"dtype: expected a floating dtype, got {dtype}")
        device = feats.device if device is None else torch.device(device)
        feats = feats.to(dtype=dtype, device=device)
        if feats.dim() != 2:
            raise ValueError(f"features: expected shape (S, d), got {tuple(feats.shape)}")
        S, d = feats.shape
        if S == 0 or d == 0:
            raise ValueError(f"features: expected S >= 1 states and d >= 1 features, got shape {(S, d)}")
        if not torch.isfinite(feats).all():
            s, k = torch.nonzero(~torch.isfinite(feats))[0].tolist()
            raise ValueError(f"features[{s}, {k}] is {feats[s, k].item()}: features must be finite (no NaN/inf)")

        if (transitions is None) == (next_states is None):
            raise ValueError(
                "transitions: give exactly one of a dense (S, A, S) `transitions` tensor or the sparse pair "
                "`next_states` / `next_probs` (each (S, A, K))"
            )
        made_in = _made_in(transitions if transitions is not None else next_probs, dtype)
        if atol is None:  # the coarser of the precision it was made in and the one it is stored in
            atol = max(probability_atol(made_in), probability_atol(dtype))
            made_in = made_in if probability_atol(made_in) >= probability_atol(dtype) else dtype
        if transitions is not None:
            T = as_tensor(transitions, "transitions", dtype=dtype, device=device)
            if T.dim() != 3 or T.shape[0] != S or T.shape[2] != S:
                raise ValueError(
                    f"transitions: expected shape (S, A, S) = ({S}, A, {S}) to match features' S = {S}, "
                    f"got {tuple(T.shape)}"
                )
            _check_probabilities(T, "transitions", atol=atol)
            row_sums = T.sum(-1)
            self.transitions: Tensor | None = T
            self.next_states: Tensor | None = None
            self.next_probs: Tensor | None = None
        else:
            if next_probs is None:
                raise ValueError("next_probs: required with next_states, shape (S, A, K)")
            idx = as_tensor(next_states, "next_states", device=device)
            if idx.is_floating_point() or idx.dtype == torch.bool:
                raise TypeError(f"next_states: expected an integer tensor, got {idx.dtype}")
            idx = idx.long()
            P = as_tensor(next_probs, "next_probs", dtype=dtype, device=device)
            if idx.dim() != 3 or idx.shape[0] != S:
                raise ValueError(f"next_states: expected shape (S, A, K) with S = {S}, got {tuple(idx.shape)}")
            if P.shape != idx.shape:
                raise ValueError(
                    f"next_probs: expected the shape of next_states {tuple(idx.shape)}, got {tuple(P.shape)}"
                )
            if idx.numel() and (idx.min() < 0 or idx.max() >= S):
                raise ValueError(f"next_states: indices must lie in [0, {S}), got range [{idx.min()}, {idx.max()}]")
            _check_probabilities(P, "next_probs", atol=atol)
            row_sums = P.sum(-1)
            self.transitions = None
            self.next_states = idx
            self.next_probs = P
        bad = (row_sums - 1).abs() > atol
        if bad.any():
            s, a = torch.nonzero(bad)[0].tolist()
            field = "transitions" if transitions is not None else "next_probs"
            raise ValueError(f"{field}[{s}, {a}] sums to {row_sums[s, a].item():.10g}, expected 1 (within {atol:g}, "
                             f"the tolerance of {made_in}; pass atol= to change it)")
        if renormalize:
            if self.transitions is not None:
                self.transitions = T / row_sums.unsqueeze(-1)
            else:
                self.next_probs = P / row_sums.unsqueeze(-1)
        self.num_actions = int(row_sums.shape[1])
        if self.num_actions == 0:
            raise ValueError("transitions: expected at least one action, got A = 0")

        try:
            gamma = float(gamma)
        except (TypeError, ValueError) as err:
            raise ValueError(f"gamma: expected a number in [0, 1], got {gamma!r}") from err
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"gamma: expected a discount in [0, 1], got {gamma}")

        if initial is None:
            raise ValueError(f"initial: required, an ({S},) start distribution")
        p0 = as_tensor(initial, "initial", dtype=dtype, device=device)
        if p0.shape != (S,):
            raise ValueError(f"initial: expected shape ({S},), got {tuple(p0.shape)}")
        if not torch.isfinite(p0).all() or (p0 < 0).any():
            raise ValueError("initial: start probabilities must be finite and >= 0")
        if abs(p0.sum().item() - 1.0) > atol:
            raise ValueError(f"initial: sums to {p0.sum().item():.10g}, expected 1")
        if renormalize:
            p0 = p0 / p0.sum()

        if terminal is None:
            term = torch.zeros(S, dtype=torch.bool, device=device)
        else:
            term = as_tensor(terminal, "terminal", device=device)
            if term.shape != (S,):
                raise ValueError(f"terminal: expected a boolean mask of shape ({S},), got {tuple(term.shape)}")
            if term.dtype != torch.bool:
                if not ((term == 0) | (term == 1)).all():
                    raise ValueError("terminal: expected a boolean mask (values 0/1 or True/False)")
                term = term.bool()

        self.features = feats
        self.gamma = gamma
        self.initial = p0
        self.terminal = term
        self.nonterminal = (~term).to(dtype)
        self.features_masked = feats * self.nonterminal[:, None]

    # ------------------------------------------------------------------ sizes
    @property
    def num_states(self) -> int:
        return int(self.features.shape[0])

    @property
    def num_features(self) -> int:
        return int(self.features.shape[1])

    @property
    def dtype(self) -> torch.dtype:
        return self.features.dtype

    @property
    def device(self) -> torch.device:
        return self.features.device

    @property
    def is_sparse(self) -> bool:
        return self.transitions is None

    def __repr__(self) -> str:
        form = f"sparse K={self.next_states.shape[-1]}" if self.is_sparse else "dense"
        return (
            f"TabularMDP(S={self.num_states}, A={self.num_actions}, d={self.num_features}, gamma={self.gamma}, "
            f"terminal={int(self.terminal.sum())}, {form}, dtype={self.dtype}, device={self.device})"
        )

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> "TabularMDP":
        """A copy in another dtype and/or on another device."""
        kw: dict[str, Any] = dict(dtype=dtype or self.dtype, device=device or self.device)
        if self.dtype in (torch.float16, torch.bfloat16, torch.float32):
            # Rows valid at the source precision must stay valid when up-cast to float64.
            kw["atol"] = 1e-4
        if self.is_sparse:
            return TabularMDP(
                None, self.features, self.gamma, self.initial, self.terminal,
                next_states=self.next_states, next_probs=self.next_probs, **kw,
            )
        return TabularMDP(self.transitions, self.features, self.gamma, self.initial, self.terminal, **kw)

    def with_initial(self, initial: Any) -> "TabularMDP":
        """The same MDP with another start distribution ``(S,)``."""
        new = object.__new__(TabularMDP)
        new.__dict__.update(self.__dict__)
        p0 = as_tensor(initial, "initial", dtype=self.dtype, device=self.device)
        if p0.shape != (self.num_states,) or (p0 < 0).any() or abs(p0.sum().item() - 1) > 1e-6:
            raise ValueError(f"initial: expected a ({self.num_states},) probability vector")
        new.initial = p0
        return new

    # ------------------------------------------------------------ primitives
    def expect_next(self, values: Tensor) -> Tensor:
        """``sum_s' T(s'|s,a) values[..., s']`` for every ``(s, a)``.

        Args:
            values: ``(..., S)``.

        Returns:
            ``(..., S, A)``.
        """
        S, A = self.num_states, self.num_actions
        if self.transitions is not None:
            flat = values.reshape(-1, S)  # (B, S)
            out = flat @ self.transitions.reshape(S * A, S).T  # (B, S*A)
            return out.reshape(*values.shape[:-1], S, A)
        succ = self._successors()
        if succ is not None:  # deterministic: a gather, nothing to weigh
            return values.index_select(-1, succ).unflatten(-1, (S, A))
        nxt = values.index_select(-1, self.next_states.reshape(-1)).unflatten(-1, self.next_states.shape)
        return (nxt * self.next_probs).sum(-1)

    def push_forward(self, mass: Tensor) -> Tensor:
        """``sum_{s,a} mass[..., s, a] T(s'|s,a)``: where state-action mass goes next.

        Args:
            mass: ``(..., S, A)``.

        Returns:
            ``(..., S')``.
        """
        S, A = self.num_states, self.num_actions
        if self.transitions is not None:
            flat = mass.reshape(-1, S * A)
            return (flat @ self.transitions.reshape(S * A, S)).reshape(*mass.shape[:-2], S)
        batch = mass.shape[:-2]
        out = torch.zeros(*batch, S, dtype=mass.dtype, device=mass.device)
        succ = self._successors()
        if succ is not None:
            return out.index_add_(-1, succ, mass.reshape(*batch, S * A))
        contrib = (mass.unsqueeze(-1) * self.next_probs).reshape(*batch, -1)  # (..., S*A*K)
        return out.index_add_(-1, self.next_states.reshape(-1), contrib)

    def policy_matrix(self, policy: Tensor) -> Tensor:
        """Dense ``P_pi[s, s'] = sum_a pi(a|s) T(s'|s,a)`` with terminal rows zeroed.

        Only for small MDPs (it is ``(..., S, S)``). Args: policy ``(..., S, A)``.
        """
        S = self.num_states
        if self.transitions is not None:
            P = torch.einsum("...sa,sat->...st", policy, self.transitions)
        else:
            P = torch.zeros(*policy.shape[:-2], S, S, dtype=policy.dtype, device=policy.device)
            contrib = policy[..., None] * self.next_probs  # (..., S, A, K)
            index = self.next_states.expand(*policy.shape[:-2], -1, -1, -1)
            P = P.scatter_add_(-1, index.reshape(*policy.shape[:-2], S, -1), contrib.reshape(*policy.shape[:-2], S, -1))
        return P * self.nonterminal[:, None]

    def dense_transitions(self) -> Tensor:
        """The ``(S, A, S)`` transition tensor (built from the sparse form if needed; small MDPs only)."""
        if self.transitions is not None:
            return self.transitions
        S, A = self.num_states, self.num_actions
        T = torch.zeros(S, A, S, dtype=self.dtype, device=self.device)
        return T.scatter_add_(-1, self.next_states, self.next_probs)

    def is_deterministic(self) -> bool:
        """Whether every ``(s, a)`` has a single successor with probability 1."""
        probs = self.transitions if self.transitions is not None else self.next_probs
        return bool((probs.amax(-1) > 1 - 1e-9).all())

    # ------------------------------------------------------------- structure
    # Facts about the transition graph that the solvers exploit, computed once on first use and
    # cached on the instance (the arrays of a TabularMDP are not meant to be changed in place).

    #: Longest trajectory (in steps) that :attr:`depth` looks for before it gives up (``None``).
    DEPTH_LIMIT = 4096

    @property
    def depth(self) -> int | None:
        """The most steps any trajectory takes before it enters a terminal state; ``None`` if unbounded.

        ``None`` when some trajectory can stay among non-terminal states forever (a cycle with
        positive probability), or takes more than :attr:`DEPTH_LIMIT` steps. When ``depth = D`` is
        an integer, ``P_pi^(D+1) = 0`` for every policy (terminal rows zeroed), so ``D`` sweeps of
        (soft) value iteration or policy evaluation from zero are *exact*: the solvers then run
        exactly ``D`` sweeps with no convergence test, and on the sparse form each state is
        updated once, in order of its depth. The car world has ``depth = rows``.
        """
        if "_depth" not in self.__dict__:
            self._find_depths()
        return self._depth

    def state_depths(self) -> Tensor | None:
        """``(S,)`` long: steps from each state to a terminal state along the longest path (0 at terminals).

        ``None`` when :attr:`depth` is ``None``.
        """
        if "_depth" not in self.__dict__:
            self._find_depths()
        return self._state_depth

    def _reaches(self, mask: Tensor, support: Tensor | None) -> Tensor:
        """``(S,)`` bool: states with some action and successor of positive probability in ``mask``.

        ``support``: the successors with positive probability, flattened (sparse form only).
        """
        S, A = self.num_states, self.num_actions
        if self.transitions is not None:
            hit = (self.transitions.reshape(S * A, S) @ mask.to(self.dtype)).reshape(S, A) > 0
            return hit.any(-1)
        padded = torch.cat([mask, mask.new_zeros(1)])
        return padded.index_select(0, support).reshape(S, -1).any(-1)

    @torch.no_grad()
    def _find_depths(self) -> None:
        # alive_k: states from which some path of k steps visits only non-terminal states at
        # steps 0 .. k-1 (P_pi^k has a non-zero row there). The sets shrink; the first empty one
        # gives the depth, a repeated non-empty one proves a cycle.
        nonterminal = ~self.terminal
        support = None
        if self.is_sparse:  # padding slots (probability 0) point at a state that can never be reached
            support = self._successors()
            if support is None:  # probability-0 slots point one past the end, at a state never alive
                support = torch.where(self.next_probs > 0, self.next_states, self.num_states).reshape(-1)
        alive = nonterminal.clone()
        depth_of = torch.zeros(self.num_states, dtype=torch.long, device=self.device)
        depth = None
        for k in range(self.DEPTH_LIMIT + 1):
            if not bool(alive.any()):
                depth = k
                break
            depth_of += alive
            nxt = nonterminal & self._reaches(alive, support)
            if torch.equal(nxt, alive):
                break
            alive = nxt
        self._depth = depth
        self._state_depth = depth_of if depth is not None else None

    def _stays_within(self, mask: Tensor) -> Tensor:
        """``(S, A)`` bool: whether every successor of ``(s, a)`` with positive probability is in ``mask``."""
        if self.transitions is not None:
            return ~((self.transitions > 0) & ~mask).any(-1)
        return ~((self.next_probs > 0) & ~mask[self.next_states]).any(-1)

    @torch.no_grad()
    def improper_states(self) -> Tensor:
        """``(S,)`` bool: the non-terminal states from which some policy never reaches a terminal state.

        The largest set ``X`` of non-terminal states in which every state has an action whose
        successors all lie in ``X`` (removing, until none is left, states whose every action can
        leave it). Empty exactly when the MDP is *proper*: every policy reaches a terminal state
        with probability 1, so undiscounted (``gamma = 1``) values are finite on the infinite
        horizon. A bounded :attr:`depth` implies it. Cached.
        """
        if "_improper" not in self.__dict__:
            X = ~self.terminal
            if self.depth is not None:
                X = torch.zeros_like(X)
            while bool(X.any()):
                keep = X & self._stays_within(X).any(-1)
                if torch.equal(keep, X):
                    break
                X = keep
            self._improper = X
        return self._improper

    def check_proper(self, what: str = "gamma = 1 on an infinite horizon") -> None:
        """Raise ``ValueError`` unless the MDP is proper (:meth:`improper_states` is empty).

        The message names a state, an action that keeps every trajectory away from the terminal
        states, and the cycle that trajectories then run around.
        """
        if self.__dict__.get("_proper"):
            return
        X = self.improper_states()
        if not bool(X.any()):
            self._proper = True
            return
        stay = self._stays_within(X) & X[:, None]  # (S, A): actions that never leave X
        s0 = int(torch.nonzero(X)[0])
        path, seen, s = [], {}, s0
        while s not in seen:  # follow one kept action and its first successor until a state repeats
            seen[s] = len(path)
            path.append(s)
            a = int(torch.nonzero(stay[s])[0])
            if self.transitions is not None:
                s = int(torch.nonzero(self.transitions[s, a] > 0)[0])
            else:
                s = int(self.next_states[s, a][self.next_probs[s, a] > 0][0])
        cycle = path[seen[s]:] + [s]
        a0 = int(torch.nonzero(stay[s0])[0])
        raise ValueError(
            f"{what}: the MDP is not proper (values would be infinite): from state {s0}, action {a0} (and a policy "
            f"that keeps to such actions) never reaches a terminal state, running around the cycle "
            f"{' -> '.join(map(str, cycle))}; use a finite horizon, gamma < 1, or make those states reach a terminal state"
        )

    def deterministic_successors(self) -> Tensor | None:
        """``(S*A,)`` the single successor of every ``(s, a)`` when the sparse form is deterministic, else ``None``."""
        return self._successors()

    def _successors(self) -> Tensor | None:
        """``(S*A,)`` the single successor of every ``(s, a)`` when the sparse form is deterministic."""
        if "_succ" not in self.__dict__:
            succ = None
            if self.next_probs is not None:
                one = self.next_probs == 1
                if bool(((one | (self.next_probs == 0)).all() & (one.sum(-1) == 1).all())):
                    succ = self.next_states.gather(-1, one.to(torch.uint8).argmax(-1, keepdim=True)).reshape(-1)
            self._succ = succ
        return self._succ
