"""Each MJX task resets and steps under jit; reward/termination functions agree with step.

Each task is one compiled function (a reset and a 3-step scan), the slowest part of the suite.
"""

import jax
import numpy as np
import pytest

from dats_jax import envs

pytestmark = pytest.mark.mjx

EXPECTED = {  # name: (observation size, action size)
    "walker2d": (17, 6), "ant": (27, 8), "halfcheetah": (17, 6), "hopper": (11, 3),
    "inverted_pendulum": (4, 1), "reacher": (11, 2), "walker2d-mbbl": (17, 6),
    "ant-mbbl": (27, 8),
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_mjx_task_resets_and_steps(name, compile_count):
  task = envs.make(name)
  jax.random.key(0)  # its own tiny compile, the first time only
  before = compile_count()
  assert (task.observation_size, task.action_size) == EXPECTED[name]
  assert compile_count() == before  # the sizes come from shapes, not from running a reset

  @jax.jit
  def run(key, actions):
    s0 = task.reset(key)
    def body(s, a):
      n = task.step(s, a)
      return n, (s.obs, n.obs, n.reward, n.done)
    return jax.lax.scan(body, s0, actions)[1]

  actions = jax.random.uniform(jax.random.key(1), (3, task.action_size), minval=-1, maxval=1)
  obs, nxt, rew, done = run(jax.random.key(0), actions)
  assert obs.shape == (3, EXPECTED[name][0])
  assert np.all(np.isfinite(nxt)) and np.all(np.isfinite(rew))
  assert not np.any(done)  # a fresh task is healthy for its first steps
  np.testing.assert_allclose(task.reward_fn(obs, actions, nxt), rew, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(task.termination_fn(nxt), done)
  if name in ("walker2d", "hopper", "walker2d-mbbl"):
    assert 1.1 < float(obs[0, 0]) < 1.4  # the torso height, as in gymnasium
