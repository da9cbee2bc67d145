"""The cross-entropy method as used by PETS (Chua et al. 2018; Botev et al. 2013).

Sampling from a normal truncated at +-2 sigma whose variance is bounded by the distance to the
action bounds; elites by predicted return; smoothed update new = alpha * old + (1 - alpha) * elite
statistics. A non-finite predicted return always ranks last (mbrl-lib replaces NaN by ~0, which
lets diverged roll-outs become elites).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class CEMConfig:
  """Static CEM sizes and numbers (the paper's code: 500, 50, 5, 0.1)."""

  population: int = 500   # N
  elites: int = 50        # K
  iterations: int = 5
  alpha: float = 0.1
  unroll: int = 1         # iterations per device-loop step (``iterations``: no loop); the
                          # result does not depend on it

  def __post_init__(self):
    if self.population < 1 or self.iterations < 1:
      raise ValueError("population and iterations must be >= 1")
    if self.unroll < 1:
      raise ValueError(f"unroll must be >= 1, got {self.unroll}")
    if not 1 <= self.elites <= self.population:
      raise ValueError(f"elites ({self.elites}) must be in [1, population ({self.population})]")
    if not 0.0 <= self.alpha < 1.0:
      raise ValueError(f"alpha must be in [0, 1), got {self.alpha}")


class CEMResult(NamedTuple):
  elite_mean: jax.Array    # [H, A] mean of the last iteration's elites: the solution
  mean: jax.Array          # [H, A] smoothed sampling mean after the last update
  var: jax.Array           # [H, A]
  best_return: jax.Array   # scalar: best return seen in the last iteration
  elite_return: jax.Array  # scalar: mean return of the last elites


def rank_returns(returns: jax.Array) -> jax.Array:
  """Returns with every non-finite value replaced by -inf, so it ranks last."""
  return jnp.where(jnp.isfinite(returns), returns, -jnp.inf)


def select_elites(returns: jax.Array, k: int) -> jax.Array:
  """Indices [k] of the k best finite returns of [N] (non-finite ones last)."""
  return jax.lax.top_k(rank_returns(returns), k)[1]


def cem_optimize(key: jax.Array, objective: Callable[[jax.Array, jax.Array], jax.Array],
                 mean: jax.Array, var: jax.Array, lower: jax.Array, upper: jax.Array,
                 config: CEMConfig) -> CEMResult:
  """Maximises ``objective`` over action sequences.

  Args:
    key: PRNG key; each iteration gets its own sampling and objective keys.
    objective: ``(key, samples [N, H, A]) -> returns [N]``.
    mean, var: [H, A] initial sampling distribution (warm start and initial variance).
    lower, upper: [A] action bounds.
    config: sizes.

  Returns:
    A :class:`CEMResult`.
  """
  n, k, alpha = config.population, config.elites, config.alpha

  def iteration(carry, key):
    mean, var, _, _, _ = carry
    key_sample, key_obj = jax.random.split(key)
    # Bound the variance so that +-2 sigma stays inside the action box (PETS).
    lb_dist, ub_dist = mean - lower, upper - mean
    var_c = jnp.minimum(jnp.minimum(jnp.square(lb_dist / 2), jnp.square(ub_dist / 2)), var)
    noise = jax.random.truncated_normal(key_sample, -2.0, 2.0, (n,) + mean.shape)
    samples = mean + jnp.sqrt(var_c) * noise
    returns = objective(key_obj, samples)
    idx = select_elites(returns, k)
    elites = samples[idx]
    elite_mean, elite_var = elites.mean(0), elites.var(0)
    ranked = rank_returns(returns)
    new = (alpha * mean + (1 - alpha) * elite_mean, alpha * var + (1 - alpha) * elite_var,
           elite_mean, jnp.max(ranked), jnp.mean(ranked[idx]))
    return new, None

  init = (mean, var, mean, jnp.zeros(()), jnp.zeros(()))
  keys = jax.random.split(key, config.iterations)
  (mean, var, elite_mean, best, elite_ret), _ = jax.lax.scan(iteration, init, keys,
                                                          unroll=min(config.unroll,
                                                                     config.iterations))
  return CEMResult(elite_mean, mean, var, best, elite_ret)
