"""The teaching experiment (paper section 6.2): world -> target -> learner <- teacher, all runs batched.

:func:`build_experiment` turns a plain config (the Hydra config of ``train.py``, or a dict) into
an :class:`Experiment`; :meth:`Experiment.run` runs ``steps`` rounds of Algorithm 1 for every run
at once and returns a :class:`History` of per-(step, run) metrics. ``train.py`` adds the logging.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import torch

from .demonstrations import discounted_feature_counts, sample_trajectories
from .envs.car_world import CarWorld, make_car_world
from .envs.variants import make_nonlinear_car_world
from .learners import (
    SequentialMCEIRL,
    batch_groups,
    batch_mce_irl,
    batch_mce_irl_lbfgs,
    project_ball,
    refresh_together,
)
from .mdp import Tensor
from .neural import build_neural_learner, demo_occupancies, expert_policy_for, linear_target_for_expert, make_neural_teacher
from .targets import TeachingTarget, make_target
from .teachers import RunStreams, Teacher, TeachingContext, make_teacher

WORLDS = ("car", "car_nonlinear")

DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass
class Probes:
    """Which tasks and features the metrics follow (Fig. 2b and 2c).

    ``mu_tasks``: tasks ``k`` for ``mu_dist_T{k} = ||mu^{pi_t, s_k} - mu^{pi*, s_k}||``;
    ``feature_gaps``: feature name -> task for ``mu_gap_{name} = |mu^{pi_t,s_k}[f] - mu^{pi*,s_k}[f]|``.
    """

    mu_tasks: tuple[int, ...] = (4, 7)
    feature_gaps: Mapping[str, int] = field(default_factory=lambda: {"grass": 4, "HOV": 7})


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


class Experiment:
    """Sequential MCE-IRL taught by one teacher, ``R`` runs batched.

    Attributes: ``world``, ``target``, ``learner`` (:class:`SequentialMCEIRL`), ``teacher``,
    ``steps``, ``probes``, ``t`` (demonstrations given so far).
    """

    def __init__(self, world: CarWorld, target: TeachingTarget, learner: SequentialMCEIRL, teacher: Teacher,
                 steps: int, probes: Probes, run_ids: list[int]) -> None:
        self.world, self.target, self.learner, self.teacher = world, target, learner, teacher
        self.steps, self.probes, self.run_ids = steps, probes, run_ids
        self.t = 0
        self._probe_index = None
        self.init_tasks: list[int] = []
        self.last_choice = None
        names = world.feature_names
        for f in probes.feature_gaps:
            if f not in names:
                raise ValueError(f"metrics.feature_gaps: unknown feature {f!r}; expected one of {names}")
        for k in list(probes.mu_tasks) + list(probes.feature_gaps.values()):
            if not 0 <= k < world.num_tasks:
                raise ValueError(f"metrics: unknown task index {k}; expected 0..{world.num_tasks - 1}")

    @property
    def runs(self) -> int:
        return len(self.run_ids)

    @property
    def columns(self) -> list[str]:
        """Metric columns of :meth:`step`'s rows (``task`` aside), in a fixed order."""
        return list(self.metrics()) + ["eta"] + list(self.teacher.extra_names)

    def metrics(self) -> dict[str, Tensor]:
        """Current metrics, each ``(R,)``."""
        tgt = self.target
        names, table = self._metric_table(self.learner.params, self.learner.stats)
        out = dict(zip(names, table.unbind(-1)))
        if getattr(tgt, "reward_star", None) is not None:  # a reward module: theta* is not identifiable
            diff = self.learner.reward() - tgt.reward_star
            out["reward_dist"] = diff.norm(dim=-1)
            if tgt.reward_projector is not None:  # without the directions that change no policy
                out["reward_dist_id"] = (diff @ tgt.reward_projector).norm(dim=-1)
        return out

    def _metric_table(self, lam: Tensor, st) -> tuple[list[str], Tensor]:
        """The metrics every learner has, for parameters ``lam (B, d)`` and their stats: the column
        names and one ``(B, C)`` table, in as few tensor operations as possible (:func:`run_batched`
        evaluates it for several experiments at once)."""
        tgt, probes = self.target, self.probes
        if self._probe_index is None:  # a task's probe: the mean over its lanes (one in the paper's world)
            world, names = self.world, self.world.feature_names
            mu_states = world.task_starts(probes.mu_tasks)  # (P, n)
            gap_states = world.task_starts(list(probes.feature_gaps.values()))  # (F, n)
            gap_feats = torch.tensor([names.index(f) for f in probes.feature_gaps], device=gap_states.device)[:, None]
            self._probe_index = (mu_states, tgt.mu_star[mu_states], gap_states, gap_feats,
                                 tgt.mu_star[gap_states, gap_feats], tgt.expert_value @ self.world.mdp.initial)
        mu_states, mu_ref, gap_states, gap_feats, gap_ref, expert_v0 = self._probe_index
        cols = [(lam - tgt.lam_star).norm(dim=-1, keepdim=True),
                (st.mu[:, mu_states] - mu_ref).norm(dim=-1).mean(-1),  # (B, P)
                (st.mu[:, gap_states, gap_feats] - gap_ref).abs().mean(-1),  # (B, F)
                (expert_v0 - st.value @ self.world.mdp.initial).unsqueeze(-1)]
        names = (["lambda_dist"] + [f"mu_dist_T{k}" for k in probes.mu_tasks]
                 + [f"mu_gap_{f}" for f in probes.feature_gaps] + ["value_gap"])
        return names, torch.cat(cols, dim=-1)

    def _shares_metrics(self, other: "Experiment") -> bool:
        """Whether ``other``'s metric table is this one's formula (same world, target and probes)."""
        a, b = self.target, other.target
        return (self.world is other.world or self.world.mdp is other.world.mdp
                or (self.world.start_states.equal(other.world.start_states)
                    and self.world.feature_names == other.world.feature_names
                    and torch.equal(self.world.mdp.initial, other.world.mdp.initial))) and (
            tuple(self.probes.mu_tasks) == tuple(other.probes.mu_tasks)
            and dict(self.probes.feature_gaps) == dict(other.probes.feature_gaps)
            and all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("lam_star", "mu_star", "expert_value")))

    def step(self) -> dict[str, Tensor]:
        """Give one demonstration to every run and update; returns this step's metrics and choices."""
        choice, eta, _ = self._teach()
        return self._report(choice, eta)

    def _teach(self, refresh: bool = True) -> tuple[Any, float, bool]:
        """Choose and apply this step's demonstrations. With ``refresh=False`` a
        :class:`SequentialMCEIRL` learner only updates its parameters and the last value returned
        is ``True``: its stats are left for :func:`run_batched` to refresh."""
        self.t += 1
        choice = self.teacher.choose(self.learner, self.t)
        eta = self.learner.eta_t()
        pending = not refresh and choice.rho_xi is None and type(self.learner) is SequentialMCEIRL
        if pending:
            self.learner.update(choice.starts, choice.mu_xi)
        elif choice.rho_xi is None:
            self.learner.step(choice.starts, choice.mu_xi)
        else:
            self.learner.step(choice.starts, choice.mu_xi, rho_xi=choice.rho_xi)
        self.last_choice = choice
        return choice, eta, pending

    def _report(self, choice: Any, eta: float, metrics: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        out = self.metrics() if metrics is None else metrics
        out["task"] = self.world.task_of(choice.starts)
        out["eta"] = torch.full((self.runs,), eta, dtype=self.world.mdp.dtype, device=self.world.mdp.device)
        out.update(choice.extras)
        return out

    def run(self, callback: Callable[[int, dict[str, Tensor]], None] | None = None) -> History:
        """Run the remaining steps. ``callback(t, row)`` sees step 0 (initial) and every step."""
        hist, record = self._recorder(callback)
        while self.t < self.steps:
            row = self.step()
            record(self.t, row)
        return hist

    def _recorder(self, callback) -> tuple[History, Callable[[int, dict[str, Tensor]], None]]:
        """A fresh :class:`History` and the function that records a row into it (step 0 recorded)."""
        hist = History({}, [], {})

        def record(t, row):
            for k, v in row.items():
                if k == "task":
                    hist.tasks.append(v)
                elif k in ("lambda_dist", "reward_dist", "reward_dist_id", "value_gap") or k.startswith(("mu_dist_", "mu_gap_")):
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
        """The output policy's quality: Algorithm 3 (``lambda_avg``) for agnostic, else ``pi_{T+1}``."""
        averaged = self.teacher.name == "agnostic"
        mdp, tgt = self.world.mdp, self.target
        from .evaluation import policy_value

        pol = self.learner.output_policy(averaged)
        value = policy_value(mdp, pol, tgt.true_reward) @ mdp.initial
        lam = self.learner.averaged_params() if averaged else self.learner.params
        return {
            "output": "lambda_avg (Algorithm 3)" if averaged else "pi_{T+1} (Algorithm 4)",
            "output_value_gap_mean": float((tgt.expert_value @ mdp.initial - value).mean()),
            "output_lambda_dist_mean": float((lam - tgt.lam_star).norm(dim=-1).mean()),
            "final_lambda_dist_mean": float((self.learner.params - tgt.lam_star).norm(dim=-1).mean()),
            **({"final_reward_dist_id_mean": float(self.metrics()["reward_dist_id"].mean())}
               if getattr(tgt, "reward_projector", None) is not None else {}),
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
        taught = {i: experiments[i]._teach(refresh=False) for i in active}
        pending = [g for g in ([i for i in g if i in taught and taught[i][2]] for g in groups) if g]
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
            recorders[i][1](experiments[i].t, experiments[i]._report(*taught[i][:2], metrics.get(i)))
    return [h for h, _ in recorders]


def _get(cfg: Mapping, key: str, default=None):
    cur: Any = cfg
    for part in key.split("."):
        if cur is None or part not in cur:
            return default
        cur = cur[part]
    return cur


def build_world(cfg: Mapping, dtype: torch.dtype, device: str) -> CarWorld:
    env = _get(cfg, "env", {}) or {}
    name = env.get("name", "car")
    if name not in WORLDS:
        raise ValueError(f"env.name: unknown world {name!r}; expected one of {list(WORLDS)}")
    lanes = env.get("lanes")
    if name == "car_nonlinear":  # true reward not linear in phi (torch_aitl.envs.variants)
        return make_nonlinear_car_world(
            seed=int(env.get("layout_seed", 0)), lanes=lanes, rows=int(env.get("rows", 10)),
            gamma=float(env.get("gamma", 0.99)), slip=float(env.get("slip", 0.0)),
            normalize_weights=bool(env.get("normalize_weights", True)), weights=env.get("weights"),
            interactions=env.get("interactions"), dtype=dtype, device=device,
        )
    return make_car_world(
        seed=int(env.get("layout_seed", 0)), lanes=lanes, rows=int(env.get("rows", 10)),
        gamma=float(env.get("gamma", 0.99)), slip=float(env.get("slip", 0.0)),
        normalize_weights=bool(env.get("normalize_weights", True)), weights=env.get("weights"),
        dtype=dtype, device=device, lanes_per_task=env.get("lanes_per_task", 1), sparse=bool(env.get("sparse", True)),
    )


INIT_METHODS = ("lbfgs", "gradient")


def init_starts(world: CarWorld, init_tasks) -> Tensor:
    """``(len(init_tasks) * lanes_per_task,)`` the start states of every lane of the initial tasks."""
    try:
        return world.task_starts(init_tasks).reshape(-1)
    except ValueError as err:
        raise ValueError(f"init_tasks: {err}") from None


def initial_parameters(world: CarWorld, target: TeachingTarget, init_tasks, *, runs: int, lr: float, iters: int,
                       radius: float, demos_per_task: int = 0, streams: RunStreams | None = None,
                       method: str = "lbfgs") -> torch.Tensor:
    """``lambda_1 (R, d)``: batch MCE-IRL from 0 on the start states of ``init_tasks`` (NOTES.md, note 4).

    The start states are those of every lane of the tasks (one per task in the paper's world).
    ``demos_per_task = 0`` fits the expert's exact feature expectations there (same for every run);
    ``> 0`` fits that many sampled expert demonstrations per lane, drawn from each run's stream.
    ``method="lbfgs"`` fits to convergence (the learner fully has those skills), then projects onto
    Omega; ``"gradient"`` runs ``iters`` projected gradient steps of size ``lr`` (a partial fit).
    """
    if method not in INIT_METHODS:
        raise ValueError(f"learner.init.method: unknown {method!r}; expected one of {INIT_METHODS}")
    mdp = world.mdp
    d = mdp.num_features
    starts = init_starts(world, init_tasks)
    if not len(starts):
        return torch.zeros(runs, d, dtype=mdp.dtype, device=mdp.device)

    def fit(mu: torch.Tensor) -> torch.Tensor:  # (K, d) or (R, K, d) -> (d,) or (R, d)
        if method == "gradient":
            return batch_mce_irl(mdp, mu, starts, lr=lr, iters=iters, radius=radius)
        if mu.dim() == 3:  # set-up only: one L-BFGS fit per run
            return torch.stack([fit(m) for m in mu])
        return project_ball(batch_mce_irl_lbfgs(mdp, mu, starts), radius)

    if demos_per_task <= 0:
        return fit(target.mu_expert[starts]).expand(runs, -1).clone()
    if streams is None:
        raise ValueError("initial_parameters: sampled pre-training needs run streams")
    H = world.horizon
    u = streams.uniform(len(starts) * demos_per_task, H, 2)  # (R, K*N, H, 2)
    rep = starts.repeat_interleave(demos_per_task).repeat(runs)
    demos = sample_trajectories(mdp, target.expert_policy, rep, horizon=H, uniforms=u.reshape(-1, H, 2))
    mu = discounted_feature_counts(mdp, demos).reshape(runs, len(starts), demos_per_task, d).mean(2)
    return fit(mu)


def _plain(x: Any) -> Any:
    """A config subtree as plain, hashable-by-json data (dicts sorted, sequences as lists)."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))}
    if isinstance(x, (list, tuple)) or type(x).__name__ == "ListConfig":
        return [_plain(v) for v in x]
    return x


def _memo(shared: dict | None, key: tuple, make: Callable[[], Any]) -> Any:
    """``make()``, or its earlier result for the same ``key`` when a ``shared`` cache is given."""
    if shared is None:
        return make()
    k = json.dumps(_plain(list(key)), sort_keys=True, default=str)
    if k not in shared:
        shared[k] = make()
    return shared[k]


def build_experiments(cfgs: Sequence[Mapping], run_ids: list[int] | None = None) -> list[Experiment]:
    """Build several experiments (e.g. one per teacher) that share what their configs share.

    The world, the teaching target and the learner's initial parameters are built once for all
    the configs whose ``env`` (and ``expert``, ``init_tasks``, ``learner.init``) sections agree,
    and the experiments hold the same objects: the set-up half of one batched program for
    :func:`run_batched`. Each experiment is the one :func:`build_experiment` would build alone
    (the shared parts draw no random numbers, so every run's stream is untouched).
    """
    shared: dict = {}
    return [build_experiment(c, run_ids, shared=shared) for c in cfgs]


def build_experiment(cfg: Mapping, run_ids: list[int] | None = None, *, shared: dict | None = None) -> Experiment:
    """Build an :class:`Experiment` from a config mapping (see ``conf/config.yaml`` for the keys).

    ``shared``: a cache that :func:`build_experiments` passes to reuse the world, target and
    initial parameters across experiments with the same sections of the config.
    """
    dtype_name = str(_get(cfg, "dtype", "float64"))
    if dtype_name not in DTYPES:
        raise ValueError(f"dtype: unknown {dtype_name!r}; expected one of {sorted(DTYPES)}")
    dtype, device = DTYPES[dtype_name], str(_get(cfg, "device", "cpu"))
    steps, runs, seed = int(_get(cfg, "steps", 300)), int(_get(cfg, "runs", 30)), int(_get(cfg, "seed", 0))
    if steps <= 0:
        raise ValueError(f"steps: expected a positive number of demonstrations, got {steps}")
    if runs <= 0:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    run_ids = list(range(runs)) if run_ids is None else list(run_ids)
    world_key = ("world", _get(cfg, "env", {}) or {}, dtype_name, device)
    world = _memo(shared, world_key, lambda: build_world(cfg, dtype, device))
    mdp = world.mdp

    lcfg = _get(cfg, "learner", {}) or {}
    eta, radius = float(lcfg.get("eta", 0.5)), float(lcfg.get("radius", 10 * mdp.num_features**0.5))
    if eta <= 0:
        raise ValueError(f"learner.eta: expected a positive learning rate, got {eta}")
    if radius <= 0:
        raise ValueError(f"learner.radius: expected > 0, got {radius}")
    ecfg = _get(cfg, "expert", {}) or {}
    kind, scale = str(ecfg.get("kind", "soft")), float(ecfg.get("scale", 10.0))
    rcfg = _get(cfg, "reward", {}) or {}
    neural_reward = str(rcfg.get("name", "linear")) != "linear"  # a reward module (torch_aitl.neural)
    streams = RunStreams(seed, run_ids, device=device)
    icfg = lcfg.get("init", {}) or {}
    init_tasks = _get(cfg, "init_tasks", [0, 1, 2, 3])
    schedule = str(lcfg.get("schedule", "constant"))
    if neural_reward:
        if kind != "soft":  # the likelihood of a deterministic expert grows without bound with the reward's scale
            raise ValueError(f"expert.kind={kind!r}: a reward network needs expert.kind=soft (a hard expert has no "
                             "finite MCE-IRL optimum; the linear learner bounds it by Omega)")
        starts = init_starts(world, init_tasks)  # every lane of each task: pretrain's "tasks" are these starts
        target, learner = build_neural_learner(
            rcfg, mdp, expert_policy_for(mdp, world.reward(), kind, scale), world.reward(), starts,
            range(len(starts)), runs=len(run_ids), horizon=world.horizon, schedule=schedule,
            demos_per_task=int(icfg.get("demos_per_task", 0)), streams=streams,
        )
    else:
        def linear_target() -> TeachingTarget:
            if getattr(world, "true_reward", None) is None:  # the paper's world: the true reward is linear in phi
                return make_target(
                    mdp, world.true_weights, expert=kind, scale=scale,
                    radius=radius, fit_lr=float(ecfg.get("fit_lr", 0.5)), fit_iters=int(ecfg.get("fit_iters", 3000)),
                )
            # misspecified: lambda* is the best linear fit to the expert
            expert = expert_policy_for(mdp, world.true_reward, kind, scale)
            fit = {} if kind == "soft" else {"fit_lr": float(ecfg.get("fit_lr", 0.5)),
                                             "fit_iters": int(ecfg.get("fit_iters", 3000))}
            return linear_target_for_expert(mdp, expert, world.true_reward, radius=radius, **fit)

        target_key = world_key + ("target", ecfg, radius)
        target = _memo(shared, target_key, linear_target)
        demos_per_task = int(icfg.get("demos_per_task", 0))

        def first_params() -> Tensor:
            return initial_parameters(
                world, target, init_tasks, runs=len(run_ids), lr=float(icfg.get("lr", 0.5)),
                iters=int(icfg.get("iters", 300)), radius=radius, demos_per_task=demos_per_task,
                streams=streams, method=str(icfg.get("method", "lbfgs")),
            )

        # Sampled pre-training draws from the runs' streams: never shared, so the streams stay in step.
        lam1 = (first_params() if demos_per_task > 0 else
                _memo(shared, target_key + ("init", init_tasks, icfg, len(run_ids)), first_params).clone())
        learner = SequentialMCEIRL(mdp, lam1, eta=eta, schedule=schedule, radius=radius,
                                   eval_reward=target.true_reward)
    tcfg = dict(_get(cfg, "teacher", {}) or {})
    name = str(tcfg.pop("name", "assistive"))
    starts = torch.nonzero(mdp.initial > 0).squeeze(-1)
    if neural_reward:  # the learner needs the demonstrations' state occupancies
        ctx = TeachingContext(mdp, target, starts, world.horizon, steps, streams, occupancy=demo_occupancies)
        teacher = make_neural_teacher(name, ctx, **tcfg)
    else:
        ctx = TeachingContext(mdp, target, starts, world.horizon, steps, streams)
        teacher = make_teacher(name, ctx, **{k: v for k, v in tcfg.items()})
    mcfg = _get(cfg, "metrics", {}) or {}
    probes = Probes(tuple(mcfg.get("mu_tasks", (4, 7))), dict(mcfg.get("feature_gaps", {"grass": 4, "HOV": 7})))
    exp = Experiment(world, target, learner, teacher, steps, probes, run_ids)
    exp.init_tasks = [int(k) for k in init_tasks]
    return exp
