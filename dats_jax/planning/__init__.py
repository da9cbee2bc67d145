"""CEM trajectory-sampling planner: PETS and its delay-aware form DATS."""

from dats_jax.planning.cem import CEMConfig, CEMResult, cem_optimize, rank_returns, select_elites
from dats_jax.planning.planner import (CHUNK_LAYOUTS, Planner, PlannerConfig, PlannerState,
                                       make_model_planner, make_planner, rollout_candidates,
                                       rollout_prefix)
from dats_jax.planning.oracle import EpisodeSteps, make_true_model_episodes
from dats_jax.planning.propagation import (PROPAGATIONS, canonical_propagation,
                                           make_model_propagator, true_propagator)

__all__ = ["CEMConfig", "CEMResult", "cem_optimize", "rank_returns", "select_elites",
           "CHUNK_LAYOUTS", "Planner", "PlannerConfig", "PlannerState", "make_planner", "make_model_planner",
           "rollout_candidates", "rollout_prefix", "PROPAGATIONS", "canonical_propagation",
           "make_model_propagator", "true_propagator", "make_true_model_episodes", "EpisodeSteps"]
