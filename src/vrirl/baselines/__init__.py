"""Baselines in the same framework: MaxEnt IRL (Ziebart et al. 2008) and Deep MaxEnt IRL
(Wulfmeier et al. 2016), which solve the MDP inside every gradient step.
"""

from vrirl.baselines.maxent import (
    DeepMaxEntIRL,
    MaxEntIRL,
    as_trajectories,
    empirical_visitation,
    expected_visitation,
    fit_maxent,
    soft_backward_pass,
    start_distribution,
    trajectory_log_likelihood,
)

__all__ = [
    "DeepMaxEntIRL",
    "MaxEntIRL",
    "as_trajectories",
    "empirical_visitation",
    "expected_visitation",
    "fit_maxent",
    "soft_backward_pass",
    "start_distribution",
    "trajectory_log_likelihood",
]
