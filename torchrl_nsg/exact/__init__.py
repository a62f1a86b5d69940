"""Layer 1: exact quantities of finite ergodic MDPs (ground truth for every estimator)."""

from torchrl_nsg.exact.analysis import (
    DEFAULT_RCOND,
    analyze,
    average_reward,
    differential_action_values,
    discounted,
    expected_reward,
    hessian,
    log_stationary_derivative,
    lsd_projection,
    lsd_relative_error_d,
    policy_chain,
    pseudo_newton_direction,
    sigmoid_logit_hessian,
    solve_metric,
    weighted_least_squares,
)
from torchrl_nsg.exact.markov import (
    has_unique_recurrent_class,
    is_ergodic,
    limiting_matrix,
    reachability,
    stationary_distribution,
)
from torchrl_nsg.exact.optimal import deterministic_gains, optimal_gain, reward_range

__all__ = [
    "DEFAULT_RCOND",
    "analyze",
    "average_reward",
    "deterministic_gains",
    "differential_action_values",
    "discounted",
    "expected_reward",
    "has_unique_recurrent_class",
    "hessian",
    "is_ergodic",
    "limiting_matrix",
    "log_stationary_derivative",
    "lsd_projection",
    "lsd_relative_error_d",
    "optimal_gain",
    "policy_chain",
    "pseudo_newton_direction",
    "reachability",
    "reward_range",
    "sigmoid_logit_hessian",
    "solve_metric",
    "stationary_distribution",
    "weighted_least_squares",
]
