"""Tasks against gymnasium (classic control) and their reward/termination functions."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax import envs

CLASSIC = ["pendulum", "pendulum-mbbl", "cartpole"]


def test_registry_names_and_errors():
  assert {"pendulum", "cartpole", "walker2d", "ant-mbbl"} <= set(envs.names())
  with pytest.raises(ValueError, match="unknown task 'nope'; valid tasks: pendulum"):
    envs.make("nope")
  with pytest.raises(ValueError, match="takes no option"):
    envs.make("pendulum", gravity=3)


def test_pendulum_matches_gymnasium_step_for_step():
  task = envs.make("pendulum")
  g = gym.make("Pendulum-v1").unwrapped
  g.reset(seed=0)
  step = jax.jit(task.step)
  rng = np.random.default_rng(0)
  state = task.reset(jax.random.key(0))
  # Start both from the same state, then compare whole trajectories (float32 vs float64).
  g.state = np.asarray(state.pipeline_state, np.float64)
  for _ in range(100):
    a = rng.uniform(-1, 1, 1).astype(np.float32)
    obs, rew, term, trunc, _ = g.step(2.0 * a)
    state = step(state, jnp.asarray(a))
    np.testing.assert_allclose(state.obs, obs, atol=2e-4)
    np.testing.assert_allclose(state.reward, rew, rtol=1e-4, atol=2e-4)
    assert not term


def test_pendulum_reset_distribution():
  task = envs.make("pendulum")
  q = jax.vmap(task.reset)(jax.random.split(jax.random.key(0), 2000)).pipeline_state
  assert np.all(np.abs(q[:, 0]) <= np.pi) and np.all(np.abs(q[:, 1]) <= 1.0)
  assert np.abs(q[:, 0]).max() > 3.0 and np.abs(q[:, 1]).max() > 0.95


def test_pendulum_mbbl_rewards_hanging_down():
  task = envs.make("pendulum-mbbl")
  down = jnp.array([-1.0, 0.0, 0.0])  # cos th = -1: hanging down in gym's convention
  up = jnp.array([1.0, 0.0, 0.0])
  a = jnp.zeros(1)
  assert task.reward_fn(down, a, down) == pytest.approx(1.0)
  assert task.reward_fn(up, a, up) == pytest.approx(-1.0)


def test_cartpole_matches_gymnasium_equations():
  task = envs.make("cartpole")
  g = gym.make("CartPole-v1").unwrapped
  g.reset(seed=0)
  rng = np.random.default_rng(1)
  step = jax.jit(task.step)
  state = task.reset(jax.random.key(0))
  g.state = np.asarray(state.obs, np.float64)
  for t in range(60):
    a = float(rng.uniform(-1, 1))
    # gymnasium's force is +-force_mag; scaling force_mag gives our continuous force 10 * a.
    g.force_mag = 10.0 * abs(a)
    obs, rew, term, _, _ = g.step(1 if a > 0 else 0)
    state = step(state, jnp.array([a], jnp.float32))
    np.testing.assert_allclose(state.obs, obs, rtol=1e-4, atol=1e-5)
    assert float(state.reward) == rew
    assert bool(state.done) == term
    if term:
      break
  assert t > 5


@pytest.mark.parametrize("name", CLASSIC)
def test_reward_and_termination_functions_agree_with_step(name):
  task = envs.make(name)
  keys = jax.random.split(jax.random.key(2), 64)
  state = jax.vmap(task.reset)(keys)
  actions = jax.random.uniform(jax.random.key(3), (64, task.action_size), minval=-1, maxval=1)
  # Push the states around so the checks see more than reset states.
  for _ in range(20):
    state = jax.vmap(task.step)(state, actions)
  nxt = jax.vmap(task.step)(state, actions)
  np.testing.assert_array_equal(task.reward_fn(state.obs, actions, nxt.obs), nxt.reward)
  np.testing.assert_array_equal(task.termination_fn(nxt.obs), nxt.done)


def test_cartpole_terminates_off_track():
  task = envs.make("cartpole")
  obs = jnp.array([[2.5, 0, 0, 0], [0, 0, 0.3, 0], [0.1, 0, 0.01, 0]])
  np.testing.assert_array_equal(task.termination_fn(obs), [1.0, 1.0, 0.0])


def test_env_stepping_benchmark_steps_like_a_python_loop():
  """`dats-jax bench env` times a scan of real steps: its reward sum is a Python loop's."""
  from dats_jax import benchmarking
  r = benchmarking.env_stepping("pendulum-mbbl", num_envs=3, steps=7, repeats=1)
  task = envs.make("pendulum-mbbl")
  k0, k1 = jax.random.split(jax.random.key(0))
  state = jax.vmap(task.reset)(jax.random.split(k0, 3))
  actions = jax.random.uniform(k1, (7, 3, task.action_size), minval=-1.0, maxval=1.0)
  total = 0.0
  for t in range(7):
    state = jax.vmap(task.step)(state, actions[t])
    total += float(np.sum(state.reward))
  assert r["steps"] == 7 and r["num_envs"] == 3 and r["ms_per_step"] > 0
  np.testing.assert_allclose(r["reward_sum"], total, rtol=1e-5)
