"""Episodes planned with a task's true dynamics: the planner's ceiling, with no model to learn.

Used by the planner's tests (delay-aware planning keeps the undelayed score) and by
``experiments/oracle_horizon.py`` (what each delay and horizon allows at best).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dats_jax.planning.planner import PlannerConfig, make_planner
from dats_jax.planning.propagation import true_propagator


class EpisodeSteps(NamedTuple):
  """Per-step record of ``make_true_model_episodes(..., per_step=True)`` episodes."""
  reward: jax.Array      # [E, T] the reward of each step
  obs: jax.Array         # [E, T, S] the task observation each step reached
  prev_obs: jax.Array    # [E, T, S] the task observation each step started from
  action: jax.Array      # [E, T, A] the action the plant executed (the planned one, n steps late)


def make_true_model_episodes(task, config: PlannerConfig, max_delay: int, steps: int | None = None,
                             per_step: bool = False, chunk: int | None = None, dynamics=None):
  """``returns(keys, delay, random_actions=False, progress_fn=None)``: the return [E] of one
  episode per key ([E] keys), the planner acting through a delay of ``delay`` (<=
  ``max_delay``) steps on ``task`` and predicting with ``task.true_dynamics``.
  ``random_actions`` replaces the plans by uniform actions (the random baseline on the same
  starts). ``steps`` (T) defaults to the task's episode length; ``per_step`` returns an
  ``EpisodeSteps`` (each step's reward, the task observations it started from and reached, and
  the action the plant executed: transitions a dynamics model can be fitted to) instead of the
  sum.

  ``chunk`` (C, dividing T) runs the episodes C steps per jitted call instead of in one, and
  calls ``progress_fn(steps_done)`` once each chunk has run: the same steps and keys, so the
  same numbers with something to show during a long episode (equal to the one call to float
  rounding). Without it, one jitted call. Chunked, the returned function also takes
  ``on_chunk(steps_done, leaves)``, called after each chunk with the leaves (a list of arrays)
  of the episodes' state and their outputs so far, and ``resume=(steps_done, leaves)`` from
  such a call (the same keys and delay), which continues from there: the steps after it are
  those of the uninterrupted call, the same compiled chunks on the same inputs.

  ``dynamics(obs [..., S], action [..., A]) -> [..., S]`` is what the planner predicts with
  (default ``task.true_dynamics``; e.g. :func:`dats_jax.envs.native.native_dynamics`, the
  same plant on MuJoCo's C engine); the episodes step ``task`` itself.
  """
  from dats_jax.delay import DelayedEnv      # delay imports brax; keep planning light
  env = DelayedEnv(task, 0, max_delay=max_delay)
  planner = make_planner(config, true_propagator(dynamics or task.true_dynamics), task.reward_fn,
                         task.termination_fn, task.action_size)
  steps = steps or task.episode_length
  if chunk is not None and (chunk < 1 or steps % chunk):
    raise ValueError(f"chunk must be a positive divisor of the {steps} steps, got {chunk}")

  def start(key, delay):
    """The first state and planner state, and the step keys [T, ...] (prefix-stable)."""
    key_env, key_plan = jax.random.split(key)
    return (env.reset(key_env, delay=delay), planner.init()), jax.random.split(key_plan, steps)

  def advance(carry, step_keys, random_actions):
    def body(carry, k):
      s, ps = carry
      if random_actions:  # static: the baseline compiles no planner
        a = jax.random.uniform(k, (task.action_size,), minval=-1, maxval=1)
      else:
        a, ps, _ = planner.act(k, None, ps, *env.plan_inputs(s))
      nxt = env.step(s, a)
      if not per_step:   # static: the states only if kept
        return (nxt, ps), nxt.reward
      return (nxt, ps), EpisodeSteps(nxt.reward, nxt.info["true_obs"], s.info["true_obs"],
                                     nxt.info["executed_action"])
    return jax.lax.scan(body, carry, step_keys)

  def episode(key, delay, random_actions):
    _, out = advance(*start(key, delay), random_actions)
    return out if per_step else out.sum()

  if chunk is None:
    whole = jax.jit(jax.vmap(episode, in_axes=(0, None, None)), static_argnums=2)
    return lambda keys, delay, random_actions=False, progress_fn=None: whole(keys, delay,
                                                                             random_actions)
  start_all = jax.jit(jax.vmap(start, in_axes=(0, None)))
  advance_all = jax.jit(jax.vmap(advance, in_axes=(0, 0, None)), static_argnums=2)

  join = lambda parts: jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1), *parts)

  def chunked(keys, delay, random_actions=False, progress_fn=None, on_chunk=None, resume=None):
    carry, step_keys = start_all(keys, delay)
    parts, done = [], 0
    if resume is not None:
      done, leaves = resume
      if done % chunk or not 0 < done <= steps:
        raise ValueError(f"resume after {done} steps: not a whole number of {chunk}-step chunks "
                         f"of the {steps}")
      shape = jax.eval_shape(lambda c, k: advance_all(c, k, random_actions), carry,
                             step_keys[:, :chunk])
      carry, out = jax.tree.unflatten(jax.tree.structure(shape), leaves)
      parts.append(out)
    for t in range(done, steps, chunk):
      carry, out = advance_all(carry, step_keys[:, t:t + chunk], random_actions)
      parts.append(out)
      if progress_fn is not None or on_chunk is not None:
        jax.block_until_ready(out)     # the chunk has run, not only been dispatched
      if on_chunk is not None:
        parts = [join(parts)]
        on_chunk(t + chunk, jax.tree.leaves((carry, parts[0])))
      if progress_fn is not None:
        progress_fn(t + chunk)
    out = join(parts)
    return out if per_step else out.sum(axis=1)
  return chunked
