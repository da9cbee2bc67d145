"""Episodes planned with a task's true dynamics: the planner's ceiling, with no model to learn.

Used by the planner's tests (delay-aware planning keeps the undelayed score) and by
``experiments/oracle_horizon.py`` (what each delay and horizon allows at best).
"""

from __future__ import annotations

import jax

from dats_jax.planning.planner import PlannerConfig, make_planner
from dats_jax.planning.propagation import true_propagator


def make_true_model_episodes(task, config: PlannerConfig, max_delay: int, steps: int | None = None,
                             per_step: bool = False):
  """A jitted ``returns(keys, delay, random_actions=False)``: the return [E] of one episode per
  key ([E] keys), the planner acting through a delay of ``delay`` (<= ``max_delay``) steps on
  ``task`` and predicting with ``task.true_dynamics``. ``random_actions`` replaces the plans
  by uniform actions (the random baseline on the same starts). ``steps`` (T) defaults to the
  task's episode length; ``per_step`` returns each step's reward [E, T] and the observation
  it reached [E, T, S] instead of the sum.
  """
  from dats_jax.delay import DelayedEnv      # delay imports brax; keep planning light
  env = DelayedEnv(task, 0, max_delay=max_delay)
  planner = make_planner(config, true_propagator(task.true_dynamics), task.reward_fn,
                         task.termination_fn, task.action_size)
  steps = steps or task.episode_length

  def episode(key, delay, random_actions):
    key_env, key_plan = jax.random.split(key)
    s = env.reset(key_env, delay=delay)

    def body(carry, k):
      s, ps = carry
      if random_actions:  # static: the baseline compiles no planner
        a = jax.random.uniform(k, (task.action_size,), minval=-1, maxval=1)
      else:
        a, ps, _ = planner.act(k, None, ps, *env.plan_inputs(s))
      s = env.step(s, a)
      return (s, ps), (s.reward, s.obs) if per_step else s.reward  # static: obs only if kept

    _, out = jax.lax.scan(body, (s, planner.init()), jax.random.split(key_plan, steps))
    return out if per_step else out.sum()

  batched = jax.jit(jax.vmap(episode, in_axes=(0, None, None)), static_argnums=2)
  return lambda keys, delay, random_actions=False: batched(keys, delay, random_actions)
