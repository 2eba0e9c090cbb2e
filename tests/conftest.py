"""Shared test settings and MDP builders (import the builders with ``from conftest import ...``)."""

import pytest
import torch

from torch_aitl import TabularMDP
from torch_aitl.app.config import register

register()  # the schemas in Hydra's ConfigStore, for the tests that compose configs as the commands do

# The suite is many small tensor ops: one intra-op thread is faster and immune to oversubscription
# when other processes share the cores.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _float64_default():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def random_mdp(S=6, A=3, d=3, gamma=0.9, terminal=(), seed=0, *, sparse=False, thin=0.0):
    """A random stochastic MDP with cycles (float64); ``terminal`` lists absorbing states.

    ``thin``: transition probabilities below it (before normalising) are set to 0, so that the
    successor lists are genuinely sparse (every row keeps state 0 as a successor). ``sparse``:
    the successor form, every state listed as a successor (zeros included).
    """
    g = torch.Generator().manual_seed(seed)
    T = torch.rand(S, A, S, generator=g, dtype=torch.float64) ** 3
    T[T < thin] = 0.0
    T[:, :, 0] += 1e-2  # no empty rows
    T = T / T.sum(-1, keepdim=True)
    term = torch.zeros(S, dtype=torch.bool)
    for s in terminal:
        term[s] = True
        T[s] = 0.0
        T[s, :, s] = 1.0
    phi = torch.randn(S, d, generator=g, dtype=torch.float64)
    p0 = torch.rand(S, generator=g, dtype=torch.float64)
    p0 = p0 / p0.sum()
    if not sparse:
        return TabularMDP(T, phi, gamma, p0, term)
    idx = torch.arange(S).expand(S, A, S)
    return TabularMDP(None, phi, gamma, p0, term, next_states=idx, next_probs=T)


def random_dag(S=12, A=3, K=3, d=4, gamma=0.9, seed=0, terminals=(10, 11)):
    """A random stochastic MDP whose non-terminal states only move to higher-numbered states
    (so its depth is bounded), in the sparse form with K slots, some padded with probability 0."""
    g = torch.Generator().manual_seed(seed)
    nxt = torch.zeros(S, A, K, dtype=torch.long)
    prob = torch.zeros(S, A, K, dtype=torch.float64)
    for s in range(S):
        for a in range(A):
            if s in terminals:
                nxt[s, a] = s
                prob[s, a, 0] = 1.0
                continue
            nxt[s, a] = torch.randint(s + 1, S, (K,), generator=g)
            p = torch.rand(K, generator=g, dtype=torch.float64)
            if a == 1 and K > 1:
                p[-1] = 0.0  # a padding slot
            prob[s, a] = p / p.sum()
    term = torch.zeros(S, dtype=torch.bool)
    term[list(terminals)] = True
    p0 = torch.rand(S, generator=g, dtype=torch.float64)
    return TabularMDP(None, torch.randn(S, d, generator=g, dtype=torch.float64), gamma, p0 / p0.sum(), term,
                      next_states=nxt, next_probs=prob)


# ------------------------------------------------------------------ real train.py processes


def wait_for_checkpoint(path, step, proc, timeout=240):
    """Block until the checkpoint at ``path`` holds ``step`` or later, while ``proc`` still runs."""
    import time

    from torch_aitl.app.checkpoints import load_checkpoint

    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if path.exists():
            try:
                if load_checkpoint(str(path))["step"] >= step:
                    return
            except ValueError:
                pass  # being replaced right now
        time.sleep(0.05)
    raise AssertionError(f"no checkpoint at step >= {step} in {path} (exit {proc.poll()})")
