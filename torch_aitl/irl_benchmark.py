"""The nonlinear IRL benchmarks: expected value difference against the number of demonstrations.

The protocol of Levine et al. (2011) and Wulfmeier et al. (2015), one batched program per world
and reward model (docs/irl-benchmarks.md):

1. for every seed ``k``, a training world with ``layout_seed = k`` and ``transfer`` worlds with
   fresh layouts (:meth:`~torch_aitl.envs.benchmark_grid.LayoutGrid.redraw`);
2. the expert is optimal for the true reward (:func:`~torch_aitl.evd.optimal_policy`);
   ``max(demos)`` demonstrations of ``horizon`` steps start in uniformly random cells
   (seeded by ``k``), and the fit with ``N`` demonstrations uses the first ``N`` (nested sets);
3. every reward model is fitted by batch MCE-IRL (:func:`~torch_aitl.learners.batch_fit`, Adam)
   to each (seed, ``N``)'s mean discounted occupancy from its empirical start distribution,
   all seeds and demonstration counts as one batch of runs: the worlds share their dynamics
   (only the layout differs), so one MDP serves every run and :class:`LayoutReward` evaluates
   each run's reward on its own world's features;
4. EVD (:func:`~torch_aitl.evd.expected_value_difference`, from the uniform start distribution)
   of the fitted reward on the training world and, read on the transfer worlds' features, on
   each transfer world.

Features are standardised with the training world's per-feature mean and standard deviation
(the same map on its transfer worlds): a network's initial weights then see inputs of unit
scale, and a linear reward is unchanged up to a constant, which no policy sees here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import torch
from torch.func import functional_call, vjp, vmap

from .demonstrations import demo_occupancies, sample_trajectories
from .evd import expected_value_difference, optimal_policy
from .learners import batch_fit
from .mdp import Tensor
from .rewards import FunctionalReward, make_reward_model

__all__ = ["MODELS", "WORLDS", "TEACHERS", "LayoutReward", "BenchmarkResult", "TeachingResult", "run_benchmark", "summarise",
           "teaching_curves", "demos_to_reach", "fit_evd"]

#: The reward models compared, as ``reward.model`` specs (``_target_`` plus arguments).
MODELS: dict[str, dict[str, Any]] = {
    "linear": {"_target_": "torch_aitl.rewards.LinearReward"},
    "mlp": {"_target_": "torch_aitl.rewards.MLPReward", "hidden": [32, 32], "activation": "tanh"},
    "conv": {"_target_": "torch_aitl.rewards.ConvReward", "channels": [16], "kernel": 3, "activation": "tanh"},
    # BinaryWorld's feature 4 is the cell's own colour: a 3 x 3 kernel over it sees exactly the rule's window.
    "conv_cell": {"_target_": "torch_aitl.rewards.ConvReward", "channels": [16], "kernel": 3, "activation": "tanh",
                  "inputs": [4]},
}
#: The worlds and their builders' paths.
WORLDS = {"objectworld": "torch_aitl.envs.objectworld.make_objectworld",
          "binaryworld": "torch_aitl.envs.binaryworld.make_binaryworld"}


class LayoutReward:
    """A reward module as a batched function of parameters, each run on its own world's features.

    :class:`~torch_aitl.rewards.FunctionalReward` reads one MDP's features; here run ``r`` has
    features ``(S, d)`` of its own layout on the shared dynamics. It has what
    :func:`~torch_aitl.learners.batch_fit` calls: ``reward_fn(theta (R, P)) -> (R, S)`` and
    ``reward_fn.vjp(theta, u)``.

    Args:
        fn: the module's :class:`~torch_aitl.rewards.FunctionalReward` (its parameter layout).
        features: ``(R, S, d)`` each run's features.
    """

    def __init__(self, fn: FunctionalReward, features: Tensor) -> None:
        self.fn, self.features = fn, features
        self.theta0 = fn.theta0

    def _single(self, theta: Tensor, phi: Tensor) -> Tensor:
        return functional_call(self.fn.module, (self.fn.unflatten(theta), self.fn.buffers), (phi,))

    def on(self, features: Tensor) -> "LayoutReward":
        """The same parameter layout on other features ``(R, S, d)`` (e.g. transfer worlds)."""
        return LayoutReward(self.fn, features)

    def __call__(self, theta: Tensor) -> Tensor:
        """``theta (R, P)`` -> rewards ``(R, S)``."""
        return vmap(self._single)(theta, self.features)

    def vjp(self, theta: Tensor, cotangent: Tensor) -> Tensor:
        """``J_r(theta_r)^T u_r`` for every run: ``(R, P)``."""
        _, pull = vjp(self, theta)
        return pull(cotangent)[0]


@dataclass
class BenchmarkResult:
    """EVD of every model, seed and demonstration count on one world.

    Attributes:
        world: the world's name; demos: the demonstration counts ``(N,)``; seeds: ``(K,)``.
        train, transfer: ``model -> (K, N)`` EVD on the training world, and its mean over the
            transfer worlds.
        rewards: ``model -> (K, N, S)`` the fitted rewards on the training worlds.
        true_rewards: ``(K, S)``; seconds: ``model -> wall-clock seconds of its fit and EVDs``.
        grid_shape: ``(rows, cols)`` of the worlds.
    """

    world: str
    demos: tuple[int, ...]
    seeds: tuple[int, ...]
    train: dict[str, Tensor] = field(default_factory=dict)
    transfer: dict[str, Tensor] = field(default_factory=dict)
    rewards: dict[str, Tensor] = field(default_factory=dict)
    true_rewards: Tensor | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    grid_shape: tuple[int, int] = (0, 0)


def _builder(world: str):
    if world not in WORLDS:
        raise ValueError(f"world: unknown {world!r}; expected one of {sorted(WORLDS)}")
    from importlib import import_module

    mod, name = WORLDS[world].rsplit(".", 1)
    return getattr(import_module(mod), name)


def _standardise(phi: Tensor, ref: Tensor) -> Tensor:
    """``phi (..., S, d)`` with ``ref (S, d)``'s per-feature mean and standard deviation (constant features: centred)."""
    sd = ref.std(0)
    return (phi - ref.mean(0)) / torch.where(sd > 0, sd, torch.ones_like(sd))


def run_benchmark(
    world: str,
    *,
    size: int = 32,
    seeds: Sequence[int] = range(5),
    demos: Sequence[int] = (4, 8, 16, 32, 64, 128),
    models: Sequence[str] | Mapping[str, Mapping[str, Any]] = ("linear", "mlp"),
    horizon: int = 32,
    transfer: int = 1,
    iters: int = 60,
    lr: float = 0.05,
    init_seed: int = 0,
    world_options: Mapping[str, Any] | None = None,
    dtype: torch.dtype = torch.float64,
) -> BenchmarkResult:
    """Run the protocol of the module docstring on one world.

    Args:
        world: ``"objectworld"`` or ``"binaryworld"``.
        size: the grid's side.
        seeds: one training world (``layout_seed``) and demonstration draw per seed.
        demos: the demonstration counts (increasing; the sets are nested).
        models: names in :data:`MODELS`, or ``name -> reward.model`` specs.
        horizon: steps per demonstration.
        transfer: transfer worlds per seed (``layout_seed = 1000 + seed * transfer + j``).
        iters, lr: Adam steps and step size of the fits.
        init_seed: seeds every model's initial weights.
        world_options: more keyword arguments of the world's builder (``colours``, ``slip``, ...).

    Raises:
        ValueError: an unknown world or model, or demonstration counts that are not positive and increasing.
    """
    build = _builder(world)
    demos, seeds = tuple(int(n) for n in demos), tuple(int(s) for s in seeds)
    if not demos or demos[0] < 1 or any(b <= a for a, b in zip(demos, demos[1:])):
        raise ValueError(f"demos: expected positive, increasing demonstration counts, got {list(demos)}")
    specs = dict(models) if isinstance(models, Mapping) else {}
    for m in ([] if specs else models):
        if m not in MODELS:
            raise ValueError(f"models: unknown {m!r}; expected names from {sorted(MODELS)} or a mapping of specs")
        specs[m] = MODELS[m]
    opts = dict(world_options or {})
    trains = [build(size, layout_seed=s, dtype=dtype, **opts) for s in seeds]
    transfers = [[w.redraw(1000 + s * transfer + j) for j in range(transfer)] for s, w in zip(seeds, trains)]
    mdp = trains[0].mdp  # the dynamics every world shares
    K, N, S = len(seeds), len(demos), mdp.num_states
    true = torch.stack([w.true_reward() for w in trains])  # (K, S)
    expert = optimal_policy(mdp, true)  # (K, S, A)

    # Demonstrations: seed k's max(demos) trajectories; fit n uses the first demos[n] of them.
    rho = torch.empty(K, N, S, dtype=dtype)
    start = torch.empty(K, N, S, dtype=dtype)
    counts = torch.tensor(demos)
    for k, s in enumerate(seeds):  # set-up: one sampling call per seed
        g = torch.Generator().manual_seed(s)
        starts = torch.randint(0, S, (demos[-1],), generator=g)
        d = sample_trajectories(mdp, expert[k], starts, horizon=horizon, generator=g)
        cum = demo_occupancies(mdp, d).cumsum(0)[counts - 1]  # (N, S)
        rho[k] = cum / counts[:, None]
        first = torch.nn.functional.one_hot(starts, S).to(dtype).cumsum(0)[counts - 1]
        start[k] = first / counts[:, None]

    phi = torch.stack([_standardise(w.mdp.features, w.mdp.features) for w in trains])  # (K, S, d)
    phi_t = torch.stack([torch.stack([_standardise(t.mdp.features, w.mdp.features) for t in ts])
                         for w, ts in zip(trains, transfers)])  # (K, J, S, d)
    true_t = torch.stack([torch.stack([t.true_reward() for t in ts]) for ts in transfers])  # (K, J, S)
    J, d = transfer, phi.shape[-1]
    result = BenchmarkResult(world, demos, seeds, true_rewards=true, grid_shape=trains[0].grid_shape)
    for name, spec in specs.items():
        t0 = time.perf_counter()
        spec = _with_grid(spec, trains[0].grid_shape)
        module = make_reward_model(spec, d, seed=init_seed, dtype=dtype)
        fn = LayoutReward(FunctionalReward(module, mdp), phi.repeat_interleave(N, 0))  # runs (k, n), k-major
        theta = batch_fit(mdp, fn, fn.theta0.expand(K * N, -1), rho.reshape(K * N, S), start.reshape(K * N, S),
                          optimizer="adam", lr=lr, iters=iters)
        with torch.no_grad():
            r = fn(theta)  # (K N, S)
            result.rewards[name] = r.reshape(K, N, S)
            result.train[name] = expected_value_difference(mdp, true.repeat_interleave(N, 0), r).reshape(K, N)
            if J:
                feats = phi_t.repeat_interleave(N, 0).transpose(0, 1).reshape(J * K * N, S, d)  # (j, k, n)
                r_t = fn.on(feats)(theta.repeat(J, 1))
                ev = expected_value_difference(mdp, true_t.repeat_interleave(N, 0).transpose(0, 1).reshape(J * K * N, S), r_t)
                result.transfer[name] = ev.reshape(J, K, N).mean(0)
        result.seconds[name] = time.perf_counter() - t0
    return result


def _with_grid(spec: Mapping[str, Any], grid_shape: tuple[int, int]) -> dict[str, Any]:
    """A spec for a module that needs the grid (``ConvReward``) gets the worlds' ``grid_shape``."""
    spec = dict(spec)
    if str(spec.get("_target_", "")).endswith("ConvReward"):
        spec.setdefault("grid_shape", list(grid_shape))
    return spec


def summarise(x: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and standard error over seeds (dim 0) of ``x (K, ...)``."""
    K = x.shape[0]
    se = x.std(0) / K ** 0.5 if K > 1 else torch.zeros_like(x[0])
    return x.mean(0), se


# ------------------------------------------------------------------------------ teaching


#: The teachers compared on ObjectWorld with the MLP learner (the assistive one is the
#: occupancy-aware :class:`~torch_aitl.teachers.NeuralAssistiveTeacher` for a neural learner).
TEACHERS = ("assistive", "agnostic", "curriculum")


@dataclass
class TeachingResult:
    """EVD of an MLP learner taught on one ObjectWorld, per teacher.

    Attributes:
        steps: ``(T + 1,)`` the demonstration counts ``0..T``.
        evd: ``teacher -> (T + 1, R)`` the ``evd`` column of each run (its current reward's EVD).
        target_evd: the EVD of the teaching target ``R_{theta*}`` (the batch fit to the expert the
            assistive teacher steers towards), ``None`` for a target without a reward.
        seconds: wall-clock time of building and running all teachers (batched).
    """

    steps: Tensor
    evd: dict[str, Tensor]
    target_evd: float | None = None
    seconds: float = 0.0


def teaching_curves(*, size: int = 10, num_objects: int = 10, teachers: Sequence[str] = TEACHERS, steps: int = 60,
                    runs: int = 5, seed: int = 0, overrides: Mapping[str, Any] | None = None) -> TeachingResult:
    """Teach an MLP reward learner on ObjectWorld with each teacher and follow its EVD.

    Each teacher is the experiment ``env=objectworld reward=mlp teacher=<name>`` (the same as
    ``python train.py``, whose ``metrics.csv`` has the same ``evd`` column), all built by
    :func:`~torch_aitl.experiment.build_experiments` (sharing the world and target) and run as
    one batched program (:func:`~torch_aitl.experiment.run_batched`).

    Args:
        size, num_objects: the ObjectWorld.
        teachers: teacher options (``teacher=`` names).
        steps: demonstrations per run; runs: runs per teacher; seed: the experiments' seed.
        overrides: more config keys for every experiment (a nested mapping, e.g. ``{"reward": {"eta": 0.5}}``).
    """
    from .experiment import build_experiments, run_batched

    base = {"env": {"name": "objectworld", "size": size, "num_objects": num_objects}, "reward": {"name": "mlp"},
            "steps": steps, "runs": runs, "seed": seed, "metrics": {"evd": True}}
    for k, v in (overrides or {}).items():
        base[k] = {**base[k], **v} if isinstance(v, Mapping) and isinstance(base.get(k), Mapping) else v
    t0 = time.perf_counter()
    exps = build_experiments([{**base, "teacher": {"name": t}} for t in teachers])
    hists = run_batched(exps)
    star = getattr(exps[0].target, "reward_star", None)
    world = exps[0].world
    target_evd = None if star is None else float(expected_value_difference(world.mdp, world.true_reward(), star))
    return TeachingResult(torch.arange(steps + 1), {t: torch.stack(h.metrics["evd"]) for t, h in zip(teachers, hists)},
                          target_evd, time.perf_counter() - t0)


def demos_to_reach(evd: Tensor, steps: Tensor, level: float) -> Tensor:
    """``(R,)`` per run the first of ``steps (T',)`` at which ``evd (T', R) <= level`` (``-1``: never)."""
    hit = evd <= level
    first = steps[hit.to(torch.int8).argmax(0)]
    return torch.where(hit.any(0), first, torch.full_like(first, -1))


# ------------------------------------------------------------------------------ a fit's EVD


def fit_evd(world: Any, params: Tensor, *, model: Any = "linear", seed: int = 0, transfer_worlds: int = 0
            ) -> dict[str, Any]:
    """EVD of a fitted state reward on its world and on ``transfer_worlds`` fresh layouts of it.

    Args:
        world: the world the reward was fitted on (its ``true_reward()`` known); for transfer
            worlds a world with ``redraw(layout_seed)`` (ObjectWorld, BinaryWorld): transfer
            world ``j`` has ``layout_seed = 1000 + world.layout_seed * transfer_worlds + j``.
        params: ``(P,)`` the fitted parameters (:attr:`torch_aitl.fit.FitResult.params`).
        model: ``"linear"`` (``r = phi @ params``), or the reward module's spec as given to the fit.
        seed: the module's ``init_seed`` (its architecture is rebuilt; the weights are ``params``).
        transfer_worlds: how many transfer worlds.

    Returns:
        ``{"train": float, "transfer": [float] * K, "transfer_mean": float, "transfer_se": float}``
        (the last three only with ``transfer_worlds > 0``).

    Raises:
        ValueError: transfer worlds asked of a world without layouts to redraw.
    """
    if transfer_worlds and not hasattr(world, "redraw"):
        raise ValueError(f"eval.transfer_worlds: {type(world).__name__} has no layouts to redraw (transfer worlds are "
                         "fresh layouts of env=objectworld or env=binaryworld); expected 0")

    def reward_on(w) -> Tensor:
        if isinstance(model, str) and model == "linear":
            return w.mdp.features_masked @ params
        spec = {"_target_": "torch_aitl.rewards.MLPReward"} if isinstance(model, str) and model == "mlp" else model
        module = make_reward_model(spec, w.mdp.num_features, seed=seed, dtype=w.mdp.dtype, device=w.mdp.device)
        return FunctionalReward(module, w.mdp)(params)

    with torch.no_grad():
        out: dict[str, Any] = {"train": float(expected_value_difference(world.mdp, world.true_reward(), reward_on(world)))}
        if transfer_worlds:
            others = [world.redraw(1000 + world.layout_seed * transfer_worlds + j) for j in range(transfer_worlds)]
            ev = torch.stack([expected_value_difference(t.mdp, t.true_reward(), reward_on(t)) for t in others])
            mean, se = summarise(ev)
            out.update(transfer=ev.tolist(), transfer_mean=float(mean), transfer_se=float(se))
    return out
