r"""Preference-based reinforcement learning: Dueling Posterior Sampling and baselines.

Tabular finite-horizon MDPs with exact models (:mod:`~prefopt.rl.envs`), the
Dirichlet dynamics posterior, batched value iteration and rollouts, simulated
trajectory preferences, the four credit-assignment models of DPS, the DPS loop
batched over runs, the EPMC and PSRL baselines, the named studies, and the
generalized linear dueling bandit (:mod:`~prefopt.rl.bandits`,
:mod:`~prefopt.rl.bandit_study`).
"""

from __future__ import annotations

from prefopt.random import RunGenerators, make_run_generators
from prefopt.rl.bandit_study import (
    BanditStudy,
    InformationRatio,
    information_ratio,
    run_bandit_study,
)
from prefopt.rl.bandits import (
    BANDIT_CREDITS,
    BANDIT_METHODS,
    FEEDBACK_KINDS,
    BanditResult,
    DuelingBandit,
    DuelingFeedback,
    box_actions,
    fit_bandit_credit,
    run_dueling_bandit,
    sphere_actions,
)
from prefopt.rl.baselines import run_epmc, run_psrl
from prefopt.rl.credit import CREDIT_MODELS, CreditModel, make_credit
from prefopt.rl.dps import optimal_value, run_dps
from prefopt.rl.dynamics import add_transition_counts, sample_dirichlet_dynamics
from prefopt.rl.envs import (
    ENVIRONMENTS,
    TabularMDP,
    make_env,
    mountain_car,
    random_mdp,
    riverswim,
)
from prefopt.rl.feedback import NOISE_KINDS, PreferenceNoise, parse_noise
from prefopt.rl.planning import (
    PlanningResult,
    evaluate_policy,
    policy_value,
    value_iteration,
)
from prefopt.rl.rollouts import Trajectories, rollout, trajectory_returns, visit_counts
from prefopt.rl.study import METHODS, STUDIES, run_rl_study, summarize
from prefopt.rl.trace import RLTrace

__all__ = [
    "BANDIT_CREDITS",
    "BANDIT_METHODS",
    "CREDIT_MODELS",
    "ENVIRONMENTS",
    "FEEDBACK_KINDS",
    "METHODS",
    "NOISE_KINDS",
    "STUDIES",
    "BanditResult",
    "BanditStudy",
    "CreditModel",
    "DuelingBandit",
    "DuelingFeedback",
    "InformationRatio",
    "PlanningResult",
    "PreferenceNoise",
    "RLTrace",
    "RunGenerators",
    "TabularMDP",
    "Trajectories",
    "add_transition_counts",
    "box_actions",
    "evaluate_policy",
    "fit_bandit_credit",
    "information_ratio",
    "make_credit",
    "make_env",
    "make_run_generators",
    "mountain_car",
    "optimal_value",
    "parse_noise",
    "policy_value",
    "random_mdp",
    "riverswim",
    "rollout",
    "run_bandit_study",
    "run_dps",
    "run_dueling_bandit",
    "run_epmc",
    "run_psrl",
    "run_rl_study",
    "sample_dirichlet_dynamics",
    "sphere_actions",
    "summarize",
    "trajectory_returns",
    "value_iteration",
    "visit_counts",
]
