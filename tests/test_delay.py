"""DelayedEnv against a plain-Python deque reference (the DA-MDP's defining property)."""

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax import envs
from dats_jax.delay import DelayedEnv, init_buffer, push


def _reference(task, key, initial, actions):
  """The plain task driven by [c_0..c_{n-1}, a_0, a_1, ...] through a Python deque."""
  queue = deque(np.asarray(initial))
  state = task.reset(key)
  obs, rewards = [], []
  for a in np.asarray(actions):
    queue.append(a)
    state = task.step(state, jnp.asarray(queue.popleft()))
    obs.append(np.asarray(state.obs))
    rewards.append(float(state.reward))
  return np.array(obs), np.array(rewards)


@pytest.mark.parametrize("delay", [0, 1, 2, 5, 16])
def test_delayed_env_matches_deque_reference(delay):
  task = envs.make("pendulum")
  rng = np.random.default_rng(delay)
  initial = rng.uniform(-1, 1, (delay, 1))
  actions = rng.uniform(-1, 1, (25, 1)).astype(np.float32)
  env = DelayedEnv(task, delay, max_delay=16, initial_actions=initial)
  key = jax.random.key(delay)
  ref_obs, ref_rew = _reference(task, key, initial.astype(np.float32), actions)

  state = env.reset(key)
  step = jax.jit(env.step)
  for t, a in enumerate(actions):
    state = step(state, jnp.asarray(a))
    np.testing.assert_allclose(state.obs, ref_obs[t], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(state.reward, ref_rew[t], rtol=1e-6, atol=1e-6)

  # Under lax.scan, the same trajectory.
  def body(s, a):
    s = env.step(s, a)
    return s, (s.obs, s.reward)
  _, (obs, rew) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(env.reset(key), actions)
  np.testing.assert_allclose(obs, ref_obs, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(rew, ref_rew, rtol=1e-6, atol=1e-6)


def test_vmap_over_a_batch_of_states():
  task = envs.make("cartpole")
  delay, batch = 3, 4
  rng = np.random.default_rng(0)
  initial = rng.uniform(-1, 1, (delay, 1)).astype(np.float32)
  actions = rng.uniform(-1, 1, (batch, 12, 1)).astype(np.float32)
  env = DelayedEnv(task, delay, initial_actions=initial)
  keys = jax.random.split(jax.random.key(1), batch)
  state = jax.vmap(env.reset)(keys)
  step = jax.jit(jax.vmap(env.step))
  got = []
  for t in range(actions.shape[1]):
    state = step(state, actions[:, t])
    got.append(np.asarray(state.obs))
  got = np.stack(got, axis=1)
  for b in range(batch):
    ref_obs, _ = _reference(task, keys[b], initial, actions[b])
    np.testing.assert_allclose(got[b], ref_obs, rtol=1e-6, atol=1e-6)


def test_info_records_executed_action_and_true_state():
  env = DelayedEnv(envs.make("pendulum"), 2, initial_actions=[[0.5], [-0.5]])
  s = env.reset(jax.random.key(0))
  np.testing.assert_allclose(s.info["pending"], [[0.5], [-0.5]])
  s = env.step(s, jnp.array([0.9]))
  np.testing.assert_allclose(s.info["executed_action"], [0.5])
  np.testing.assert_allclose(s.info["pending"], [[-0.5], [0.9]])
  np.testing.assert_allclose(s.info["true_obs"], s.obs)


def test_reset_refills_buffer_with_initial_actions():
  init = np.array([[0.1], [0.2], [0.3]])
  env = DelayedEnv(envs.make("pendulum"), 3, initial_actions=init)
  s = env.reset(jax.random.key(0))
  for _ in range(5):
    s = env.step(s, jnp.array([-1.0]))
  np.testing.assert_allclose(s.info["pending"], [[-1.0]] * 3)
  s = env.reset(jax.random.key(1))
  np.testing.assert_allclose(s.info["pending"], init, rtol=1e-6)


def test_changing_delay_compiles_nothing(compile_count):
  env = DelayedEnv(envs.make("pendulum"), 2, max_delay=8)

  @jax.jit
  def rollout(key, delay):
    s = env.reset(key, delay=delay)
    def body(s, _):
      s = env.step(s, jnp.ones(1))
      return s, s.info["executed_action"]
    return jax.lax.scan(body, s, None, length=10)[1]

  out2 = rollout(jax.random.key(0), 2)
  before = compile_count()
  out5 = rollout(jax.random.key(0), 5)
  out0 = rollout(jax.random.key(0), 0)
  assert compile_count() == before
  # The first n executed actions are the (zero) initial actions, then the chosen ones.
  np.testing.assert_allclose(out2[:, 0], [0, 0] + [1] * 8)
  np.testing.assert_allclose(out5[:, 0], [0] * 5 + [1] * 5)
  np.testing.assert_allclose(out0[:, 0], [1] * 10)


def test_augmented_observation_holds_pending_actions():
  env = DelayedEnv(envs.make("pendulum"), 2, max_delay=3, observe="augmented")
  assert env.observation_size == 3 + 3
  s = env.reset(jax.random.key(0))
  s = env.step(s, jnp.array([0.7]))
  np.testing.assert_allclose(s.obs[3:], [0.0, 0.7, 0.0])
  np.testing.assert_allclose(s.obs[:3], s.info["true_obs"])


def test_observation_delay_lags_and_reports_actions_since():
  task = envs.make("pendulum")
  env = DelayedEnv(task, 1, obs_delay=2)
  key = jax.random.key(3)
  s = env.reset(key)
  plain = task.reset(key)
  seen, true = [np.asarray(s.obs)], [np.asarray(plain.obs)]
  acts = [0.3, -0.4, 0.5, 0.6]
  queue = deque([0.0])
  for a in acts:
    s = env.step(s, jnp.array([a]))
    queue.append(a)
    plain = task.step(plain, jnp.array([queue.popleft()]))
    seen.append(np.asarray(s.obs))
    true.append(np.asarray(plain.obs))
  for t in range(len(seen)):
    np.testing.assert_allclose(seen[t], true[max(t - 2, 0)], rtol=1e-6)
  obs, pending, n = env.plan_inputs(s)
  assert int(n) == 3 and pending.shape == (3, 1)
  # Executed since the seen observation s_2: the actions run at t=2,3 (chosen at t=1,2),
  # then the pending one chosen at t=3.
  np.testing.assert_allclose(pending[:, 0], [-0.4, 0.5, 0.6], rtol=1e-6)


def test_buffer_functions_match_deque():
  rng = np.random.default_rng(5)
  for n in range(0, 5):
    init = rng.uniform(-1, 1, (4, 2)).astype(np.float32)
    buf = init_buffer(jnp.asarray(init), n)
    q = deque(init[:n])
    for _ in range(7):
      a = rng.uniform(-1, 1, 2).astype(np.float32)
      q.append(a)
      ex, buf = push(buf, n, jnp.asarray(a))
      np.testing.assert_allclose(ex, q.popleft())
      np.testing.assert_allclose(buf[:n], np.array(q).reshape(n, 2))
      np.testing.assert_allclose(buf[n:], 0.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(delay=-1), "delay must be >= 0"),
    (dict(delay=2.0), "delay must be an integer"),
    (dict(delay=True), "delay must be an integer"),
    (dict(delay=5, max_delay=3), "must not exceed max_delay"),
    (dict(delay=2, initial_actions=np.zeros((3, 1))), "initial_actions must have shape"),
    (dict(delay=2, initial_actions=np.zeros((2, 2))), "initial_actions must have shape"),
    (dict(delay=2, initial_actions=np.full((2, 1), 1.5)), "inside the action bounds"),
    (dict(delay=1, observe="both"), "observe must be one of"),
    (dict(delay=1, obs_delay=-2), "obs_delay must be >= 0"),
])
def test_bad_input_raises_value_error(kwargs, match):
  with pytest.raises(ValueError, match=match):
    DelayedEnv(envs.make("pendulum"), **kwargs)


def test_reset_rejects_out_of_range_delay():
  env = DelayedEnv(envs.make("pendulum"), 1, max_delay=2)
  with pytest.raises(ValueError, match="must not exceed max_delay"):
    env.reset(jax.random.key(0), delay=3)
