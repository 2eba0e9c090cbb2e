"""Property-based tests (hypothesis) of planning and evaluation over random small MDPs.

MDPs: S in 2..8, A in 1..4, stochastic transitions (rows drawn with many exact zeros, so
deterministic and sparse rows come up too), random terminal masks, gamma in [0, 0.95].
"""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from torch_aitl import TabularMDP, feature_expectations, soft_value_iteration, value_iteration

SETTINGS = settings(max_examples=25, deadline=None)
unit = st.floats(0.0, 1.0, allow_nan=False, width=32)
signed = st.floats(-3.0, 3.0, allow_nan=False, width=32)


@st.composite
def mdps(draw, *, sparse=None):
    S, A = draw(st.integers(2, 8)), draw(st.integers(1, 4))
    d = draw(st.integers(1, 3))
    raw = draw(hnp.arrays(np.float64, (S, A, S), elements=unit))
    raw = np.where(raw < 0.5, 0.0, raw)  # many exact zeros
    empty = raw.sum(-1, keepdims=True) == 0
    raw = np.where(empty, np.eye(S)[:, None, :], raw)  # an empty row becomes a self-loop
    T = raw / raw.sum(-1, keepdims=True)
    phi = draw(hnp.arrays(np.float64, (S, d), elements=signed))
    terminal = draw(hnp.arrays(np.bool_, S))
    p0 = draw(hnp.arrays(np.float64, S, elements=unit)) + 1e-3
    gamma = draw(st.floats(0.0, 0.95))
    if sparse is None:
        sparse = draw(st.booleans())
    if sparse:
        # Successors in a shuffled order, padded: the sparse form is not just the dense one.
        order = np.argsort(draw(hnp.arrays(np.float64, (S, A, S), elements=unit)), axis=-1)
        return TabularMDP(
            None, phi, gamma, p0 / p0.sum(), terminal,
            next_states=torch.from_numpy(order), next_probs=torch.from_numpy(np.take_along_axis(T, order, -1)),
        )
    return TabularMDP(T, phi, gamma, p0 / p0.sum(), terminal)


def rewards(mdp, batch=()):
    return hnp.arrays(np.float64, (*batch, mdp.num_states), elements=signed).map(torch.from_numpy)


@SETTINGS
@given(data=st.data())
def test_policies_are_distributions(data):
    mdp = data.draw(mdps())
    r = data.draw(rewards(mdp))
    soft, hard = soft_value_iteration(mdp, r), value_iteration(mdp, r)
    for res in (soft, hard):
        assert (res.policy >= 0).all()
        torch.testing.assert_close(res.policy.sum(-1), torch.ones(mdp.num_states))
    torch.testing.assert_close(soft.log_policy.exp(), soft.policy)
    assert (soft.V[mdp.terminal] == 0).all()


@SETTINGS
@given(data=st.data())
def test_feature_expectations_satisfy_the_bellman_equation(data):
    mdp = data.draw(mdps())
    policy = soft_value_iteration(mdp, data.draw(rewards(mdp))).policy
    mu = feature_expectations(mdp, policy)
    # mu = phi + gamma P_pi mu, terminal rows 0 (P_pi written out the slow, obvious way).
    T = mdp.dense_transitions()
    P_pi = torch.einsum("sa,sat->st", policy, T) * mdp.nonterminal[:, None]
    torch.testing.assert_close(mu, mdp.features_masked + mdp.gamma * P_pi @ mu, atol=1e-9, rtol=1e-9)
    if mdp.is_sparse:
        torch.testing.assert_close(feature_expectations(mdp, policy, method="dense"), mu, atol=1e-9, rtol=1e-9)
    else:
        torch.testing.assert_close(feature_expectations(mdp, policy, method="iterative"), mu, atol=1e-8, rtol=1e-8)


@SETTINGS
@given(data=st.data())
def test_batched_soft_vi_equals_one_by_one(data):
    mdp = data.draw(mdps())
    B = data.draw(st.integers(1, 4))
    r = data.draw(rewards(mdp, (B,)))
    batched = soft_value_iteration(mdp, r)
    for b in range(B):
        single = soft_value_iteration(mdp, r[b])
        torch.testing.assert_close(batched.V[b], single.V, atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(batched.policy[b], single.policy, atol=1e-9, rtol=1e-9)
    mu = feature_expectations(mdp, batched.policy)
    for b in range(B):
        torch.testing.assert_close(mu[b], feature_expectations(mdp, batched.policy[b]), atol=1e-9, rtol=1e-9)


@SETTINGS
@given(data=st.data(), state_action=st.booleans())
def test_implicit_and_unroll_gradients_agree(data, state_action):
    mdp = data.draw(mdps())
    shape = (mdp.num_states, mdp.num_actions) if state_action else (mdp.num_states,)
    r0 = torch.from_numpy(data.draw(hnp.arrays(np.float64, shape, elements=signed)))
    weight = torch.from_numpy(data.draw(hnp.arrays(np.float64, (mdp.num_states, mdp.num_actions), elements=signed)))
    grads = []
    for grad in ("implicit", "unroll"):
        r = r0.clone().requires_grad_()
        res = soft_value_iteration(mdp, r, state_action=state_action, grad=grad)
        # A loss through V and through the policy (Q and log_policy are one backup of V).
        loss = (mdp.initial * res.V).sum() + (weight * res.log_policy).sum()
        grads.append(torch.autograd.grad(loss, r)[0])
    torch.testing.assert_close(grads[0], grads[1], atol=1e-7, rtol=1e-7)


@pytest.mark.parametrize("sparse", [False, True])
@SETTINGS
@given(data=st.data())
def test_soft_vi_is_a_fixed_point(sparse, data):
    mdp = data.draw(mdps(sparse=sparse))
    r = data.draw(rewards(mdp))
    res = soft_value_iteration(mdp, r)
    # V(s) = logsumexp_a [r(s) + gamma sum_s' T(s'|s,a) V(s')], written with the dense T.
    Q = r[:, None] * mdp.nonterminal[:, None] + mdp.gamma * torch.einsum("sat,t->sa", mdp.dense_transitions(), res.V)
    torch.testing.assert_close(res.V, torch.logsumexp(Q, -1) * mdp.nonterminal, atol=1e-9, rtol=1e-9)
