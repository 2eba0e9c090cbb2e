"""The project's flagship check: autograd of the causal log-likelihood through soft value
iteration equals MCE-IRL's closed-form gradient mu^xi - mu^{pi_lambda, s0} (NOTES.md, note 6)."""

import pytest
import torch

from torch_aitl import (
    causal_log_likelihood,
    discounted_feature_counts,
    expected_causal_log_likelihood,
    feature_expectations,
    sample_trajectories,
    soft_value_iteration,
)
from torch_aitl.envs import make_car_world


@pytest.mark.parametrize("grad", ["implicit", "unroll"])
def test_car_world_loglik_gradient_equals_closed_form(grad):
    world = make_car_world(seed=3)
    mdp = world.mdp
    gen = torch.Generator().manual_seed(0)
    lam_true = 10 * world.true_weights
    expert = soft_value_iteration(mdp, world.reward(lam_true)).policy
    starts = world.start_states.repeat(3)
    demos = sample_trajectories(mdp, expert, starts, horizon=world.horizon + 1, generator=gen)

    lam = (0.3 * torch.randn(10, generator=gen)).requires_grad_()
    res = soft_value_iteration(mdp, lam @ mdp.features_masked.T, grad=grad)
    loglik = causal_log_likelihood(res.log_policy, demos, mdp.gamma).sum()
    (auto,) = torch.autograd.grad(loglik, lam)

    mu_xi = discounted_feature_counts(mdp, demos)
    mu_pi = feature_expectations(mdp, res.policy.detach())[demos.start_states]
    closed = (mu_xi - mu_pi).sum(0)
    torch.testing.assert_close(auto, closed, atol=1e-8, rtol=0)
