"""torch-aitl: differentiable MCE-IRL in PyTorch, and teachers that assist IRL learners.

Teaching your own MDP needs only this namespace: a world (:class:`World`; :class:`CarWorld` or
your own on top of :class:`WorldBase`), a target (:func:`make_target`,
:func:`linear_target_for_expert`), a learner (:class:`SequentialMCEIRL`, :class:`NeuralMCEIRL`),
a teacher (:func:`make_teacher`), and :class:`Experiment` / :func:`run_batched` to run them; or
a config (:class:`Config`, :func:`load_config`) and :func:`build_experiment`. Any MDP becomes a
world with :class:`TabularWorld`; :func:`fit_reward` fits a reward to demonstrations.
"""

from .config import Config, ConfigError, load_config, validate
from .demonstrations import (
    Demonstrations,
    demo_occupancies,
    discounted_feature_counts,
    load_demonstrations,
    sample_feature_counts,
    sample_trajectories,
    save_demonstrations,
)
from .envs import (
    CarWorld,
    Gridworld,
    NonlinearCarWorld,
    TabularWorld,
    World,
    WorldBase,
    make_car_world,
    make_gridworld,
    make_nonlinear_car_world,
    make_world,
)
from .evaluation import (
    ConvergenceError,
    feature_expectations,
    finite_horizon_occupancy,
    occupancy_from,
    policy_value,
    start_occupancies,
    state_occupancies,
)
from .experiment import Experiment, History, Probes, build_experiment, build_experiments, run_batched
from .learners import Learner, NeuralMCEIRL, PolicyStats, SequentialMCEIRL, batch_mce_irl, batch_mce_irl_lbfgs, policy_stats
from .likelihood import causal_log_likelihood, expected_causal_log_likelihood
from .mdp import TabularMDP
from .planning import SoftVIResult, soft_value_iteration, value_iteration
from .rewards import FunctionalReward, LinearReward, MLPReward, make_reward_model
from .targets import LinearTarget, NeuralTarget, Target, linear_target_for_expert, make_neural_target, make_target
from .teachers import (
    AgnosticTeacher,
    AssistiveTeacher,
    BlackboxTeacher,
    Choice,
    CurriculumTeacher,
    LimitedFeedbackTeacher,
    NeuralAssistiveTeacher,
    RunStreams,
    SyntheticTeacher,
    Teacher,
    TeachingContext,
    make_teacher,
)

__version__ = "0.1.0"

__all__ = [
    # the numerical core
    "ConvergenceError", "Demonstrations", "SoftVIResult", "TabularMDP",
    "causal_log_likelihood", "demo_occupancies", "discounted_feature_counts", "expected_causal_log_likelihood",
    "feature_expectations", "finite_horizon_occupancy", "load_demonstrations", "occupancy_from", "policy_value",
    "sample_feature_counts", "sample_trajectories", "save_demonstrations", "soft_value_iteration",
    "start_occupancies", "state_occupancies",
    "value_iteration",
    # worlds
    "World", "WorldBase", "CarWorld", "NonlinearCarWorld", "make_car_world", "make_nonlinear_car_world", "make_world",
    "TabularWorld", "Gridworld", "make_gridworld",
    # learners and rewards
    "Learner", "SequentialMCEIRL", "NeuralMCEIRL", "PolicyStats", "policy_stats", "batch_mce_irl", "batch_mce_irl_lbfgs",
    "FunctionalReward", "LinearReward", "MLPReward", "make_reward_model",
    # targets and teachers
    "Target", "LinearTarget", "NeuralTarget", "make_target", "linear_target_for_expert", "make_neural_target",
    "Teacher", "AgnosticTeacher", "AssistiveTeacher", "SyntheticTeacher", "BlackboxTeacher", "NeuralAssistiveTeacher",
    "CurriculumTeacher", "LimitedFeedbackTeacher", "Choice", "RunStreams", "TeachingContext", "make_teacher",
    # experiments and configs
    "Experiment", "History", "Probes", "build_experiment", "build_experiments", "run_batched",
    "Config", "ConfigError", "load_config", "validate",
    # fitting a reward to demonstrations
    "FitResult", "fit_reward", "write_fit_outputs",
]

_LAZY = {"FitResult": "fit", "fit_reward": "fit", "write_fit_outputs": "fit"}


def __getattr__(name: str):
    # torch_aitl.fit is also a program (aitl-fit): importing it with the package
    # would make runpy warn that the module was imported before it ran.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

