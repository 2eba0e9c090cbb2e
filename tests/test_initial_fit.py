"""The initial fit without torch.optim: batched Newton MCE-IRL (learners.batch_mce_irl_newton).

Checked against autograd (its gradient and Hessian), against torch.optim's L-BFGS run to a tight
tolerance (the optimiser it replaced), batched against one run at a time, and for staying in the
identifiable subspace that L-BFGS from 0 stays in.
"""

import pytest
import torch

from torch_aitl.envs import make_car_world
from torch_aitl.learners import (
    _mce_newton_parts,
    batch_mce_irl_damped,
    batch_mce_irl_lbfgs,
    batch_mce_irl_newton,
    mce_log_likelihood,
    policy_stats,
    pretrain_linear,
)
from torch_aitl.targets import fisher_matrix, identifiable_projector, make_target


@pytest.fixture(scope="module")
def car():
    torch.set_default_dtype(torch.float64)
    world = make_car_world(seed=0)
    return world, make_target(world.mdp, world.true_weights, expert="soft", scale=10.0)


def _start_weights(mdp, starts, w):
    return torch.zeros(mdp.num_states).index_add_(0, starts, w)


def test_gradient_and_hessian_equal_autograd_of_the_log_likelihood(car):
    world, tgt = car
    mdp = world.mdp
    starts = world.task_starts([0, 2, 5]).reshape(-1)
    w = torch.tensor([0.5, 0.2, 0.3])
    mu_demo = tgt.mu_expert[starts]
    lam = torch.randn(mdp.num_features, generator=torch.Generator().manual_seed(1))
    f, g, H = _mce_newton_parts(mdp, lam[None], (w[:, None] * mu_demo).sum(0)[None], _start_weights(mdp, starts, w))
    x = lam.clone().requires_grad_()
    ll = mce_log_likelihood(mdp, x, mu_demo, starts, w)
    (grad,) = torch.autograd.grad(ll, x)
    torch.testing.assert_close(f[0], ll.detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(g[0], grad, rtol=0, atol=1e-12)
    # The Hessian of -ll is the Fisher matrix d mu^{pi, start} / d lambda (autograd's Jacobian).
    torch.testing.assert_close(H[0], fisher_matrix(mdp, lam, _start_weights(mdp, starts, w)), rtol=0, atol=1e-11)


def _fit_of(car, tasks, fit):
    """The expert's demonstrations from ``tasks``' start states, ``fit``'s lambda for them, and a
    function giving the log-likelihood's gradient and Hessian (equal weights) at any lambda."""
    world, tgt = car
    mdp = world.mdp
    starts = world.task_starts(tasks).reshape(-1)
    mu = tgt.mu_expert[starts]
    start_w = _start_weights(mdp, starts, torch.full((len(starts),), 1 / len(starts)))

    def parts(lam):
        _, g, H = _mce_newton_parts(mdp, lam[None], mu.mean(0)[None], start_w)
        return g, H

    return mdp, starts, mu, fit(mdp, mu, starts), parts


@pytest.mark.parametrize("tasks", [[0], [0, 1, 2, 3], [0, 1, 2, 3, 4, 5]])
def test_newton_reaches_the_optimum_that_lbfgs_approaches(car, tasks):
    mdp, starts, mu, lam, parts = _fit_of(car, tasks, batch_mce_irl_newton)
    g, H = parts(lam)
    assert g.abs().max() < 1e-11
    ref = batch_mce_irl_lbfgs(mdp, mu, starts)  # torch.optim, the optimiser this replaces
    g_ref, _ = parts(ref)
    # Same optimum: L-BFGS stops at |g| ~ 1e-9, and the log-likelihood is strongly concave on the
    # identifiable subspace (smallest nonzero curvature c), so its point lies within |g| / c of the
    # maximiser (2x for the curvature's change along the way); in practice ~1e-8 relative.
    evals = torch.linalg.eigvalsh(H[0])
    c = evals[evals > 1e-9 * evals.max()].min()
    assert (lam - ref).norm() <= 2 * g_ref.norm() / c
    assert (lam - ref).norm() <= 1e-7 * ref.norm()


def test_batched_runs_equal_each_run_fitted_alone_and_stay_identifiable(car):
    world, tgt = car
    mdp = world.mdp
    starts = world.task_starts([0, 1, 2, 3]).reshape(-1)
    gen = torch.Generator().manual_seed(3)
    # Three runs with different demonstrations (mixtures of the expert's and the uniform policy's
    # feature expectations, as a noisy demonstrator's) and initial points.
    mu_uniform = policy_stats(mdp, torch.zeros(1, mdp.num_states)).mu[0, starts]
    a = 0.3 * torch.rand(3, len(starts), 1, generator=gen)
    mu = (1 - a) * tgt.mu_expert[starts] + a * mu_uniform
    P = identifiable_projector(fisher_matrix(mdp, tgt.lam_star))
    lam0 = 0.3 * torch.randn(3, mdp.num_features, generator=gen) @ P
    batched = batch_mce_irl_newton(mdp, mu, starts, lam0=lam0, tol=1e-13)
    alone = torch.stack([batch_mce_irl_newton(mdp, mu[r], starts, lam0=lam0[r], tol=1e-13) for r in range(3)])
    torch.testing.assert_close(batched, alone, rtol=0, atol=1e-10)
    # Never along the directions that change no policy: the result minus lam0 lies in P's range.
    torch.testing.assert_close((batched - lam0) @ P, batched - lam0, rtol=0, atol=1e-9)


def test_pretrain_default_is_newton_and_agrees_with_the_lbfgs_and_damped_methods(car):
    world, tgt = car
    starts = world.task_starts([0, 1, 2, 3]).reshape(-1)
    new = pretrain_linear(world.mdp, tgt, starts, runs=2)
    old = pretrain_linear(world.mdp, tgt, starts, runs=2, method="lbfgs")
    assert (new - old).norm() <= 1e-8 * old.norm()  # L-BFGS's own stopping error (tol 1e-9 on |g|)
    damped = pretrain_linear(world.mdp, tgt, starts, runs=2, method="damped")  # learner.init.method=damped
    assert (new - damped).norm() <= 1e-8 * new.norm()


@pytest.mark.parametrize("tasks", [[0], [0, 1, 2, 3]])
def test_damped_newton_reaches_the_same_optimum_as_newton(car, tasks):
    mdp, starts, mu, lam, parts = _fit_of(car, tasks, batch_mce_irl_damped)
    g, _ = parts(lam)
    assert g.abs().max() <= 1e-9
    ref = batch_mce_irl_newton(mdp, mu, starts)
    assert (lam - ref).norm() <= 1e-6 * ref.norm()


def test_bad_shapes_are_refused_by_name(car):
    world, tgt = car
    starts = world.task_starts([0, 1]).reshape(-1)
    with pytest.raises(ValueError, match="mu_demo"):
        batch_mce_irl_newton(world.mdp, tgt.mu_expert[starts][:, :3], starts)
    with pytest.raises(ValueError, match="mu_demo, lam0: expected one fit"):
        batch_mce_irl_damped(world.mdp, tgt.mu_expert[starts][None], starts)
