"""The one source of defaults and types of every config: structured configs, checked once.

Every config group is a dataclass (its fields are the keys, its field defaults THE defaults,
each field's ``check`` says what is allowed; the checks are :mod:`torch_aitl.checks`). The
command lines put each dataclass's defaults into Hydra's ConfigStore
(:func:`torch_aitl.app.config.register`), so ``conf/config.yaml`` only selects options (``env: car``,
``teacher: assistive``) and the YAML files cannot disagree with Python: there are no group YAML
files. :func:`load_config` turns any config (Hydra's composed ``DictConfig``, a checkpoint's
saved YAML, or a plain dict in a test or script) into a typed :class:`Config` by the same
rules: a group option chosen by its ``name`` (a dict's ``teacher: {name: agnostic}`` gets
exactly what ``teacher=agnostic`` gets on the command line, ``learner.schedule`` included), the
missing keys filled from the dataclasses, and every value checked before anything is built.
A bad value raises :class:`ConfigError` with one line naming the key, the value and what is
expected; that includes values that only overflow later (see :func:`_check_scales`).

Hydra composes untyped dicts on purpose: a typed node would reject ``steps=abc`` inside Hydra,
with a multi-line error and exit code 1, before this module could name the key.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any, Mapping

from .checks import (
    ConfigError, anything, auto_or, boolean, fail, integer, integer_list, mapping_of, number, number_list, one_of, opt, optional,
    plain, string, task_map,
)
from .mdp import DTYPES

__all__ = [
    "Config", "ConfigError", "EnvConfig", "CarEnvConfig", "NonlinearCarEnvConfig", "LearnerConfig", "InitConfig",
    "TeacherConfig", "AgnosticConfig", "AssistiveConfig", "SyntheticConfig", "BlackboxConfig", "CurriculumConfig",
    "RewardConfig",
    "LinearRewardConfig", "NeuralRewardConfig", "FitConfig", "ExpertConfig", "MetricsConfig", "LoggingConfig",
    "ENVS", "TEACHERS", "REWARDS", "SCHEDULES", "FEEDBACKS", "CURRICULUM_VARIANTS", "CURRICULUM_AGGREGATES",
    "CURRICULUM_EXPERTS",
    "EXPERTS", "OPTIMIZERS", "FIT_OPTIMIZERS", "BATCH_METHODS",
    "DTYPES", "TEACHER_PRESETS", "ScotConfig", "load_config", "load_scot_config", "validate", "register_env",
    "group_defaults", "build_section", "load_group", "check_device",
]

SCHEDULES = ("constant", "inv_sqrt", "inv_t", "warmup")
FEEDBACKS = ("omniscient", "rollouts")
CURRICULUM_VARIANTS = ("cur", "learner")
CURRICULUM_AGGREGATES = ("demo", "start")
CURRICULUM_EXPERTS = ("target", "optimal")
EXPERTS = ("soft", "optimal")
#: The optimisers of batch MCE-IRL of a linear reward (torch_aitl.learners.batch_mce_irl; learner.init.method).
BATCH_METHODS = ("gradient", "newton", "lbfgs", "damped")
#: The torch.optim optimisers of a reward module's fit (reward.fit.optimizer; the fit command's fit.optimizer).
FIT_OPTIMIZERS = ("lbfgs", "adam", "sgd")
#: The neural learner's teaching step (reward.optimizer): Algorithm 2's step, or Adam's.
OPTIMIZERS = ("sgd", "adam")
LEARNER_HORIZONS = ("auto", "finite", "infinite")
SCOT_LEARNERS = ("mce_irl", "birl")


# ------------------------------------------------------------------------------------- schemas


@dataclass
class EnvConfig:
    """Base of a world's config (group ``env``): ``name`` picks the schema, :meth:`build` the world.

    A new world registers a subclass with :func:`register_env`; the defaults of :meth:`num_tasks`
    and :meth:`feature_names` (``None``: known only once built) leave the task and feature checks
    to the experiment's constructor.
    """

    name: str = opt("", string, "which world (the schema)")

    def build(self, *, dtype, device):
        raise NotImplementedError

    def num_tasks(self) -> int | None:
        return None

    def feature_names(self) -> tuple[str, ...] | None:
        return None

    def max_feature_norm(self) -> float | None:
        """``max_s ||phi(s)||_2`` (``None``: unknown until built)."""
        return None

    def discount(self) -> float | None:
        """``gamma`` (``None``: unknown until built; the scale checks are then left out)."""
        return None

    def max_reward(self, scale: float) -> float | None:
        """Bound on ``|R(s)|`` of the expert's reward ``scale * true reward`` (``None``: unknown)."""
        return None

    def check(self) -> None:
        """Cross-field checks of this world's config (raise :class:`ConfigError`)."""


@dataclass
class CarEnvConfig(EnvConfig):
    """The car world of the paper (docs/car-world.md; :func:`torch_aitl.envs.car_world.make_car_world`)."""

    name: str = opt("car", string, "the paper's car world")
    layout_seed: int = opt(0, integer(0), "the seeded draw of cars, stones and pedestrians")
    rows: int = opt(10, integer(1), "rows per lane (the horizon)")
    gamma: float = opt(0.99, number(0, 1, hi_open=True, what="a discount in [0, 1)"), "discount")
    slip: float = opt(0.0, number(0, 1, what="a probability in [0, 1]"),
                      "probability an action is replaced by a uniform one (0: deterministic, as the paper)")
    normalize_weights: bool = opt(True, boolean, "L1-normalise the true weights (the paper's ||w||_1 <= 1)")
    weights: list | None = opt(None, optional(number_list), "10 true weights; null: Table 1")
    lanes: list | None = opt(None, anything, "lane specs {name, columns, objects}; null: the paper's eight lanes")
    lanes_per_task: int = opt(1, integer(1, what="lanes drawn per task"), "161 states at 1, ~10^6 at 6250")
    sparse: bool = opt(True, boolean, "sparse successor transitions (false: the dense (S, A, S) tensor)")

    def build(self, *, dtype, device):
        from .envs.car_world import make_car_world

        return make_car_world(self.layout_seed, lanes=self.lanes, rows=self.rows, gamma=self.gamma, slip=self.slip,
                              normalize_weights=self.normalize_weights, weights=self.weights, dtype=dtype,
                              device=device, lanes_per_task=self.lanes_per_task, sparse=self.sparse)

    def num_tasks(self) -> int:
        from .envs.car_world import DEFAULT_LANES

        return len(self.lanes) if self.lanes is not None else len(DEFAULT_LANES)

    def feature_names(self) -> tuple[str, ...]:
        from .envs.car_world import FEATURE_NAMES

        return FEATURE_NAMES

    def _weights(self) -> list[float]:
        from .envs.car_world import TABLE1_WEIGHTS

        return list(TABLE1_WEIGHTS) if self.weights is None else self.weights

    def discount(self) -> float:
        return self.gamma

    def max_feature_norm(self) -> float:
        return math.sqrt(3.0)  # 0/1 features: one cell type, and one of car1/nocar1 and of ped1/noped1

    def max_reward(self, scale: float) -> float:
        # phi is 0/1 with one cell type and two of the four look-ahead features set: |<w, phi>| <= ||w||_1.
        w = self._weights()
        return scale * (1.0 if self.normalize_weights else sum(abs(x) for x in w))

    def check(self) -> None:
        from .envs.car_world import FEATURE_NAMES

        w = self.weights
        if w is not None and len(w) != len(FEATURE_NAMES):
            fail("env.weights", w, f"{len(FEATURE_NAMES)} numbers ({', '.join(FEATURE_NAMES)})")
        if self.normalize_weights and not any(self._weights()) and not self._interaction_weights():
            fail("env.weights", w, "at least one non-zero weight (normalize_weights divides by their L1 norm)")
        if self.lanes is not None and (not isinstance(self.lanes, (list, tuple)) or not self.lanes):
            fail("env.lanes", self.lanes, "a non-empty list of lane specs, or null")

    def _interaction_weights(self) -> list[float]:
        return []


@dataclass
class NonlinearCarEnvConfig(CarEnvConfig):
    """The car world with a true reward that is not linear in the features (:mod:`torch_aitl.envs.variants`).

    ``weights`` null: the carpool variant's linear part; ``interactions`` null: its product term
    ``HOV x car1`` (weight -5); ``lanes`` null: the paper's T0-T6 and the carpool T7.
    """

    name: str = opt("car_nonlinear", string, "the car world with a nonlinear true reward")
    interactions: list | None = opt(None, anything, "[{features: [f, g, ...], weight: c}]; null: the carpool term")

    def build(self, *, dtype, device):
        from .envs.variants import make_nonlinear_car_world

        return make_nonlinear_car_world(
            self.layout_seed, lanes=self.lanes, rows=self.rows, gamma=self.gamma, slip=self.slip,
            weights=self.weights, interactions=self.interactions, normalize_weights=self.normalize_weights,
            dtype=dtype, device=device, lanes_per_task=self.lanes_per_task, sparse=self.sparse)

    def num_tasks(self) -> int:
        from .envs.variants import CARPOOL_LANES

        return len(self.lanes) if self.lanes is not None else len(CARPOOL_LANES)

    def _weights(self) -> list[float]:
        from .envs.variants import CARPOOL_WEIGHTS

        return list(CARPOOL_WEIGHTS) if self.weights is None else self.weights

    def _interaction_weights(self) -> list[float]:
        from .envs.variants import CARPOOL_INTERACTIONS

        if self.interactions is None:
            return [i.weight for i in CARPOOL_INTERACTIONS]
        return [i.get("weight", 0.0) if isinstance(i, Mapping) else 0.0 for i in self.interactions]

    def max_reward(self, scale: float) -> float:
        if self.normalize_weights:
            return scale  # |R| <= 1 after dividing by ||w||_1 + sum |c_j|
        return scale * (sum(abs(x) for x in self._weights()) + sum(abs(c) for c in self._interaction_weights()))

    def check(self) -> None:
        from .envs.car_world import FEATURE_NAMES

        for j, inter in enumerate(self.interactions or []):
            feats = inter.get("features") if isinstance(inter, Mapping) else None
            ok = isinstance(feats, (list, tuple)) and len(feats) >= 2 and all(f in FEATURE_NAMES for f in feats)
            if not ok:
                fail(f"env.interactions[{j}].features", feats, f">= 2 feature names from {list(FEATURE_NAMES)}")
            number(what="a finite number")(f"env.interactions[{j}].weight", inter.get("weight"))
        super().check()


@dataclass
class InitConfig:
    """Pre-training on ``init_tasks`` (batch MCE-IRL, paper eq. 1 and 3)."""

    method: str = opt("newton", one_of(BATCH_METHODS),
                      "newton | lbfgs | damped (damped Newton): fit to convergence; gradient: `iters` projected "
                      "gradient steps of size `lr`")
    lr: float = opt(0.5, number(0, lo_open=True, what="a positive finite step size"), "step size of `gradient`")
    iters: int = opt(300, integer(0), "steps of `gradient`")
    demos_per_task: int = opt(0, integer(0, what="0: exact"),
                              "0: the expert's exact feature expectations; N > 0: N sampled demos per start state")


@dataclass
class LearnerConfig:
    """Sequential MCE-IRL (Algorithm 2): ``lambda <- Proj_Omega[lambda - eta_t (mu^{pi_t, s} - mu^xi)]``."""

    name: str = opt("mce_irl", one_of(("mce_irl",)), "the sequential MCE-IRL learner")
    eta: float | str = opt("auto", auto_or(number(0, lo_open=True, what="a positive finite learning rate, or auto")),
                           "learning rate, or the schedule's scale; auto (the default): scaled to the MDP, "
                           "0.5 (B_car / B)^2 to two figures, B = max_s max_pi E[sum_t gamma^t ||phi(s_t)||] the bound on "
                           "||mu^{pi, s}|| (<= max||phi|| / (1 - gamma)): the paper's 0.5 on its car world, 0.014 on "
                           "FrozenLake-v1 (torch_aitl.step_size; the value used is in summary.json's learner.eta)")
    schedule: str = opt("constant", one_of(SCHEDULES), "constant | inv_sqrt (eta / sqrt(t)) | inv_t (eta / t) | "
                        "warmup (warmup_eta / sqrt(t) for t <= warmup_steps, then eta)")
    warmup_steps: int = opt(0, integer(0), "schedule=warmup: the steps of warmup_eta / sqrt(t)")
    warmup_eta: float = opt(0.5, number(0, lo_open=True, what="a positive finite learning rate"),
                            "schedule=warmup: the warm-up's scale")
    radius: float = opt(31.6227766, number(0, lo_open=True, what="a positive finite radius r of Omega"),
                        "r, Omega = {||lambda||_2 <= r}; about 10 sqrt(d) for the car world's d = 10")
    horizon: str = opt("auto", one_of(LEARNER_HORIZONS),
                       "auto: the world's own model (finite-horizon on seals' environments, else infinite) | "
                       "finite: soft VI over env.horizon steps (time-indexed policies) | infinite")
    init: InitConfig = field(default_factory=InitConfig)


@dataclass
class TeacherConfig:
    """Base of a teacher's config (group ``teacher``); the other fields are the teacher's options."""

    name: str = opt("", string, "which teacher")

    def options(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "name"}

    def check(self) -> None:
        pass


@dataclass
class AgnosticConfig(TeacherConfig):
    """Algorithm 3: i.i.d. expert demonstrations; selecting it sets ``learner.schedule=inv_sqrt`` (Theorem 1)."""

    name: str = opt("agnostic", string, "Algorithm 3")


@dataclass
class AssistiveConfig(TeacherConfig):
    """Algorithm 4: the argmin of objective (6) over a pool."""

    name: str = opt("assistive", string, "Algorithm 4")
    demos_per_start: int = opt(5, integer(0), "N sampled expert demonstrations per start state (per run)")
    include_expected: bool = opt(True, boolean, "also offer the exact expert feature expectations mu^{pi^E, s}")
    feedback: str = opt("omniscient", one_of(FEEDBACKS),
                        "omniscient: sees lambda_t and eta (Algorithm 4); rollouts: estimates them from "
                        "`rollouts` trajectories of the learner per step (docs/teachers.md)")
    rollouts: int = opt(4, integer(1, what="learner trajectories observed per step"),
                        "feedback=rollouts: trajectories of pi_t the teacher sees per step, from s ~ P0")
    forget: float = opt(0.0, number(0, 1, hi_open=True, what="a forgetting factor in [0, 1)"),
                        "feedback=rollouts: weight of older rollouts per step (0: this step's only; older ones "
                        "describe older policies and pull the estimate back)")
    fit_iters: int = opt(5, integer(0), "feedback=rollouts: warm-started MCE-IRL steps per step")
    init_iters: int = opt(200, integer(0), "feedback=rollouts: MCE-IRL steps of the first estimate (from 0)")
    fit_lr: float = opt(0.5, number(0, lo_open=True, what="a positive finite step size"),
                        "feedback=rollouts: step size of the estimate's projected gradient ascent")
    eta0: float = opt(0.5, number(0, lo_open=True, what="a positive finite learning rate"),
                      "feedback=rollouts: the estimate of eta before any step was seen (the paper's car-world eta: "
                      "the teacher knows the family, not this learner); eta_hat stays in [eta0 / 100, 100 eta0]")

    def check(self) -> None:
        if self.demos_per_start == 0 and not self.include_expected:
            fail("teacher.demos_per_start", 0, "an integer >= 1 (or 0 with teacher.include_expected=true)")


@dataclass
class CurriculumConfig(TeacherConfig):
    """Yengera et al. (NeurIPS 2021): the pool's demonstration hardest for the learner, easiest for the expert."""

    name: str = opt("curriculum", string, "the curriculum teacher (reads only pi_t)")
    variant: str = opt("cur", one_of(CURRICULUM_VARIANTS),
                       "cur: sum log pi^E - log pi_t (the paper's CUR); learner: sum -log pi_t (Cur-L, no expert policy; "
                       "aggregate=start sums it over the start's rollouts, as the authors)")
    aggregate: str = opt("start", one_of(CURRICULUM_AGGREGATES),
                         "start: the start state whose rollouts' ratios sum highest, taught by the expert's exact "
                         "mu^{pi^E, s} (the authors' car-world code); demo: the best rollout itself (an argmax over "
                         "samples picks the rarest ones: docs/teachers.md)")
    demos_per_start: int = opt(5, integer(1), "M expert rollouts per start state (per run): the pool")
    expert: str = opt("target", one_of(CURRICULUM_EXPERTS),
                      "the pi^E of the ratio: target (the experiment's expert) | optimal (the hard-optimal policy of "
                      "the true reward, for any reward model: the authors')")


@dataclass
class SyntheticConfig(TeacherConfig):
    """The unconstrained optimum mu^syn of objective (6) (Delta = 0)."""

    name: str = opt("synthetic", string, "mu^syn (linear rewards only)")
    beta: float | None = opt(None, optional(number(0, lo_open=True, what="a positive finite beta, or null")),
                             "null: 1 / eta_t")


@dataclass
class BlackboxConfig(TeacherConfig):
    """Demonstrates from the start state where the learner's true-reward value falls furthest short."""

    name: str = opt("blackbox", string, "does not see lambda_t")


def scot_starts(key, v):
    if v in ("initial", "all"):
        return v
    if isinstance(v, (list, tuple)) and v:
        return integer_list(key, v)
    fail(key, v, "'initial' (the support of P0), 'all' (every non-terminal state) or a non-empty list of states")


@dataclass
class ScotConfig:
    """``aitl-scot``: SCOT (Brown and Niekum, AAAI 2019) on a world of the ``env`` group,
    and the batch MCE-IRL learner fitted on its set against random sets of the same size."""

    env: EnvConfig = field(default_factory=CarEnvConfig)
    starts: Any = opt("initial", scot_starts, "the candidates' start states: initial | all | a list")
    per_start: int = opt(1, integer(1), "expert rollouts per start state (the candidate pool)")
    horizon: int | None = opt(None, optional(integer(1)), "rollout length; null: the MDP's depth (required if unbounded)")
    random_sets: int = opt(10, integer(0), "random teaching sets of the SCOT set's size to compare with")
    seed: int = opt(0, integer(0), "seeds the rollouts (seed) and the random sets (seed + 1)")
    radius: float | None = opt(None, optional(number(0, lo_open=True, what="a positive finite radius, or null")),
                               "the learner's Omega; null: 10 sqrt(d), the sequential learner's default")
    learner_lr: float = opt(0.5, number(0, lo_open=True, what="a positive finite step size"),
                            "step size of the learner's projected gradient ascent")
    learner_iters: int = opt(1000, integer(1), "its steps")
    learner: str = opt("mce_irl", one_of(SCOT_LEARNERS),
                       "mce_irl: batch MCE-IRL (feature matching, for trajectories that run to their end) | birl: "
                       "Bayesian IRL of the sets' (s, a) pairs (any length; the paper's evaluation)")
    alpha: float = opt(100.0, number(0, lo_open=True, what="a positive finite rationality"),
                       "learner=birl: the Boltzmann rationality (the paper's 100)")
    birl_q: str = opt("hard", one_of(("hard", "soft")), "learner=birl: the Q of the likelihood (hard: the paper's)")
    worlds: int = opt(1, integer(1), "run on this many worlds, env.seed, env.seed + 1, ... (env=random_grid), "
                      "and report each and their mean")
    dtype: str = opt("float64", one_of(DTYPES), "float64 | float32")
    device: str = opt("cpu", string, "cpu | cuda[:N]")
    threads: int = opt(1, integer(1, what="torch intra-op threads"), "torch intra-op threads")
    overwrite: bool = opt(False, boolean, "replace what the output directory already holds (deleted first)")


def load_scot_config(cfg: Any) -> ScotConfig:
    """The typed, checked :class:`ScotConfig` of ``cfg`` (a Hydra config or a mapping), as :func:`load_config`."""
    if isinstance(cfg, ScotConfig):
        return cfg
    raw = mapping_of(cfg)
    implied: dict = {}
    env = load_group("env", raw.pop("env", None), "car", implied)
    # A world's option may set keys of train.py's config (IMPLIED: Hydra composes them in as a `_global_`
    # option); SCOT has none of them. Left as implied they are dropped; set to anything else, refused below.
    own = {f.name for f in fields(ScotConfig)}
    for over in implied.values():
        for k, v in over.items():
            if k not in own and raw.get(k) == v:
                raw.pop(k)
    top = build_section(ScotConfig, raw, "")
    top.env = env
    env.check()
    if top.worlds > 1 and not hasattr(env, "seed"):
        fail("worlds", top.worlds, f"1 with env={env.name} (more worlds are drawn by env.seed, which it has not)")
    check_device(top.device)
    return top


@dataclass
class FitConfig:
    """Batch MCE-IRL of a reward module: pre-training on init_tasks and theta*."""

    optimizer: str = opt("lbfgs", one_of(FIT_OPTIMIZERS), "lbfgs (to convergence) | adam | sgd (iters full-batch steps)")
    lr: float = opt(1.0, number(0, lo_open=True, what="a positive finite step size"), "step size")
    iters: int = opt(200, integer(0), "iterations")


@dataclass
class RewardConfig:
    """Base of the reward's config (group ``reward``)."""

    name: str = opt("linear", string, "which reward")

    @property
    def neural(self) -> bool:
        return False

    def check(self) -> None:
        pass


@dataclass
class LinearRewardConfig(RewardConfig):
    """The paper's ``R(s) = <lambda, phi(s)>``, learned with the ``learner.*`` settings."""

    name: str = opt("linear", string, "linear in the features")


def _mlp_model() -> dict:
    return {"_target_": "torch_aitl.rewards.MLPReward", "hidden": [32, 32], "activation": "tanh", "zero_output": True}


@dataclass
class NeuralRewardConfig(RewardConfig):
    """A reward module ``R_theta(phi(s))`` learned by sequential MCE-IRL (``learner.schedule`` applies;
    ``learner.eta``, ``learner.radius`` and ``learner.init.{method, lr, iters}`` are the linear learner's)."""

    name: str = opt("mlp", string, "a reward network")
    model: Any = field(default_factory=_mlp_model, metadata={"check": anything, "doc":
                       "{_target_: dotted path, **kwargs}: an nn.Module mapping features (S, d) to rewards (S,)"})
    init_seed: int = opt(0, integer(0), "seeds the initial weights theta_0 (the same for all runs)")
    optimizer: str = opt("sgd", one_of(OPTIMIZERS), "sgd: Algorithm 2's step (what objective (6) models) | adam")
    eta: float = opt(0.05, number(0, lo_open=True, what="a positive finite learning rate"),
                     "learning rate (the scale of learner.schedule)")
    radius: float | None = opt(None, optional(number(0, lo_open=True, what="a positive finite radius, or null")),
                               "project theta onto ||theta||_2 <= radius; null: no projection")
    fit: FitConfig = field(default_factory=FitConfig)

    @property
    def neural(self) -> bool:
        return True

    def check(self) -> None:
        target = self.model.get("_target_") if isinstance(self.model, Mapping) else None
        if not isinstance(target, str) or not target or target == "???":
            fail("reward.model._target_", target, "a dotted path to an nn.Module mapping features (S, d) to rewards (S,)")


@dataclass
class ExpertConfig:
    """Who demonstrates: the soft-optimal policy of ``scale * true reward`` or the hard-optimal one."""

    kind: str = opt("soft", one_of(EXPERTS), "soft: soft-optimal policy of scale * w; optimal: hard-optimal policy of w")
    scale: float = opt(10.0, number(0, lo_open=True, what="a positive finite number"), "lambda_true = scale * w")
    fit_lr: float = opt(0.5, number(0, lo_open=True, what="a positive finite step size"),
                        "batch MCE-IRL for lambda* when kind=optimal")
    fit_iters: int = opt(3000, integer(1), "its iterations")


@dataclass
class MetricsConfig:
    """Which tasks and features the metrics follow (null: the world's defaults; the car world's are
    ``mu_dist_T4``, ``mu_dist_T7`` and ``mu_gap_grass`` on T4, ``mu_gap_HOV`` on T7)."""

    mu_tasks: list | None = opt(None, optional(integer_list), "tasks k of mu_dist_T{k}")
    feature_gaps: dict | None = opt(None, optional(task_map), "feature name -> task of mu_gap_{name}")
    evd: bool = opt(False, boolean, "the column evd: expected value difference of the learner's reward "
                    "(docs/irl-benchmarks.md)")


@dataclass
class LoggingConfig:
    tensorboard: bool = opt(True, boolean, "TensorBoard event files")
    figures: bool = opt(True, boolean, "convergence.png and curriculum.png")
    progress: bool = opt(True, boolean, "tqdm progress bar")
    flush_every: int = opt(10, integer(1, what="steps between flushes"), "steps between flushes and checkpoints")
    flush_seconds: float = opt(1.0, number(0, what="a number of seconds >= 0"),
                               "and at least this long between them (0: every flush_every steps)")


@dataclass
class Config:
    """A whole ``train.py`` config: the groups and the top-level keys."""

    env: EnvConfig = field(default_factory=CarEnvConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    teacher: TeacherConfig = field(default_factory=AssistiveConfig)
    reward: RewardConfig = field(default_factory=LinearRewardConfig)
    steps: int = opt(300, integer(1, what="demonstrations per run"), "demonstrations per run (T)")
    runs: int = opt(30, integer(1), "independent runs, one batch dimension")
    seed: int = opt(0, integer(0), "seeds every run's stream (run r: SeedSequence(seed, spawn_key=(r,)))")
    init_tasks: list = opt([0, 1, 2, 3], integer_list, "the learner's initial skills (batch MCE-IRL on these tasks)")
    device: str = opt("cpu", string, "cpu | cuda[:N]")
    dtype: str = opt("float64", one_of(DTYPES), "float64 | float32")
    threads: int = opt(1, integer(1, what="torch intra-op threads"), "1 is fastest at the paper's size")
    resume: str | None = opt(None, anything, "a run directory: continue its run from checkpoint.pt")
    overwrite: bool = opt(False, boolean, "replace the run already in the run directory (its outputs are deleted "
                          "first); without it such a directory is refused")
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    @property
    def torch_dtype(self):
        return DTYPES[self.dtype]


ENVS: dict[str, type[EnvConfig]] = {"car": CarEnvConfig, "car_nonlinear": NonlinearCarEnvConfig}
#: name -> schema of every teacher: filled by :func:`torch_aitl.teachers.register_teacher`, the one
#: place where a teacher (its classes and this schema) is added.
TEACHERS: dict[str, type[TeacherConfig]] = {}
REWARDS: dict[str, type[RewardConfig]] = {"linear": LinearRewardConfig, "mlp": NeuralRewardConfig,
                                          "custom": NeuralRewardConfig, "quadratic": NeuralRewardConfig}
LEARNERS: dict[str, type[LearnerConfig]] = {"mce_irl": LearnerConfig}
GROUPS = {"env": ENVS, "learner": LEARNERS, "teacher": TEACHERS, "reward": REWARDS}
# What selecting a group option sets elsewhere (Hydra: a `_global_` option; dicts: load_config).
IMPLIED: dict[tuple[str, str], dict] = {("teacher", "agnostic"): {"learner": {"schedule": "inv_sqrt"}}}
# Options whose defaults differ from their schema's (same schema, another default).
OPTION_DEFAULTS: dict[tuple[str, str], dict] = {
    ("reward", "custom"): {"name": "custom", "model": {"_target_": "???"}},
    # The curriculum paper's learner a . phi + (b . phi)^2 from a = b = 1 (torch_aitl.rewards.QuadraticReward).
    ("reward", "quadratic"): {"name": "quadratic", "model": {"_target_": "torch_aitl.rewards.QuadraticReward",
                                                             "init": 1.0}},
}


# Teacher presets: a `teacher=<preset>` option that is a schema with other values (its `name` stays the
# schema's, so loading is unchanged); the comparison sweep (conf/experiment/teachers.yaml) needs one
# option per teacher it compares.
TEACHER_PRESETS: dict[str, tuple[str, dict]] = {"assistive_rollouts": ("assistive", {"feedback": "rollouts"}),
                                                 # the curriculum paper's teachers (conf/experiment/curriculum_paper.yaml):
                                                 # 10 rollouts per start, its hard-optimal expert in the ratio
                                                 "curriculum_paper": ("curriculum", {"demos_per_start": 10,
                                                                                     "expert": "optimal"}),
                                                 "curriculum_learner_paper": ("curriculum", {
                                                     "variant": "learner", "demos_per_start": 10, "expert": "optimal"}),
                                                 "assistive_paper": ("assistive", {"demos_per_start": 10})}


def register_env(schema: type[EnvConfig]) -> None:
    """Add a world's config schema (``env=<its name>``); the command lines offer every schema
    registered when they start (:func:`torch_aitl.app.config.register`)."""
    ENVS[schema().name] = schema


# -------------------------------------------------------------------------------------- loading


def group_defaults(group: str, name: str) -> dict:
    """The defaults of option ``name`` of config group ``group`` (its schema's, with :data:`OPTION_DEFAULTS`)."""
    node = asdict(GROUPS[group][name]())
    node.update(OPTION_DEFAULTS.get((group, name), {}))
    return node


def _merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def build_section(cls: type, raw: Any, prefix: str):
    """``cls(**checked raw)``: every field checked, unknown keys refused, missing keys defaulted."""
    if not isinstance(raw, Mapping):
        fail(prefix or "config", raw, f"a mapping of {cls.__name__} keys")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(known) - {"hydra"})
    if unknown:
        fail(f"{prefix}.{unknown[0]}" if prefix else unknown[0], raw[unknown[0]],
              f"a key of {prefix or 'the config'}: one of {sorted(known)}")
    kw = {}
    for name, f in known.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in raw:
            continue  # the dataclass default
        v = raw[name]
        sub = f.default_factory if f.default_factory is not MISSING else None
        if sub is not None and isinstance(sub, type) and is_dataclass(sub):
            kw[name] = build_section(sub, v, key)
        else:
            kw[name] = f.metadata.get("check", anything)(key, v)
    return cls(**kw)


def load_group(group: str, raw: Any, default: str, implied: dict) -> Any:
    """The checked schema of config group ``group`` (``env``, ``learner``, ``teacher``, ``reward``)
    for ``raw`` (a mapping; its ``name`` picks the option, ``default`` when absent); what selecting
    that option sets elsewhere (:data:`IMPLIED`) is added to ``implied``."""
    options = GROUPS[group]
    raw = {} if raw is None else raw
    if not isinstance(raw, Mapping):
        fail(group, raw, f"a mapping with a name, one of {list(options)}")
    name = raw.get("name", default)
    if name not in options:
        fail(f"{group}.name", name, f"one of {list(options)}")
    if (group, name) in IMPLIED:
        implied.update({(group, name): IMPLIED[(group, name)]})
    # Missing keys take the schema's defaults in _build; a given `Any` value (reward.model) replaces
    # the default whole, so another module never inherits the MLP's keyword arguments.
    return build_section(options[name], {**OPTION_DEFAULTS.get((group, name), {}), **raw}, group)


def load_config(cfg: Any) -> Config:
    """The typed, checked :class:`Config` of ``cfg`` (a Hydra config, a mapping, or a :class:`Config`).

    Raises:
        ConfigError: the first invalid value, naming its key.
    """
    if isinstance(cfg, Config):
        return cfg
    raw = mapping_of(cfg)
    implied: dict = {}
    groups = {g: load_group(g, raw.pop(g, None), d, implied) for g, d in
              (("env", "car"), ("teacher", "assistive"), ("reward", "linear"))}
    # What a chosen option implies applies unless the config itself sets it (as Hydra's order does).
    lraw = dict(raw.pop("learner", None) or {})
    for over in implied.values():
        lraw = _merge(over.get("learner", {}), lraw)
        raw.update({k: v for k, v in over.items() if k not in GROUPS and k not in raw})  # top-level keys
    groups["learner"] = load_group("learner", lraw, "mce_irl", {})
    top = build_section(Config, raw, "")
    for g, v in groups.items():
        setattr(top, g, v)
    _check(top)
    return top


def check_device(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            fail("device", device, "'cpu' (no CUDA device is available here)")
    elif device != "cpu":
        fail("device", device, "'cpu' or 'cuda[:N]'")


def _check(c: Config) -> None:
    """Checks across groups: tasks and probes exist, the reward and teacher go together, scales fit the dtype."""
    c.env.check()
    c.teacher.check()
    c.reward.check()
    check_device(c.device)
    n = c.env.num_tasks()
    if n is not None:
        for key, tasks in (("init_tasks", c.init_tasks), ("metrics.mu_tasks", c.metrics.mu_tasks or []),
                           ("metrics.feature_gaps", list((c.metrics.feature_gaps or {}).values()))):
            bad = [k for k in tasks if not 0 <= k < n]
            if bad:
                fail(key, tasks, f"task indices in 0..{n - 1} (unknown task {bad[0]})")
    names = c.env.feature_names()
    if names is not None:
        for f in c.metrics.feature_gaps or {}:
            if f not in names:
                fail("metrics.feature_gaps", f, f"feature names from {list(names)}")
    if c.reward.neural:
        if c.expert.kind != "soft":
            fail("expert.kind", c.expert.kind,
                  f"'soft' with reward={c.reward.name} (a hard expert has no finite MCE-IRL optimum)")
        if c.teacher.name == "synthetic":
            fail("teacher.name", c.teacher.name, f"one of {[t for t in TEACHERS if t != 'synthetic']} with "
                  f"reward={c.reward.name} (the synthetic teacher gives mu^syn, which has no state occupancy)")
        if getattr(c.teacher, "feedback", "omniscient") != "omniscient":
            fail("teacher.feedback", c.teacher.feedback, f"'omniscient' with reward={c.reward.name} (the teacher's "
                  "estimate of the learner from rollouts is linear MCE-IRL)")
    if c.learner.schedule == "warmup" and getattr(c.teacher, "feedback", "omniscient") != "omniscient":
        fail("learner.schedule", "warmup", "constant, inv_sqrt or inv_t with teacher.feedback=rollouts (its estimate "
             "of eta fits one scale of the schedule's shape; warmup has two)")
    _check_scales(c)


def _check_scales(c: Config) -> None:
    """Values that are finite but make the run overflow or lose all precision later.

    Soft VI is stable for any finite reward (logsumexp subtracts the maximum), but its values
    reach ``B / (1 - gamma)`` for a per-step reward bound ``B``, and policies come from
    differences ``Q - V`` of such values: once ``eps * B / (1 - gamma) >= 1`` (``eps`` the
    dtype's machine epsilon) those differences are rounding noise and ``exp`` of them is
    meaningless. ``B`` is ``radius * max_s ||phi(s)||`` for the learner and ``scale * max |R|``
    for a soft expert. Objective (6) squares ``eta_t ||mu^pi - mu^xi||`` with
    ``||mu|| <= max ||phi|| / (1 - gamma)``: that square must stay finite.
    """
    import torch

    eps, big = torch.finfo(c.torch_dtype).eps, torch.finfo(c.torch_dtype).max
    gamma = c.env.discount()
    if gamma is None or gamma >= 1.0:
        return  # undiscounted: only finite-horizon sums, bounded by the horizon, are planned
    horizon = 1.0 / (1.0 - gamma)
    limit = 1.0 / eps
    phi = c.env.max_feature_norm()
    if phi is not None and not c.reward.neural:
        if c.learner.radius * phi * horizon >= limit:
            fail("learner.radius", c.learner.radius,
                  f"a radius with radius * max||phi|| / (1 - gamma) < {limit:.3g} ({c.dtype} loses the policy beyond)")
    bound = c.env.max_reward(c.expert.scale)
    if bound is not None and c.expert.kind == "soft" and bound * horizon >= limit:
        fail("expert.scale", c.expert.scale,
              f"a scale with scale * max|R| / (1 - gamma) < {limit:.3g} ({c.dtype} loses the policy beyond)")
    if phi is not None:
        eta = c.reward.eta if c.reward.neural else c.learner.eta
        g = 2 * phi * horizon
        if eta != "auto" and not eta * g < math.sqrt(big / 10):  # auto: (eta * B)^2 stays near 0.5 B_car^2
            key = "reward.eta" if c.reward.neural else "learner.eta"
            fail(key, eta, f"a learning rate with (eta * 2 max||phi|| / (1 - gamma))^2 finite in {c.dtype} "
                  f"(eta < {math.sqrt(big / 10) / g:.3g})")


def validate(cfg: Any) -> Config | None:
    """Check a ``train.py`` config before any computation; raise :class:`ConfigError` on the first bad value.

    A config with ``resume`` set is not checked: the run's own saved config is used, checked when it started.
    """
    raw = plain(cfg)
    if isinstance(raw, Mapping) and raw.get("resume"):
        return None
    return load_config(raw)
