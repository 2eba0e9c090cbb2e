"""Reward modules and their batched functional form: values, derivatives, configuration."""

import pytest
import torch
from torch import nn

from torch_aitl.envs import make_car_world
from torch_aitl.rewards import FunctionalReward, LinearReward, make_reward_model

MLP_SPEC = {"_target_": "torch_aitl.rewards.MLPReward", "hidden": [6, 5], "activation": "tanh"}


class QuadraticReward(nn.Module):
    """A user's own reward, plugged in through ``_target_``: ``<w, phi> + (<u, phi>)^2``."""

    def __init__(self, num_features: int, scale: float = 1.0):
        super().__init__()
        self.w = nn.Parameter(scale * torch.linspace(-1, 1, num_features))
        self.u = nn.Parameter(torch.ones(num_features) / num_features)

    def forward(self, features):
        return features @ self.w + (features @ self.u) ** 2


class StateNormalisedReward(nn.Module):
    """Mixes states (subtracts the mean over them): must not be evaluated on distinct rows only."""

    def __init__(self, num_features: int):
        super().__init__()
        self.w = nn.Parameter(torch.arange(num_features, dtype=torch.float64))

    def forward(self, features):
        r = features @ self.w
        return r - r.mean()


@pytest.fixture(scope="module")
def mdp():
    return make_car_world(seed=0).mdp


def _fn(mdp, spec=MLP_SPEC, seed=0):
    return FunctionalReward(make_reward_model(spec, mdp.num_features, seed=seed), mdp)


def _thetas(fn, R=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return fn.theta0 + 0.3 * torch.randn(R, fn.num_params, generator=g)


def test_linear_module_is_the_linear_reward(mdp):
    fn = FunctionalReward(LinearReward(mdp.num_features), mdp)
    lam = torch.randn(4, mdp.num_features, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(fn(lam), lam @ mdp.features_masked.T, rtol=0, atol=1e-14)
    torch.testing.assert_close(fn.jacobian(lam), mdp.features_masked.expand(4, -1, -1), rtol=0, atol=0)
    torch.testing.assert_close(fn.gram(lam)[0], mdp.features_masked @ mdp.features_masked.T, rtol=0, atol=1e-13)
    assert fn.num_params == mdp.num_features and (fn.theta0 == 0).all()


def test_batched_call_equals_a_loop_and_terminal_reward_is_zero(mdp):
    fn = _fn(mdp)
    theta = _thetas(fn)
    loop = torch.stack([_load(fn, t)(mdp.features_masked) for t in theta])
    torch.testing.assert_close(fn(theta), loop * mdp.nonterminal, rtol=0, atol=1e-13)
    assert (fn(theta)[:, mdp.terminal] == 0).all()


def _load(fn, theta):
    m = make_reward_model(MLP_SPEC, fn.features.shape[1])
    torch.nn.utils.vector_to_parameters(theta, m.parameters())
    return m


def test_vjp_jvp_jacobian_and_gram_agree_with_plain_autograd(mdp):
    fn = _fn(mdp)
    theta = _thetas(fn, R=2)
    g = torch.Generator().manual_seed(2)
    u = torch.randn(2, mdp.num_states, generator=g)
    v = torch.randn(2, fn.num_params, generator=g)
    J = torch.stack([torch.autograd.functional.jacobian(fn.single, t) for t in theta])  # (R, S, P), the slow way
    torch.testing.assert_close(fn.jacobian(theta), J, rtol=0, atol=1e-12)
    torch.testing.assert_close(fn.vjp(theta, u), torch.einsum("rsp,rs->rp", J, u), rtol=0, atol=1e-11)
    torch.testing.assert_close(fn.jvp(theta, v), torch.einsum("rsp,rp->rs", J, v), rtol=0, atol=1e-11)
    torch.testing.assert_close(fn.gram(theta), J @ J.transpose(-1, -2), rtol=0, atol=1e-11)


def test_distinct_feature_rows_are_evaluated_once_and_mixing_modules_are_detected(mdp):
    fn = _fn(mdp)
    assert fn.rowwise and fn.unique_features.shape[0] < mdp.num_states // 5
    mixing = FunctionalReward(StateNormalisedReward(mdp.num_features), mdp)
    assert not mixing.rowwise
    r = mdp.features_masked @ mixing.theta0
    torch.testing.assert_close(mixing(mixing.theta0), (r - r.mean()) * mdp.nonterminal)
    J = torch.autograd.functional.jacobian(mixing.single, mixing.theta0)
    torch.testing.assert_close(mixing.gram(mixing.theta0[None])[0], J @ J.T)


def test_seeded_initialisation_is_reproducible_and_leaves_the_global_stream_alone(mdp):
    torch.manual_seed(123)
    before = torch.rand(3)
    torch.manual_seed(123)
    a = _fn(mdp, seed=5).theta0
    after = torch.rand(3)
    b, c = _fn(mdp, seed=5).theta0, _fn(mdp, seed=6).theta0
    assert torch.equal(before, after)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.numel() == 10 * 6 + 6 + 6 * 5 + 5 + 5 + 1


def test_mlp_options_and_a_users_own_module_through_target(mdp):
    relu = make_reward_model({**MLP_SPEC, "activation": "relu", "hidden": [4]}, 10)
    assert isinstance(relu.net[1], nn.ReLU)
    zero = FunctionalReward(make_reward_model({**MLP_SPEC, "zero_output": True}, 10), mdp)
    assert (zero(zero.theta0) == 0).all()
    own = FunctionalReward(make_reward_model({"_target_": f"{__name__}.QuadraticReward", "scale": 2.0}, 10), mdp)
    phi = mdp.features_masked
    w, u = 2.0 * torch.linspace(-1, 1, 10), torch.ones(10) / 10
    torch.testing.assert_close(own(own.theta0), (phi @ w + (phi @ u) ** 2) * mdp.nonterminal)
    assert own.num_params == 20


@pytest.mark.parametrize(
    "spec, match",
    [({"hidden": [4]}, "_target_"), ({**MLP_SPEC, "activation": "cosine"}, "activation"),
     ({**MLP_SPEC, "hidden": [0]}, "hidden"), ({"_target_": "torch_aitl.rewards.NoSuchReward"}, "could not build"),
     ({"_target_": "collections.OrderedDict"}, "could not build|not a torch.nn.Module")],
)
def test_bad_reward_models_are_rejected(spec, match):
    with pytest.raises(ValueError, match=match):
        make_reward_model(spec, 10)


def test_a_module_with_the_wrong_output_shape_is_rejected(mdp):
    with pytest.raises(ValueError, match="expected \\(161,\\)"):
        FunctionalReward(nn.Linear(10, 2), mdp)
