"""The teaching loop (paper section 6.2, Algorithm 1): teacher -> learner, every run batched.

:func:`run_batched` is THE loop: every step each experiment's teacher chooses a demonstration
per run, each learner updates its parameters, and the learners that share an MDP refresh their
policies in one batched solve. :meth:`Experiment.run` is that loop for one experiment (what
``train.py`` runs); :func:`build_experiment` wires an experiment from a config, each part built
by the module it belongs to (the world by its config, the target in :mod:`~torch_aitl.targets`,
pre-training in :mod:`~torch_aitl.learners`, the teacher in :mod:`~torch_aitl.teachers`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import torch

from .config import Config, MetricsConfig, load_config
from .demonstrations import demo_occupancies
from .envs import make_world
from .envs.base import World
from .evaluation import policy_value
from .evd import expected_value_difference
from .learners import (
    FiniteHorizonMCEIRL, Learner, NeuralMCEIRL, SequentialMCEIRL, batch_groups, pretrain_linear, pretrain_neural,
    refresh_together,
)
from .mdp import Tensor
from .step_size import default_eta
from .rewards import FunctionalReward, make_reward_model
from .targets import Target, expert_policy_for, linear_target_from_config, make_neural_target
from .teachers import RunStreams, Teacher, TeachingContext, make_teacher

__all__ = ["Experiment", "History", "Probes", "run_batched", "build_world", "build_experiment", "build_experiments", "init_starts",
           "model_horizon"]

METRICS = ("lambda_dist", "reward_dist", "reward_dist_id", "value_gap", "evd")


@dataclass
class Probes:
    """Which tasks and features the metrics follow (Fig. 2b and 2c).

    ``mu_tasks``: tasks ``k`` for ``mu_dist_T{k} = ||mu^{pi_t, s_k} - mu^{pi*, s_k}||``;
    ``feature_gaps``: feature name -> task for ``mu_gap_{name} = |mu^{pi_t,s_k}[f] - mu^{pi*,s_k}[f]|``
    (a task's value: the mean over its start states);
    ``evd``: whether to add ``evd``, the expected value difference of the learner's reward
    (:func:`~torch_aitl.evd.expected_value_difference`: the true value of the expert's optimal
    policy minus that of the policy optimal for the learner's reward, from ``P0``).
    """

    mu_tasks: tuple[int, ...] = ()
    feature_gaps: Mapping[str, int] = field(default_factory=dict)
    evd: bool = False

    @classmethod
    def for_world(cls, metrics: MetricsConfig, world: World) -> "Probes":
        """The config's probes, or the world's defaults where the config leaves them null."""
        mu, gaps = world.default_probes()
        return cls(tuple(metrics.mu_tasks if metrics.mu_tasks is not None else mu),
                   dict(metrics.feature_gaps if metrics.feature_gaps is not None else gaps), bool(metrics.evd))


@dataclass
class History:
    """Metrics of every run: ``metrics[name]`` is ``(T + 1, R)`` (row 0: before any demonstration);
    ``tasks`` is ``(T + 1, R)`` with the task picked at step t (-1 at step 0)."""

    metrics: dict[str, list[Tensor]]
    tasks: list[Tensor]
    extras: dict[str, list[Tensor]]

    def stacked(self) -> dict[str, Tensor]:
        out = {k: torch.stack(v) for k, v in self.metrics.items()}
        out["task"] = torch.stack(self.tasks)
        return out


def _task_index(world: World, tasks: Sequence[int]) -> tuple[Tensor, Tensor | None]:
    """``(P, n)`` start states of each task (padded when tasks have different numbers of start
    states) and ``(P, n)`` averaging weights (``None``: no padding, a plain mean)."""
    device = world.mdp.device
    lists = [world.task_starts([k]).reshape(-1) for k in tasks]
    if not lists:
        return torch.zeros(0, 1, dtype=torch.long, device=device), None
    n = max(len(s) for s in lists)
    if all(len(s) == n for s in lists):
        return torch.stack(lists), None
    idx = torch.stack([torch.cat([s, s[:1].expand(n - len(s))]) for s in lists])
    w = torch.stack([(torch.arange(n, device=device) < len(s)).to(world.mdp.dtype) / len(s) for s in lists])
    return idx, w


def _task_mean(x: Tensor, w: Tensor | None) -> Tensor:
    return x.mean(-1) if w is None else (x * w).sum(-1)


class Experiment:
    """A learner taught by one teacher in one world, ``R`` runs batched.

    Attributes: ``world``, ``target``, ``learner``, ``teacher``, ``steps``, ``probes``,
    ``run_ids``, ``init_tasks``, ``t`` (demonstrations given so far), ``last_choice``.
    """

    def __init__(self, world: World, target: Target, learner: Learner, teacher: Teacher, steps: int, probes: Probes,
                 run_ids: list[int], *, init_tasks: Sequence[int] = ()) -> None:
        self.world, self.target, self.learner, self.teacher = world, target, learner, teacher
        self.steps, self.probes, self.run_ids = steps, probes, list(run_ids)
        self.init_tasks = [int(k) for k in init_tasks]
        self.t = 0
        self.last_choice = None
        names = tuple(world.feature_names)
        for f in probes.feature_gaps:
            if f not in names:
                raise ValueError(f"metrics.feature_gaps: unknown feature {f!r}; expected one of {names}")
        for k in list(probes.mu_tasks) + list(probes.feature_gaps.values()):
            if not 0 <= k < world.num_tasks:
                raise ValueError(f"metrics: unknown task index {k}; expected 0..{world.num_tasks - 1}")
        mu_idx, mu_w = _task_index(world, probes.mu_tasks)
        gap_idx, gap_w = _task_index(world, list(probes.feature_gaps.values()))
        gap_feats = torch.tensor([names.index(f) for f in probes.feature_gaps], dtype=torch.long,
                                 device=gap_idx.device)[:, None]
        tgt = target
        self._probe_index = (mu_idx, mu_w, tgt.mu_star[mu_idx], gap_idx, gap_w, gap_feats,
                             tgt.mu_star[gap_idx, gap_feats], tgt.expert_value @ world.mdp.initial)

    @property
    def runs(self) -> int:
        return len(self.run_ids)

    @property
    def columns(self) -> list[str]:
        """Metric columns of :meth:`step`'s rows (``task`` aside), in a fixed order."""
        return list(self.metrics()) + ["eta"] + list(self.teacher.extra_names)

    def metrics(self) -> dict[str, Tensor]:
        """Current metrics, each ``(R,)``."""
        names, table = self._metric_table(self.learner.params, self.learner.stats)
        return self._with_target_metrics(dict(zip(names, table.unbind(-1))))

    def _with_target_metrics(self, out: dict[str, Tensor]) -> dict[str, Tensor]:
        reward = self.learner.reward()
        out.update(self.target.metrics(reward))
        if self.probes.evd:
            tgt = self.target
            out["evd"] = expected_value_difference(self.world.mdp, tgt.true_reward, reward.detach(),
                                                   state_action=tgt.true_reward.dim() == 2)
        return out

    def _metric_table(self, lam: Tensor, st) -> tuple[list[str], Tensor]:
        """The metrics every learner has, for parameters ``lam (B, P)`` and their stats: the column
        names and one ``(B, C)`` table, in as few tensor operations as possible (:func:`run_batched`
        evaluates it for several experiments at once)."""
        tgt, probes = self.target, self.probes
        mu_idx, mu_w, mu_ref, gap_idx, gap_w, gap_feats, gap_ref, expert_v0 = self._probe_index
        cols = [(lam - tgt.params_star).norm(dim=-1, keepdim=True),
                _task_mean((st.mu[:, mu_idx] - mu_ref).norm(dim=-1), mu_w),  # (B, P)
                _task_mean((st.mu[:, gap_idx, gap_feats] - gap_ref).abs(), gap_w),  # (B, F)
                (expert_v0 - st.value @ self.world.mdp.initial).unsqueeze(-1)]
        names = (["lambda_dist"] + [f"mu_dist_T{k}" for k in probes.mu_tasks]
                 + [f"mu_gap_{f}" for f in probes.feature_gaps] + ["value_gap"])
        return names, torch.cat(cols, dim=-1)

    def _shares_metrics(self, other: "Experiment") -> bool:
        """Whether ``other``'s metric table is this one's formula (same probes and target statistics)."""
        a, b = self._probe_index, other._probe_index
        same = lambda x, y: (x is None and y is None) or (  # noqa: E731
            x is not None and y is not None and x.shape == y.shape and torch.equal(x, y))
        return (all(same(x, y) for x, y in zip(a, b))
                and same(self.target.params_star, other.target.params_star)
                and same(self.world.mdp.initial, other.world.mdp.initial))

    def _teach(self) -> tuple[Any, float]:
        """Choose this step's demonstrations and update the learner's parameters (not its stats)."""
        self.t += 1
        choice = self.teacher.choose(self.learner, self.t)
        eta = self.learner.eta_t()
        self.learner.update(choice.starts, choice.mu_xi, rho_xi=choice.rho_xi)
        self.last_choice = choice
        return choice, eta

    def _report(self, choice: Any, eta: float, metrics: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        out = self.metrics() if metrics is None else self._with_target_metrics(metrics)
        out["task"] = self.world.task_of(choice.starts)
        out["eta"] = torch.full((self.runs,), eta, dtype=self.world.mdp.dtype, device=self.world.mdp.device)
        out.update(choice.extras)
        return out

    def step(self) -> dict[str, Tensor]:
        """Give one demonstration to every run and update; returns this step's metrics and choices."""
        choice, eta = self._teach()
        self.learner.refresh()
        return self._report(choice, eta)

    def run(self, callback: Callable[[int, dict[str, Tensor]], None] | None = None) -> History:
        """Run the remaining steps (:func:`run_batched` for this one experiment). ``callback(t, row)``
        sees step 0 (initial) and every step."""
        return run_batched([self], [callback])[0]

    def _recorder(self, callback) -> tuple[History, Callable[[int, dict[str, Tensor]], None]]:
        """A fresh :class:`History` and the function that records a row into it (step 0 recorded)."""
        hist = History({}, [], {})

        def record(t, row):
            for k, v in row.items():
                if k == "task":
                    hist.tasks.append(v)
                elif k in METRICS or k.startswith(("mu_dist_", "mu_gap_")):
                    hist.metrics.setdefault(k, []).append(v)
                else:
                    hist.extras.setdefault(k, []).append(v)
            if callback is not None:
                callback(t, row)

        if self.t == 0:
            row = self.metrics()
            row["task"] = torch.full((self.runs,), -1, dtype=torch.long, device=self.world.mdp.device)
            record(0, row)
        return hist, record

    def summary(self) -> dict[str, Any]:
        """The output policy's quality: the averaged output (Algorithm 3) for a teacher with
        ``averaged_output``, else ``pi_{T+1}`` (Algorithm 4)."""
        averaged = self.teacher.averaged_output
        mdp, tgt = self.world.mdp, self.target
        pol = self.learner.output_policy(averaged)
        value = policy_value(mdp, pol, tgt.true_reward, state_action=tgt.true_reward.dim() == 2,
                             horizon=self.learner.horizon) @ mdp.initial
        lam = self.learner.averaged_params() if averaged else self.learner.params
        extra = self.target.metrics(self.learner.reward())
        return {
            "output": "lambda_avg (Algorithm 3)" if averaged else "pi_{T+1} (Algorithm 4)",
            "learner_eta": float(self.learner.eta),  # the step size used (learner.eta=auto resolved)
            "output_value_gap_mean": float((tgt.expert_value @ mdp.initial - value).mean()),
            "output_lambda_dist_mean": float((lam - tgt.params_star).norm(dim=-1).mean()),
            "final_lambda_dist_mean": float((self.learner.params - tgt.params_star).norm(dim=-1).mean()),
            **self.teacher.summary(),
            **({"final_reward_dist_id_mean": float(extra["reward_dist_id"].mean())} if "reward_dist_id" in extra else {}),
        }


def run_batched(experiments: Sequence[Experiment], callbacks: Sequence[Callable | None] | None = None) -> list[History]:
    """Run several experiments in lockstep as one batched program; returns each one's :class:`History`.

    Every step, each experiment's teacher chooses and its learner updates its parameters; then
    the learners that share an MDP and evaluation reward (see
    :func:`~torch_aitl.learners.batch_groups`) recompute their policies and feature expectations
    in one soft VI + one solve over all their runs (:func:`~torch_aitl.learners.refresh_together`).
    The paper experiment, 30 runs x {assistive, agnostic}, is then one ``(60, S)`` batch per step.
    Metrics equal those of running each experiment alone, up to float rounding.

    Args:
        experiments: built by :func:`build_experiment` (their ``steps`` may differ).
        callbacks: optional ``callback(t, row)`` per experiment, as for :meth:`Experiment.run`.
    """
    callbacks = list(callbacks) if callbacks is not None else [None] * len(experiments)
    if len(callbacks) != len(experiments):
        raise ValueError(f"callbacks: expected one per experiment ({len(experiments)}), got {len(callbacks)}")
    recorders = [e._recorder(cb) for e, cb in zip(experiments, callbacks)]
    learners = [e.learner for e in experiments]
    groups = batch_groups(learners)
    # Within a group, the experiments whose metrics are one formula are also evaluated together.
    shared = {i: all(experiments[g[0]]._shares_metrics(experiments[j]) for j in g) for g in groups for i in g}
    while True:
        active = [i for i, e in enumerate(experiments) if e.t < e.steps]
        if not active:
            break
        taught = {i: experiments[i]._teach() for i in active}
        pending = [g for g in ([i for i in g if i in taught] for g in groups) if g]
        stats = refresh_together(learners, pending)
        metrics = {}
        for g, st in zip(pending, stats):
            if len(g) > 1 and shared[g[0]]:
                lam = torch.cat([learners[i].params for i in g])
                names, table = experiments[g[0]]._metric_table(lam, st)  # (sum R, C)
                lo = 0
                for i in g:
                    hi = lo + experiments[i].runs
                    metrics[i] = dict(zip(names, table[lo:hi].unbind(-1)))
                    lo = hi
        for i in active:
            recorders[i][1](experiments[i].t, experiments[i]._report(*taught[i], metrics.get(i)))
    return [h for h, _ in recorders]


# ------------------------------------------------------------------------------------- wiring


def init_starts(world: World, init_tasks) -> Tensor:
    """``(K,)`` the start states of every initial task, task by task."""
    try:
        return world.task_starts([int(k) for k in init_tasks]).reshape(-1)
    except ValueError as err:
        raise ValueError(f"init_tasks: {err}") from None


def _memo(shared: dict | None, key: tuple, make: Callable[[], Any]) -> Any:
    """``make()``, or its earlier result for the same ``key`` (config sections' reprs) when a cache is given."""
    if shared is None:
        return make()
    if key not in shared:
        shared[key] = make()
    return shared[key]


def _neural_parts(c: Config, world: World, starts: Tensor, streams: RunStreams, runs: int
                  ) -> tuple[Target, NeuralMCEIRL]:
    """The reward module, its pre-trained learner and ``theta*``.

    ``theta_0`` is the module's seeded initialisation (``reward.init_seed``, shared by all runs),
    ``theta_1`` the batch fit from it on ``init_tasks``, and ``theta*`` the batch fit from
    ``theta_1`` on every start state (from ``theta_0`` when pre-training is per run), so the
    learner can reach it.
    """
    mdp, r = world.mdp, c.reward
    module = make_reward_model(r.model, mdp.num_features, seed=r.init_seed, dtype=mdp.dtype, device=mdp.device)
    fn = FunctionalReward(module, mdp)
    true_reward = world.true_reward()
    expert = expert_policy_for(mdp, true_reward, c.expert.kind, c.expert.scale)
    fit = {"lr": r.fit.lr, "iters": r.fit.iters, "optimizer": r.fit.optimizer}
    theta1 = pretrain_neural(mdp, fn, expert, starts, runs=runs, demos_per_task=c.learner.init.demos_per_task,
                             horizon=world.horizon, streams=streams, **fit)
    same = bool((theta1 == theta1[:1]).all())
    target = make_neural_target(mdp, fn, expert, true_reward, theta1[0] if same else fn.theta0, **fit)
    learner = NeuralMCEIRL(mdp, fn, theta1, eta=r.eta, schedule=c.learner.schedule, optimizer=r.optimizer,
                           warmup_steps=c.learner.warmup_steps, warmup_eta=c.learner.warmup_eta,
                           radius=math.inf if r.radius is None else r.radius, eval_reward=true_reward)
    return target, learner


def learner_eta(c: Config, mdp, horizon: int | None) -> float:
    """``learner.eta``, with ``auto`` resolved to :func:`~torch_aitl.step_size.default_eta` of ``mdp``
    (over ``horizon`` steps for the finite-horizon model)."""
    return default_eta(mdp, horizon) if c.learner.eta == "auto" else float(c.learner.eta)


def model_horizon(c: Config, world: World) -> int | None:
    """The learner's horizon: ``None`` for the infinite-horizon model, else ``H`` (``learner.horizon``:
    ``finite`` is the world's ``horizon``, ``auto`` the world's own ``finite_horizon``, if any).

    Raises:
        ConfigError: naming the key, for what the ``H``-step model does not cover (a reward network,
            rollout feedback, the curriculum teacher, the hard expert).
    """
    from .checks import fail

    h = c.learner.horizon
    H = None if h == "infinite" else int(world.horizon) if h == "finite" else getattr(world, "finite_horizon", None)
    if H is None:
        return None
    why = f"with the {H}-step model (learner.horizon={h}; learner.horizon=infinite for the infinite-horizon one)"
    if c.reward.neural:
        fail("reward.name", c.reward.name, f"linear {why}")
    if getattr(c.teacher, "feedback", "omniscient") != "omniscient":
        fail("teacher.feedback", c.teacher.feedback, f"'omniscient' {why}")
    if c.teacher.name == "curriculum":
        fail("teacher.name", c.teacher.name, f"one of assistive, agnostic, synthetic, blackbox {why}")
    if c.expert.kind != "soft":
        fail("expert.kind", c.expert.kind, f"'soft' {why}")
    return H


def _world_key(c: Config) -> tuple:
    return ("world", repr(c.env), c.dtype, c.device)


def build_world(cfg: Any, *, shared: dict | None = None) -> World:
    """The world of ``cfg``, the first thing :func:`build_experiment` builds (with ``shared``, the
    cache both take: built once per ``env`` section), e.g. to size a run up front
    (:func:`torch_aitl.app.resources.check_memory`) before the target and the teacher's pools exist."""
    c = load_config(cfg)
    return _memo(shared, _world_key(c), lambda: make_world(c.env, dtype=c.torch_dtype, device=c.device))


def build_experiment(cfg: Any, run_ids: list[int] | None = None, *, shared: dict | None = None,
                     progress: Callable[[str], None] | None = None) -> Experiment:
    """Build an :class:`Experiment` from a config (a Hydra config, a mapping or a
    :class:`~torch_aitl.config.Config`; checked by :func:`~torch_aitl.config.load_config` first).

    ``run_ids``: which runs (their random streams) to build, default ``range(runs)``.
    ``shared``: a cache that :func:`build_experiments` passes to reuse the world, target and
    initial parameters across experiments with the same sections of the config.
    ``progress``: called with the name of each part of the set-up as it starts (``"world"``,
    ``"target"``, ``"initial fit"``, ``"teacher"``), e.g. to show a long set-up's progress.
    """
    step = progress if progress is not None else (lambda name: None)
    c = load_config(cfg)
    device = c.device
    run_ids = list(range(c.runs)) if run_ids is None else list(run_ids)
    R = len(run_ids)
    world_key = _world_key(c)
    step("world")
    world = build_world(c, shared=shared)
    mdp = world.mdp
    streams = RunStreams(c.seed, run_ids, device=device)
    starts = init_starts(world, c.init_tasks)
    H = model_horizon(c, world)
    step("target")
    if c.reward.neural:
        target, learner = _neural_parts(c, world, starts, streams, R)
    else:
        target_key = world_key + ("target", repr(c.expert), c.learner.radius) + (() if H is None else ("horizon", H))
        target = _memo(shared, target_key, lambda: linear_target_from_config(c, world, horizon=H))
        init = c.learner.init
        step("initial fit")

        def first_params() -> Tensor:
            return pretrain_linear(mdp, target, starts, runs=R, method=init.method, lr=init.lr, iters=init.iters,
                                   radius=c.learner.radius, demos_per_task=init.demos_per_task,
                                   horizon=world.horizon, streams=streams, model_horizon=H)

        # Sampled pre-training draws from the runs' streams: never shared, so the streams stay in step.
        lam1 = (first_params() if init.demos_per_task > 0 else
                _memo(shared, target_key + ("init", tuple(c.init_tasks), repr(init), R), first_params).clone())
        kw = dict(eta=learner_eta(c, mdp, H), schedule=c.learner.schedule, radius=c.learner.radius,
                  eval_reward=target.true_reward, warmup_steps=c.learner.warmup_steps, warmup_eta=c.learner.warmup_eta)
        learner = (SequentialMCEIRL(mdp, lam1, **kw) if H is None else FiniteHorizonMCEIRL(mdp, lam1, horizon=H, **kw))
    step("teacher")
    ctx = TeachingContext(mdp, target, torch.nonzero(mdp.initial > 0).squeeze(-1), world.horizon, c.steps, streams,
                          occupancy=demo_occupancies if learner.needs_occupancy else None)
    teacher = make_teacher(c.teacher.name, ctx, **c.teacher.options())
    return Experiment(world, target, learner, teacher, c.steps, Probes.for_world(c.metrics, world), run_ids,
                      init_tasks=c.init_tasks)


def build_experiments(cfgs: Sequence[Any], run_ids: list[int] | None = None) -> list[Experiment]:
    """Build several experiments (e.g. one per teacher) that share what their configs share.

    The world, the teaching target and the learner's initial parameters are built once for all
    the configs whose ``env`` (and ``expert``, ``init_tasks``, ``learner.init``) sections agree,
    and the experiments hold the same objects: the set-up half of one batched program for
    :func:`run_batched`. Each experiment is the one :func:`build_experiment` would build alone
    (the shared parts draw no random numbers, so every run's stream is untouched).
    """
    shared: dict = {}
    return [build_experiment(c, run_ids, shared=shared) for c in cfgs]
