"""The learned dynamics: probabilistic ensemble, replay buffer, trainer and model files."""

from dats_jax.models.dynamics import (PREDICTION_MODES, DynamicsModel, EnsembleConfig,
                                      ModelState, Normalizer, fit_normalizer)
from dats_jax.models.io import load_model, save_model
from dats_jax.models.replay import ReplayBuffer, replay_add, replay_init, replay_sample

__all__ = ["DynamicsModel", "EnsembleConfig", "ModelState", "Normalizer", "fit_normalizer",
           "PREDICTION_MODES", "ReplayBuffer", "replay_init", "replay_add", "replay_sample",
           "save_model", "load_model"]
