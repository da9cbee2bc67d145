"""What every dats-jax task offers on top of brax's ``Env`` API.

A task is a brax ``Env`` (``reset(key) -> State``, ``step(state, action) -> State``,
``observation_size``, ``action_size``) whose actions live in [-1, 1]^A and which also exposes the
pure functions the planner needs:

* ``reward_fn(obs, action, next_obs) -> reward``  over any leading batch shape ``[..., S]``;
* ``termination_fn(next_obs) -> done``           likewise, as float 0/1.

``step`` computes its own reward and done through exactly these functions, so the two agree bit
for bit by construction (and a test checks it). ``episode_length`` is the number of steps of one
trial (T); the task itself never truncates, the trainer scans T steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


class TaskMixin:
  """Mixed into every task; subclasses set ``episode_length`` and the two pure functions."""

  episode_length: int = 1000

  def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
    """Reward of the transition (obs, action, next_obs); shapes [..., S], [..., A] -> [...]."""
    raise NotImplementedError  # pragma: no cover - abstract

  def termination_fn(self, next_obs: jax.Array) -> jax.Array:
    """1.0 where ``next_obs`` ends the episode, else 0.0; shape [..., S] -> [...]."""
    return jnp.zeros(next_obs.shape[:-1], next_obs.dtype)


def clip_action(action: jax.Array) -> jax.Array:
  """Actions outside [-1, 1] are clipped, as gymnasium's Box-bounded tasks do."""
  return jnp.clip(action, -1.0, 1.0)
