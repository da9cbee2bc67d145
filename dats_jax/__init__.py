"""dats-jax: delay-aware model-based reinforcement learning (DATS) in JAX.

Public surface (kept small on purpose):

* :mod:`dats_jax.envs` - tasks (``make``, ``names``) with pure reward/termination functions;
* :class:`DelayedEnv` and the buffer functions in :mod:`dats_jax.delay` - the delay-aware MDP;
* :mod:`dats_jax.models` - the probabilistic ensemble dynamics model and its trainer;
* :mod:`dats_jax.planning` - the CEM trajectory-sampling planner (PETS and DATS).
"""

__version__ = "0.1.0"

from dats_jax import envs  # noqa: E402
from dats_jax.delay import DelayedEnv  # noqa: E402

__all__ = ["__version__", "envs", "DelayedEnv"]
