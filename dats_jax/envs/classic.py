"""Pure-JAX classic-control tasks: ``pendulum``, ``pendulum-mbbl`` and ``cartpole``.

``pendulum`` transcribes gymnasium's Pendulum-v1 (semi-implicit Euler, speed clip at 8, reward
-(angle^2 + 0.1 thdot^2 + 0.001 u^2) on the state before the step, reset th ~ U(-pi, pi),
thdot ~ U(-1, 1), 200 steps) with torque u = 2 * action.

``pendulum-mbbl`` is the task the paper's code ran (facts.md): same physics, but the reward is
-(cos th + 0.1 |sin th| + 0.1 thdot^2 + 0.001 u^2) on s_t. Because cos th = 1 is *upright* in
gym's convention, that reward is largest hanging DOWN, although the paper's text speaks of a
swing-up; returns near +200 are its maximum. It exists only to compare with the paper's numbers.

``cartpole`` is gymnasium CartPole-v1's physics (Euler, tau 0.02) with a continuous force
F = 10 * action, reward +1 per step, termination at |x| > 2.4 or |theta| > 12 degrees, 200 steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import dats_jax._quiet_imports  # noqa: F401  (before brax: silences mujoco.mjx)
from brax.envs.base import Env, State

from dats_jax.envs.base import TaskMixin, clip_action


class _JaxTask(TaskMixin, Env):
  """A pure-JAX task with one action; subclasses set ``obs_size`` (S)."""

  obs_size: int

  def __init__(self):
    pass

  @property
  def observation_size(self) -> int:
    return self.obs_size

  @property
  def action_size(self) -> int:
    return 1

  @property
  def backend(self) -> str:
    return "jax"


class _PendulumBase(_JaxTask):
  """Shared physics of the two pendulum tasks; pipeline_state is [th, thdot]."""

  episode_length = 200
  max_speed = 8.0
  max_torque = 2.0
  dt = 0.05
  g = 10.0
  m = 1.0
  length = 1.0
  obs_size = 3

  def _obs(self, q: jax.Array) -> jax.Array:
    th, thdot = q[..., 0], q[..., 1]
    return jnp.stack([jnp.cos(th), jnp.sin(th), thdot], axis=-1)

  def reset(self, rng: jax.Array) -> State:
    high = jnp.array([math.pi, 1.0])
    q = jax.random.uniform(rng, (2,), minval=-high, maxval=high)
    zero = jnp.zeros(())
    return State(pipeline_state=q, obs=self._obs(q), reward=zero, done=zero)

  def physics(self, q: jax.Array, action: jax.Array) -> jax.Array:
    """One semi-implicit Euler step; q [..., 2], action [..., 1] -> q' [..., 2]."""
    th, thdot = q[..., 0], q[..., 1]
    u = self.max_torque * clip_action(action)[..., 0]
    new_thdot = thdot + (3.0 * self.g / (2.0 * self.length) * jnp.sin(th)
                         + 3.0 / (self.m * self.length**2) * u) * self.dt
    new_thdot = jnp.clip(new_thdot, -self.max_speed, self.max_speed)
    new_th = th + new_thdot * self.dt
    return jnp.stack([new_th, new_thdot], axis=-1)

  def step(self, state: State, action: jax.Array) -> State:
    q = self.physics(state.pipeline_state, action)
    obs = self._obs(q)
    reward = self.reward_fn(state.obs, action, obs)
    done = self.termination_fn(obs)
    return state.replace(pipeline_state=q, obs=obs, reward=reward, done=done)

  def true_dynamics(self, obs: jax.Array, action: jax.Array) -> jax.Array:
    """The exact next observation from an observation: [..., 3], [..., 1] -> [..., 3]."""
    q = jnp.stack([jnp.arctan2(obs[..., 1], obs[..., 0]), obs[..., 2]], axis=-1)
    return self._obs(self.physics(q, action))


class Pendulum(_PendulumBase):
  """gymnasium Pendulum-v1 in JAX (swing up and balance; upright is th = 0)."""

  def reward_fn(self, obs, action, next_obs):
    th = jnp.arctan2(obs[..., 1], obs[..., 0])  # angle_normalize(th), from the observation
    u = self.max_torque * clip_action(action)[..., 0]
    return -(th**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * u**2)


class PendulumMBBL(_PendulumBase):
  """The paper's code's pendulum: its reward favours hanging down (see module docstring)."""

  def reward_fn(self, obs, action, next_obs):
    u = self.max_torque * clip_action(action)[..., 0]
    return -(obs[..., 0] + 0.1 * jnp.abs(obs[..., 1]) + 0.1 * obs[..., 2] ** 2 + 0.001 * u**2)


class CartPole(_JaxTask):
  """Continuous cart-pole with gymnasium CartPole-v1 physics; obs [x, x_dot, theta, theta_dot]."""

  episode_length = 200
  gravity = 9.8
  masscart = 1.0
  masspole = 0.1
  half_length = 0.5
  force_mag = 10.0
  tau = 0.02
  theta_threshold = 12 * 2 * math.pi / 360
  x_threshold = 2.4
  obs_size = 4

  def reset(self, rng: jax.Array) -> State:
    q = jax.random.uniform(rng, (4,), minval=-0.05, maxval=0.05)
    zero = jnp.zeros(())
    return State(pipeline_state=q, obs=q, reward=zero, done=zero)

  def physics(self, q: jax.Array, action: jax.Array) -> jax.Array:
    """One Euler step of CartPole-v1 with force 10 * action; q [..., 4] -> [..., 4]."""
    x, x_dot, theta, theta_dot = (q[..., i] for i in range(4))
    force = self.force_mag * clip_action(action)[..., 0]
    total_mass = self.masspole + self.masscart
    polemass_length = self.masspole * self.half_length
    costheta, sintheta = jnp.cos(theta), jnp.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (self.gravity * sintheta - costheta * temp) / (
        self.half_length * (4.0 / 3.0 - self.masspole * costheta**2 / total_mass))
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return jnp.stack([x + self.tau * x_dot, x_dot + self.tau * xacc,
                      theta + self.tau * theta_dot, theta_dot + self.tau * thetaacc], axis=-1)

  def step(self, state: State, action: jax.Array) -> State:
    q = self.physics(state.pipeline_state, action)
    reward = self.reward_fn(state.obs, action, q)
    done = self.termination_fn(q)
    return state.replace(pipeline_state=q, obs=q, reward=reward, done=done)

  def true_dynamics(self, obs: jax.Array, action: jax.Array) -> jax.Array:
    return self.physics(obs, action)

  def reward_fn(self, obs, action, next_obs):
    return jnp.ones_like(obs[..., 0])

  def termination_fn(self, next_obs):
    out = (jnp.abs(next_obs[..., 0]) > self.x_threshold) | (
        jnp.abs(next_obs[..., 2]) > self.theta_threshold)
    return out.astype(next_obs.dtype)
