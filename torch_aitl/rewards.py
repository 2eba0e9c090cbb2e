"""Reward models: ``torch.nn.Module`` s mapping state features ``(S, d)`` to rewards ``(S,)``.

* :class:`LinearReward`: the paper's ``R(s) = <lambda, phi(s)>``.
* :class:`MLPReward`: a multilayer perceptron on the features (configurable widths, activation).
* :class:`QuadraticReward`: ``R(s) = <a, phi(s)> + <b, phi(s)>^2``, the curriculum paper's learner.
* Any other module with the same call signature ``module(features (S, d)) -> (S,)`` works: name
  it in the config with ``_target_`` (see :func:`make_reward_model`).

Learners and teachers never touch the module's own parameters. :class:`FunctionalReward` turns a
module into a pure function of one flat parameter vector ``theta (P,)`` and batches it over
parameter sets ``(R, P)`` with ``torch.func`` (``functional_call`` under ``vmap``), so ``R`` runs
of an MLP are one batched program. It also gives the three derivatives the neural learner and the
assistive teacher need, each batched over runs and free of loops over states:

* :meth:`FunctionalReward.vjp`: ``J^T u`` (the learner's update direction), one VJP;
* :meth:`FunctionalReward.jvp`: ``J v`` (a direction in parameter space seen over states), one JVP;
* :meth:`FunctionalReward.gram`: ``J J^T`` ``(R, S, S)``, the Gram matrix (empirical neural
  tangent kernel over states) that scores a whole pool of demonstrations at once.

Here ``J = dR_theta / dtheta`` is the ``(S, P)`` Jacobian of the rewards of all states.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import nn
from torch.func import functional_call, jacrev, jvp, vjp, vmap

from .mdp import TabularMDP, Tensor

__all__ = ["ACTIVATIONS", "LinearReward", "MLPReward", "QuadraticReward", "ConvReward", "FunctionalReward", "make_reward_model"]

ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "softplus": nn.Softplus,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
    "sigmoid": nn.Sigmoid,
}


class LinearReward(nn.Module):
    """``R(s) = <weight, phi(s)>``: the paper's learner as a module (one ``(d,)`` parameter, initially 0).

    Args:
        num_features: ``d``.
    """

    def __init__(self, num_features: int) -> None:
        super().__init__()
        if num_features < 1:
            raise ValueError(f"num_features: expected >= 1, got {num_features}")
        self.weight = nn.Parameter(torch.zeros(num_features))

    def forward(self, features: Tensor) -> Tensor:
        """``features (..., S, d)`` -> ``(..., S)``."""
        return features @ self.weight


class MLPReward(nn.Module):
    """``R(s) = MLP(phi(s))``: hidden layers of the given widths, a scalar output.

    Args:
        num_features: ``d``.
        hidden: widths of the hidden layers (``[]`` gives an affine reward ``<w, phi> + b``).
        activation: one of :data:`ACTIVATIONS`.
        bias: whether the layers have biases.
        zero_output: initialise the output layer to zero, so the initial reward is 0 everywhere
            (the uniform policy, as the linear learner's ``lambda = 0``).
    """

    def __init__(self, num_features: int, hidden: Sequence[int] = (32, 32), activation: str = "tanh", *,
                 bias: bool = True, zero_output: bool = False) -> None:
        super().__init__()
        if num_features < 1:
            raise ValueError(f"num_features: expected >= 1, got {num_features}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"reward.model.activation: unknown {activation!r}; expected one of {sorted(ACTIVATIONS)}")
        widths = [int(h) for h in hidden]
        if any(h < 1 for h in widths):
            raise ValueError(f"reward.model.hidden: expected positive widths, got {list(hidden)}")
        layers: list[nn.Module] = []
        prev = num_features
        for h in widths:
            layers += [nn.Linear(prev, h, bias=bias), ACTIVATIONS[activation]()]
            prev = h
        out = nn.Linear(prev, 1, bias=bias)
        if zero_output:
            nn.init.zeros_(out.weight)
            if out.bias is not None:
                nn.init.zeros_(out.bias)
        self.net = nn.Sequential(*layers, out)

    def forward(self, features: Tensor) -> Tensor:
        """``features (..., S, d)`` -> ``(..., S)``."""
        return self.net(features).squeeze(-1)


class QuadraticReward(nn.Module):
    """``R(s) = <a, phi(s)> + <b, phi(s)>^2``: the reward learner of the curriculum paper's car-driving
    experiment (Yengera et al., NeurIPS 2021), ``2 d`` parameters.

    The squared term can represent one product of features (e.g. the carpool term ``HOV x car1``
    of ``env=car_nonlinear``) that a linear reward cannot. At ``b = 0`` the gradient in ``b``
    (``2 <b, phi> phi``) vanishes, so ``b`` would never move: the parameters start at ``init``
    (the authors' ``w = 1``).

    Args:
        num_features: ``d``.
        init: the initial value of every entry of ``a`` and ``b``.
    """

    def __init__(self, num_features: int, init: float = 1.0) -> None:
        super().__init__()
        if num_features < 1:
            raise ValueError(f"num_features: expected >= 1, got {num_features}")
        if not (isinstance(init, (int, float)) and math.isfinite(init)):
            raise ValueError(f"reward.model.init: expected a finite number, got {init!r}")
        self.linear = nn.Parameter(torch.full((num_features,), float(init)))
        self.quadratic = nn.Parameter(torch.full((num_features,), float(init)))

    def forward(self, features: Tensor) -> Tensor:
        """``features (..., S, d)`` -> ``(..., S)``."""
        return features @ self.linear + (features @ self.quadratic) ** 2


def make_reward_model(spec: Any, num_features: int, *, seed: int = 0, dtype: torch.dtype = torch.float64,
                      device: Any = "cpu") -> nn.Module:
    """Build a reward module from a config entry, with seeded initial parameters.

    Args:
        spec: an ``nn.Module`` (used as is), or a mapping with ``_target_`` (a dotted path to a
            module class or factory, called with ``num_features=d`` and the other keys, as
            ``hydra.utils.instantiate`` does).
        num_features: ``d``, passed to the constructor.
        seed: seeds the initialisation without touching the global random state.

    Raises:
        ValueError: no ``_target_``, or what it builds is not an ``nn.Module``.
    """
    if isinstance(spec, nn.Module):
        module = spec
    else:
        if not isinstance(spec, Mapping) and not hasattr(spec, "items"):
            raise ValueError(f"reward.model: expected a mapping with _target_, got {type(spec).__name__}")
        spec = dict(spec.items())
        if "_target_" not in spec:
            raise ValueError("reward.model: missing _target_ (e.g. torch_aitl.rewards.MLPReward)")
        from hydra.utils import instantiate

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            try:
                module = instantiate(spec, num_features=num_features, _convert_="all")
            except Exception as err:  # hydra wraps import and constructor errors
                raise ValueError(f"reward.model: could not build {spec['_target_']!r}: {err}") from err
    if not isinstance(module, nn.Module):
        raise ValueError(f"reward.model: {type(module).__name__} is not a torch.nn.Module")
    return module.to(dtype=dtype, device=device)


class FunctionalReward:
    """A reward module as a pure, batched function of flat parameters ``theta``.

    Rewards are computed on the MDP's masked features and zeroed at terminal states (which carry
    no reward), so ``J``'s terminal rows are 0. States with equal features get equal rewards, so
    a module that acts row by row is evaluated once per distinct feature vector (``U`` of them;
    13 of 161 states in the car world) and its Jacobian and Gram matrix are built at that size.
    Whether the module acts row by row is checked once, on the initial parameters; a module that
    mixes states (e.g. normalises over them, or refuses fewer rows than ``S``) is evaluated on all ``S`` rows.

    Args:
        module: maps ``(S, d)`` features to ``(S,)`` rewards; its current parameters are
            :attr:`theta0`. Buffers are kept fixed.
        mdp: the MDP whose features the reward reads.

    Attributes:
        theta0: ``(P,)`` the module's parameters, flattened (``named_parameters`` order).
        names, shapes: how ``theta`` splits into the module's parameters.
    """

    def __init__(self, module: nn.Module, mdp: TabularMDP) -> None:
        params = dict(module.named_parameters())
        if not params:
            raise ValueError(f"reward.model: {type(module).__name__} has no parameters to learn")
        self.module = module
        self.features = mdp.features_masked
        self.mask = mdp.nonterminal
        self.unique_features, self.inverse = torch.unique(self.features, dim=0, return_inverse=True)
        self.names = list(params)
        self.shapes = [p.shape for p in params.values()]
        self.numels = [p.numel() for p in params.values()]
        self.buffers = {k: b.detach() for k, b in module.named_buffers()}
        self.theta0 = torch.cat([p.detach().reshape(-1) for p in params.values()]).to(mdp.dtype)
        self.rowwise = False
        with torch.no_grad():
            out = self._call(self.theta0, self.features)
            if out.shape != (mdp.num_states,):
                raise ValueError(
                    f"reward.model: {type(module).__name__} maps features {tuple(self.features.shape)} to shape "
                    f"{tuple(out.shape)}, expected ({mdp.num_states},)"
                )
            try:
                few = self._call(self.theta0, self.unique_features)
            except (ValueError, RuntimeError):  # a module that reads all S states at once (ConvReward)
                few = None
            self.rowwise = few is not None and few.shape == self.unique_features.shape[:1] and bool(
                torch.allclose(few[self.inverse] * self.mask, out * self.mask, rtol=1e-10, atol=1e-12))

    @property
    def num_params(self) -> int:
        """``P``."""
        return int(self.theta0.numel())

    def unflatten(self, theta: Tensor) -> dict[str, Tensor]:
        """``theta (P,)`` as the module's named parameters (views)."""
        chunks = torch.split(theta, self.numels)
        return {n: c.reshape(s) for n, c, s in zip(self.names, chunks, self.shapes)}

    def _call(self, theta: Tensor, features: Tensor) -> Tensor:
        return functional_call(self.module, (self.unflatten(theta), self.buffers), (features,))

    def _distinct(self, theta: Tensor) -> Tensor:
        """``(U,)`` rewards of the distinct feature vectors (``rowwise`` modules)."""
        return self._call(theta, self.unique_features)

    def single(self, theta: Tensor) -> Tensor:
        """``(S,)`` rewards of one parameter vector ``theta (P,)``."""
        if self.rowwise:
            return self._distinct(theta)[self.inverse] * self.mask
        return self._call(theta, self.features) * self.mask

    def __call__(self, theta: Tensor) -> Tensor:
        """Rewards ``(R, S)`` of ``theta (R, P)`` (or ``(S,)`` of ``(P,)``), one batched call."""
        if theta.dim() == 1:
            return self.single(theta)
        return vmap(self.single)(theta)

    def vjp(self, theta: Tensor, cotangent: Tensor) -> Tensor:
        """``J(theta_r)^T u_r`` for every run: ``theta (R, P)``, ``u (R, S)`` -> ``(R, P)``."""
        _, pull = vjp(vmap(self.single), theta)
        return pull(cotangent)[0]

    def jvp(self, theta: Tensor, tangent: Tensor) -> Tensor:
        """``J(theta_r) v_r`` for every run: ``theta (R, P)``, ``v (R, P)`` -> ``(R, S)``."""
        return jvp(vmap(self.single), (theta,), (tangent,))[1]

    def jacobian(self, theta: Tensor) -> Tensor:
        """``J`` ``(R, S, P)`` for ``theta (R, P)``."""
        if self.rowwise:
            return vmap(jacrev(self._distinct))(theta)[:, self.inverse] * self.mask[:, None]
        return vmap(jacrev(self.single))(theta)

    def gram(self, theta: Tensor) -> Tensor:
        """``J J^T`` ``(R, S, S)`` for ``theta (R, P)``: the empirical neural tangent kernel over states.

        ``u^T (J J^T) u = ||J^T u||^2``: with it, the squared norm of every candidate's gradient is a
        quadratic form in the candidate's occupancy difference, no gradient per candidate needed.
        """
        if not self.rowwise:
            J = self.jacobian(theta)
            return J @ J.transpose(-1, -2)
        J = vmap(jacrev(self._distinct))(theta)  # (R, U, P)
        G = J @ J.transpose(-1, -2)  # (R, U, U)
        return G[:, self.inverse][:, :, self.inverse] * (self.mask[:, None] * self.mask)


class ConvReward(nn.Module):
    """``R = CNN(phi)`` over a grid: the features of the cells of a ``rows x cols`` grid (state
    ``r * cols + c`` is cell ``(r, c)``) as ``d`` input channels, convolutions with ``kernel x kernel``
    filters (zero padding, so the grid keeps its shape), and a ``1 x 1`` convolution to one reward
    per cell. The same weights at every cell: a reward that is a local rule of the grid
    (BinaryWorld's count of blue neighbours) is learnt once, not once per cell.

    It mixes states (each cell's reward reads its neighbours' features), so
    :class:`FunctionalReward` evaluates it on all ``S`` rows.

    Args:
        num_features: ``d``.
        grid_shape: ``(rows, cols)``, ``rows * cols = S``.
        channels: widths of the hidden convolutions.
        kernel: odd filter size of the hidden convolutions.
        activation: one of :data:`ACTIVATIONS`.
        inputs: the feature columns read as input channels (default: all ``d``), e.g. ``[4]``,
            BinaryWorld's own colour of each cell, which a ``3 x 3`` kernel turns into exactly
            the neighbourhood its rule counts.
    """

    def __init__(self, num_features: int, grid_shape: Sequence[int], channels: Sequence[int] = (16,), kernel: int = 3,
                 activation: str = "tanh", inputs: Sequence[int] | None = None) -> None:
        super().__init__()
        if num_features < 1:
            raise ValueError(f"num_features: expected >= 1, got {num_features}")
        cols = list(range(num_features)) if inputs is None else [int(k) for k in inputs]
        if not cols or any(not 0 <= k < num_features for k in cols):
            raise ValueError(f"reward.model.inputs: expected feature columns in 0..{num_features - 1}, got {inputs}")
        self.register_buffer("inputs", torch.tensor(cols), persistent=False)
        shape = tuple(int(x) for x in grid_shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"reward.model.grid_shape: expected (rows, cols), got {list(grid_shape)}")
        if kernel < 1 or kernel % 2 == 0:
            raise ValueError(f"reward.model.kernel: expected an odd filter size, got {kernel}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"reward.model.activation: unknown {activation!r}; expected one of {sorted(ACTIVATIONS)}")
        widths = [int(c) for c in channels]
        if any(c < 1 for c in widths):
            raise ValueError(f"reward.model.channels: expected positive widths, got {list(channels)}")
        self.grid_shape = shape
        layers: list[nn.Module] = []
        prev = len(cols)
        for c in widths:
            layers += [nn.Conv2d(prev, c, kernel, padding=kernel // 2), ACTIVATIONS[activation]()]
            prev = c
        self.net = nn.Sequential(*layers, nn.Conv2d(prev, 1, 1))

    def forward(self, features: Tensor) -> Tensor:
        """``features (S, d)`` -> ``(S,)``, with ``S = rows * cols``."""
        rows, cols = self.grid_shape
        if features.shape[-2] != rows * cols:
            raise ValueError(f"ConvReward: expected features of the {rows} x {cols} grid's {rows * cols} cells, "
                             f"got {tuple(features.shape)}")
        x = features[:, self.inputs].transpose(-1, -2).reshape(1, -1, rows, cols)  # (1, channels in, rows, cols)
        return self.net(x).reshape(rows * cols)
