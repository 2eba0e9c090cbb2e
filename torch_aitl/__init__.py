"""torch-aitl: differentiable MCE-IRL in PyTorch, and teachers that assist IRL learners."""

from .demonstrations import (
    Demonstrations,
    discounted_feature_counts,
    load_demonstrations,
    sample_trajectories,
    save_demonstrations,
)
from .evaluation import (
    ConvergenceError,
    feature_expectations,
    finite_horizon_occupancy,
    occupancy_from,
    policy_value,
    state_occupancies,
)
from .likelihood import causal_log_likelihood, expected_causal_log_likelihood
from .mdp import TabularMDP
from .planning import SoftVIResult, soft_value_iteration, value_iteration

__version__ = "0.1.0"

__all__ = [
    "ConvergenceError", "Demonstrations", "SoftVIResult", "TabularMDP",
    "causal_log_likelihood", "discounted_feature_counts", "expected_causal_log_likelihood",
    "feature_expectations", "finite_horizon_occupancy", "load_demonstrations", "occupancy_from", "policy_value",
    "sample_trajectories", "save_demonstrations", "soft_value_iteration", "state_occupancies",
    "value_iteration",
]
