"""dats-jax: delay-aware model-based reinforcement learning (DATS) in JAX.

Public surface (kept small on purpose):

* :mod:`dats_jax.envs` - tasks (``make``, ``names``) with pure reward/termination functions;
* :class:`DelayedEnv` and the buffer functions in :mod:`dats_jax.delay` - the delay-aware MDP;
* :mod:`dats_jax.models` - the probabilistic ensemble dynamics model and its trainer;
* :mod:`dats_jax.planning` - the CEM trajectory-sampling planner (PETS and DATS).

Submodules load on first use, so ``import dats_jax`` stays cheap.
"""

import importlib

__version__ = "0.1.0"

_LAZY = {"envs": "dats_jax.envs", "models": "dats_jax.models", "planning": "dats_jax.planning",
         "delay": "dats_jax.delay", "presets": "dats_jax.presets", "trainer": "dats_jax.trainer",
         "transfer": "dats_jax.transfer"}


def __getattr__(name):
  if name in _LAZY:
    return importlib.import_module(_LAZY[name])
  if name == "DelayedEnv":
    return importlib.import_module("dats_jax.delay").DelayedEnv
  raise AttributeError(f"module 'dats_jax' has no attribute {name!r}")


__all__ = ["__version__", "envs", "models", "planning", "delay", "presets", "trainer", "transfer",
           "DelayedEnv"]
